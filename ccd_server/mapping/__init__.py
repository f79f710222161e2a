"""The fuzzy global map (pure): the sonar model, the fused map, baselines, the CCD state machine."""
