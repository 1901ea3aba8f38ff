"""Referring expressions for synthetic rooms, from their ground-truth table, in ScanRefer's JSON form
(scene_id, object_id, object_name, ann_id, description, anchor_ids).

- "the red box" when no other object of that category has that colour;
- when the category repeats (distractors), relations to an anchor of another category that single the
  target out among its category: "the box closest to the blue sphere", "the box farthest from the blue
  sphere" (the target must beat the next object of its category by `margin` metres, so the relation, not
  the category, decides).
"""

from __future__ import annotations

import numpy as np

REFER_FILE = "liftgs_refer.json"


def referring_expressions(gt: dict, margin: float = 0.3) -> list[dict]:
    """gt: the liftgs_gt.json table of one scan -> ScanRefer-style rows."""
    objects = gt["instances"]
    centre = {o["instance_id"]: (np.array(o["box_min"]) + np.array(o["box_max"]))[:2] / 2 for o in objects}
    rows: list[dict] = []

    def add(target: dict, description: str, anchors: list[int]) -> None:
        rows.append(
            {
                "scene_id": gt["scene"],
                "object_id": target["instance_id"],
                "object_name": target["category"],
                "ann_id": len(rows),
                "description": description,
                "anchor_ids": anchors,
            }
        )

    for target in objects:
        same = [o for o in objects if o["category"] == target["category"]]
        if sum(o["color"] == target["color"] for o in same) == 1:
            add(target, f"the {target['color']} {target['category']}", [])
        if len(same) < 2:
            continue
        for anchor in objects:
            if anchor["category"] == target["category"]:
                continue
            dist = {
                o["instance_id"]: float(
                    np.linalg.norm(centre[o["instance_id"]] - centre[anchor["instance_id"]])
                )
                for o in same
            }
            order = sorted(dist, key=dist.get)
            name = f"{anchor['color']} {anchor['category']}"
            if order[0] == target["instance_id"] and dist[order[1]] - dist[order[0]] >= margin:
                add(target, f"the {target['category']} closest to the {name}", [anchor["instance_id"]])
            if order[-1] == target["instance_id"] and dist[order[-1]] - dist[order[-2]] >= margin:
                add(target, f"the {target['category']} farthest from the {name}", [anchor["instance_id"]])
    return rows
