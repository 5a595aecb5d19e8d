"""imubus command line: runs the whole pipeline and the offline tools."""
