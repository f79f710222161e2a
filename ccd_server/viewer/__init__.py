"""Watching a deployment: a plain Zenoh client beside the CCD (``ccd-server view``).

Pure: ``state.ViewerState`` (the picture of the deployment built from protocol messages),
``keyclass`` (what a key carries), ``web_raster``/``web_scene``/``web_actions`` (what the page
gets and may ask). Shells: ``client`` (the Zenoh side), ``bridge`` + ``scene`` (Foxglove),
``recorder`` and ``replay`` (MCAP), ``web`` (the built-in page), ``cli`` (``view``, ``replay``).
"""
