"""Sensor nodes: simulated ultrasonic rangefinders that publish readings over Zenoh."""
