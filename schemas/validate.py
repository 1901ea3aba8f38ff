"""Validation of a store against schemas.layout: presence, dtype and shape of every array, offsets.

Returns a list of problems (empty = valid), each naming the scene, part and array.
"""

from __future__ import annotations

import numpy as np
import zarr

from liftgs.schemas.layout import ATTR_KEY, OFFSETS, PART_LAYOUTS, PARTS, ArraySpec
from liftgs.schemas.store import Store


def _dtype_name(array: zarr.Array) -> str:
    kind = np.dtype(array.dtype).kind if not isinstance(array.dtype, str) else "U"
    if kind in "UTO":
        return "str"
    return str(np.dtype(array.dtype))


def _bind(sym: str | int, value: int, env: dict[str, int], where: str, problems: list[str]) -> None:
    if isinstance(sym, int):
        if value != sym:
            problems.append(f"{where}: dimension is {value}, expected {sym}")
        return
    name, plus = (sym[:-2], 1) if sym.endswith("+1") else (sym, 0)
    base = value - plus
    if name in env and env[name] != base:
        shown = f"{env[name]}+1" if plus else str(env[name])
        problems.append(f"{where}: dimension {sym} is {value}, expected {shown} from the other arrays")
    env.setdefault(name, base)


def validate_part(
    group: zarr.Group, layout: dict[str, ArraySpec], offsets: dict[str, str], where: str
) -> list[str]:
    """Problems of one part against its layout: missing arrays, dtypes, ranks, dimensions that disagree
    between arrays, and offset arrays that do not start at 0, decrease or miss their rows' count."""
    problems: list[str] = []
    arrays = _layout_arrays(group, layout, where, problems)
    env: dict[str, int] = {}
    # Bind plain symbols first so that a truncated offset array is blamed, not the arrays it indexes.
    ordered = sorted(
        arrays, key=lambda n: any(isinstance(s, str) and s.endswith("+1") for s in layout[n].shape)
    )
    for name in ordered:
        node, spec = arrays[name], layout[name]
        if len(node.shape) != len(spec.shape):
            continue
        for axis, (sym, value) in enumerate(zip(spec.shape, node.shape, strict=True)):
            _bind(sym, int(value), env, f"{where}/{name} axis {axis}", problems)
    for name, ragged in offsets.items():
        if name in arrays and ragged in env:
            problems += _offset_problems(np.asarray(arrays[name][:]), env[ragged], ragged, f"{where}/{name}")
    return problems


def _layout_arrays(
    group: zarr.Group, layout: dict[str, ArraySpec], where: str, problems: list[str]
) -> dict[str, zarr.Array]:
    """The part's arrays the layout names (missing ones, groups in their place, wrong dtypes and ranks
    added to `problems`)."""
    arrays: dict[str, zarr.Array] = {}
    for name, spec in layout.items():
        try:
            node = group[name]
        except KeyError:
            if spec.required:
                problems.append(f"{where}/{name}: missing array")
            continue
        if not isinstance(node, zarr.Array):
            problems.append(f"{where}/{name}: expected an array, found a group")
            continue
        arrays[name] = node
        found = _dtype_name(node)
        if found != spec.dtype:
            problems.append(f"{where}/{name}: dtype {found}, expected {spec.dtype}")
        if len(node.shape) != len(spec.shape):
            problems.append(f"{where}/{name}: rank {len(node.shape)} {node.shape}, expected {spec.shape}")
    return arrays


def _offset_problems(values: np.ndarray, rows: int, ragged: str, where: str) -> list[str]:
    """An offset array [n+1] into `rows` rows of `ragged`: starts at 0, never decreases, ends at rows."""
    if values.size == 0:
        return [f"{where}: empty offset array (expected at least one entry, 0)"]
    problems = []
    if values[0] != 0:
        problems.append(f"{where}: starts at {values[0]}, expected 0")
    if np.any(np.diff(values) < 0):
        problems.append(f"{where}: offsets decrease")
    if values[-1] != rows:
        problems.append(f"{where}: ends at {values[-1]}, expected {rows} (rows of {ragged})")
    return problems


def validate_scene(store: Store, scene: str) -> list[str]:
    problems: list[str] = []
    path = store.scene_dir(scene)
    try:
        group = zarr.open_group(str(path), mode="r")
    except Exception as exc:
        return [f"{scene}: cannot open scene group: {exc}"]
    if ATTR_KEY not in group.attrs:
        problems.append(f"{scene}: scene group has no '{ATTR_KEY}' attributes")
    for part in PARTS:
        if not store.has_part(scene, part):
            continue
        try:
            part_group = zarr.open_group(str(path / part), mode="r")
        except Exception as exc:
            problems.append(f"{scene}/{part}: cannot open: {exc}")
            continue
        if ATTR_KEY not in part_group.attrs:
            problems.append(f"{scene}/{part}: no '{ATTR_KEY}' attributes (provenance)")
        problems += validate_part(part_group, PART_LAYOUTS[part], OFFSETS[part], f"{scene}/{part}")
    return problems


def validate_store(store: Store, scenes: list[str] | None = None) -> list[str]:
    """Problems found in `scenes` (default: every scene of the store)."""
    problems: list[str] = []
    for scene in scenes if scenes is not None else store.scenes():
        problems += validate_scene(store, scene)
    return problems
