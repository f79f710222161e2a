"""Central control device: fuzzy global map from a static sonar network, and robot navigation on it."""
