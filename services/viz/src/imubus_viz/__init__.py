"""imubus viz service: draws every imubus stream in rerun."""
