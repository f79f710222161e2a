"""Robot client: drives a simulated robot along the CCD's waypoint plans (``robot-client``), on
``robot_client.api.RobotLink``, the typed API for writing a robot of one's own (not imported
here: the pure modules of this package must load without the transport)."""
