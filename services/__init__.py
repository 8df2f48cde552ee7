"""MAO-Pose services, each started as `python -m services.<name>`: thin loops over the maopose library."""
