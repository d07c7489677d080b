"""Low-level file formats: protobuf descriptors, safe MCAP reading, atomic output."""
