"""Data contracts shared by every liftgs stage: frames, model bundles and the Zarr shard store."""

# 2: a labels part may hold segment captions (segments/caption, segments/caption_features). New stores
# are version 2; a version-1 store is raised to 2 when the first captioned part is committed into it, so
# a liftgs that reads only version 1 refuses it with a clear error instead of ignoring the captions.
# Version-1 stores stay readable.
SCHEMA_VERSION = 2
READABLE_SCHEMA_VERSIONS = (1, 2)
TOOL_VERSION = "0.1.0"
