"""The store's file-system primitives (schemas.store builds on them): scene names a store can hold, the
store's own folders (never symlinks, never on a file system whose locks do not hold), complete files by
one rename or one link, and the scratch names that tell whose leftovers are whose."""

from __future__ import annotations

import os
import socket
import time
import uuid
from pathlib import Path

from liftgs.schemas.errors import StoreError
from liftgs.schemas.locks import file_system_problem, namespace_id, pid_alive


def timestamp() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%S%z")


MAX_NAME_BYTES = 200  # a file name is at most 255 bytes; the staging and lock names add up to 55


def scene_name_problem(name: str) -> str | None:
    """Why `name` cannot be a scene name, or None. Scene names are file names inside the store: no '/',
    no '~' (the staging names' separator), no leading '.' (hidden, the store's own folders) or '__' (Zarr
    reserves those), at most MAX_NAME_BYTES bytes of UTF-8."""
    if not name:
        return "is empty"
    for bad, why in (("/", "a '/'"), ("~", "a '~'"), ("\0", "a NUL byte")):
        if bad in name:
            return f"contains {why}"
    if name.startswith("."):
        return "starts with '.'"
    if name.startswith("__"):
        return "starts with '__' (reserved by Zarr)"
    if len(name.encode()) > MAX_NAME_BYTES:
        return f"is {len(name.encode())} bytes long, at most {MAX_NAME_BYTES}"
    return None


def check_name(name: str, what: str) -> None:
    problem = scene_name_problem(name)
    if problem:
        raise StoreError(f"invalid {what} name {name!r}: it {problem}")


STORE_FOLDERS = (
    "scenes",
    ".staging",
    ".locks",
    "manifests",
    "manifests/frames",
    "manifests/scenes",
    "caches",
)


def refuse_symlinks(root: Path) -> None:
    """The store writes, renames and deletes inside these folders only: a symlink among them would take
    those operations outside the store (the root itself may be a symlink)."""
    for sub in STORE_FOLDERS:
        if (root / sub).is_symlink():
            raise StoreError(
                f"{root / sub}: is a symlink; a store's own folders must be real folders inside it "
                f"(liftgs never writes or deletes through a link). Replace it with the folder it points to."
            )


def refuse_file_system(root: Path) -> None:
    problem = file_system_problem(root)
    if problem:
        raise StoreError(problem)


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Replace `path` by a complete file (temporary `.<name>.<hex32>.tmp` beside it, then os.replace)."""
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex}.tmp")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def scratch_name(what: str) -> str:
    """A `.staging/` name for scratch that belongs to no scene: '.'-prefixed (no scene name is), with the
    host, PID namespace (schemas.locks.namespace_id) and pid so that `Store.recover` deletes only the
    leftovers of dead processes it can see."""
    return f".{what}~{socket.gethostname()}~{namespace_id()}~{os.getpid()}~{uuid.uuid4().hex}"


def dead_scratch(name: str) -> bool:
    """Whether a `scratch_name` belongs to a process that this one can see (same host and PID namespace)
    and that no longer runs. Scratch of other hosts or namespaces, or of older liftgs releases (which named
    no namespace), is left alone."""
    parts = name[1:].split("~")
    if len(parts) != 5 or not parts[3].isdigit() or not parts[2]:
        return False
    if (parts[1], parts[2]) != (socket.gethostname(), namespace_id()):
        return False
    return not pid_alive(int(parts[3]))


def publish_once(path: Path, data: bytes, scratch: Path) -> bool:
    """Write `path` atomically unless it exists: a complete file appears by `os.link`, which never
    replaces, so of two racing writers exactly one wins. Returns whether this call wrote it."""
    tmp = scratch / scratch_name("publish")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        try:
            os.link(tmp, path)
        except FileExistsError:
            return False
        return True
    finally:
        tmp.unlink(missing_ok=True)
