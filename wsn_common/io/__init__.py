"""The I/O side shared by every process: transports (Zenoh, in memory), CLI helpers, supervision."""
