"""imubus record: every key of a device, as it travels on the bus, into an MCAP file (docs/recording.md)."""
