"""Robot client: drives a simulated robot along the CCD's waypoint plans."""
