"""Data contracts shared by every liftgs stage: frames, model bundles and the Zarr shard store."""

SCHEMA_VERSION = 1
TOOL_VERSION = "0.1.0"
