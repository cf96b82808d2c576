"""The station runtime: the daemon's lifecycle (``daemon``), the scan state machine (``scan``), the
NBV worker process (``compute``), wound detection, localisation and projection of colour onto the
scans, the hardware wiring (``hardware``), hand-eye calibration (``calibrate``), loop-lag and
memory helpers."""
