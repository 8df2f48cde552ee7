"""The plumbing every service stands on: the zenoh session (bus), key expressions, message
schemas, metrics, real-time scheduling, the delayed link, the services' shared flags and the
settings read from MAOPOSE_* variables."""
