"""The CCD's asyncio/Zenoh shells around the pure cores: map services, tile coordinator, worker pool, navigation."""
