"""The live operator page of `rover-gcs run --ui`: a hub on the control loop's thread and an
aiohttp server on its own thread and event loop (docs/UI.md)."""
