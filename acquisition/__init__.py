"""The asyncio acquisition daemon: lifecycle, scan state machine, wound detection, Zenoh bus,
MCAP recorder, handoff bundle, monitor, CLI and config."""
