"""Odometry: scans registered by KISS-ICP behind a typed config, with the health check, the recovery from a failed
registration and the health report (``odometry``), in this process or a child one (``process``)."""
