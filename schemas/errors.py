"""The store's errors (schemas.store raises them, schemas.reader too)."""

from __future__ import annotations


class StoreError(Exception):
    """A store that cannot be opened, read or written; the message names the path and the problem."""


class StoreVersionError(StoreError):
    """The store was written with another schema version."""


class SceneLockedError(StoreError):
    """Another process is writing this scene."""


class SceneLockLostError(StoreError):
    """This writer's lock on a scene was broken and taken by another process (it was paused or stalled
    longer than the stale limit); nothing it staged was committed."""
