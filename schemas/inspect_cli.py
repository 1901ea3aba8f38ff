"""`liftgs-inspect STORE [SCENE ...]`: what a store holds, and whether it is valid (exit 1 when not)."""

from __future__ import annotations

import json
import sys
from collections import Counter

import click

from liftgs.schemas.reader import SceneReader
from liftgs.schemas.store import Store, StoreError
from liftgs.schemas.validate import validate_store


@click.command(context_settings={"help_option_names": ["-h", "--help"]})
@click.argument("store_path", metavar="STORE", type=click.Path(file_okay=False))
@click.argument("scenes", nargs=-1)
@click.option("--json", "as_json", is_flag=True, help="Print one JSON document instead of a table.")
def main(store_path: str, scenes: tuple[str, ...], as_json: bool) -> None:
    """Print scenes, frame/segment/point counts, schema version and provenance; validate shapes, dtypes,
    offsets and the scene manifest. Exits 1 with the reasons when the store is invalid, 2 when it cannot be
    opened."""
    try:
        store = Store.open(store_path)
        names = list(scenes) or store.scenes()
        readers = [store.scene(name) for name in names]
        rows = [r.summary() for r in readers]
        provenance = {r.name: {p: r.part_attrs(p) for p in ("labels", "points") if r.has(p)} for r in readers}
        problems = validate_store(store, names)
        stale = store.scene_table_problem()
        if stale:
            problems.append(f"{stale}; any liftgs-label or liftgs-fuse run on this store rewrites them")
        frame_table = store.frame_table()
        captions = {r.name: caption_summary(r) for r in readers if r.has_captions}
    except StoreError as exc:
        click.echo(f"liftgs-inspect: {exc}", err=True)
        sys.exit(2)

    status_counts = dict(Counter(frame_table.column("status").to_pylist()))
    if as_json:
        report = {
            "store": str(store.root),
            "attrs": store.attrs,
            "scenes": rows,
            "provenance": provenance,
            "frame_status": status_counts,
            "captions": captions,
            "problems": problems,
        }
        click.echo(json.dumps(report, indent=2, default=str))
    else:
        print_table(store, rows, status_counts, captions, provenance)
        if problems:
            click.echo(f"INVALID: {len(problems)} problem(s)", err=True)
            for p in problems:
                click.echo(f"  - {p}", err=True)
        else:
            click.echo("valid")
    sys.exit(1 if problems else 0)


def print_table(
    store: Store,
    rows: list[dict],
    status_counts: dict[str, int],
    captions: dict[str, dict],
    provenance: dict[str, dict],
) -> None:
    """The human-readable form: the store's header, a row per scene, the frame table's counts, each
    captioned scene's captions and each part's commit time and provenance."""
    attrs = store.attrs
    click.echo(
        f"store {store.root}  schema v{attrs['schema_version']}  written by liftgs "
        f"{attrs.get('tool_version', '?')}  created {attrs.get('created_at', '?')}"
    )
    click.echo(
        f"{'scene':<28} {'layout':<10} {'frames':>7} {'segments':>9} {'points':>9} {'chunks':>7}  parts"
    )
    for row in rows:
        parts = ",".join(
            p for p, flag in (("labels", row["has_labels"]), ("points", row["has_points"])) if flag
        )
        click.echo(
            f"{row['scene']:<28} {row['source_layout']:<10} {row['frames']:>7} {row['segments']:>9} "
            f"{row['points']:>9} {row['chunks']:>7}  {parts}"
        )
    click.echo(
        f"{len(rows)} scene(s); frame table: "
        + (", ".join(f"{k} {v}" for k, v in sorted(status_counts.items())) or "empty")
    )
    for name, summary in captions.items():
        common = ", ".join(f"{c!r} x{n}" for c, n in summary["most_common"])
        click.echo(
            f"  {name}: captions: {summary['segments']} segments, {summary['distinct']} distinct, "
            f"{summary['empty']} empty; most common {common}"
        )
    for name, parts in provenance.items():
        for part, info in parts.items():
            prov = json.dumps(info.get("provenance", {}), sort_keys=True, default=str)
            click.echo(f"  {name}/{part}: committed {info.get('committed_at', '?')} provenance {prov}")


def caption_summary(reader: SceneReader, top: int = 5) -> dict[str, object]:
    """A captioned scene's captions at a glance: counts and the `top` most common."""
    counts = Counter(str(c) for c in reader.array("labels", "segments/caption")[:])
    return {
        "segments": sum(counts.values()),
        "distinct": len(counts),
        "empty": counts.get("", 0),
        "most_common": counts.most_common(top),
    }
