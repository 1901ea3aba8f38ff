"""Query sets that isolate grounding skills, from a synthetic room's ground-truth table (liftgs_gt.json).

- "unique_colour": "the <colour> <category>" for each object whose colour no other object in the room has
  (colour alone decides: the first miniature's only query);
- "shared_colour": "the <colour> <category>" for each object that shares its colour with others but is
  the only one of its category in that colour (colour and category both needed);
- "category": "the <category>" for each object that is the only one of its category in the room;
- "absent": "the <colour> <category>" naming no object of the room, each a near miss: a category the room
  has in a colour it has, just not together (else a colour or category the room lacks); the answer must
  be "no match".

Objects that share colour and category with another object are asked by relations only (labeler.synth.refer,
fine-tuning's referring expressions). Deterministic for a table.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass

import numpy as np

from liftgs.labeler.synth.palette import OBJECT_COLORS

SKILLS = ("unique_colour", "shared_colour", "category", "absent")
PRESENT_SKILLS = SKILLS[:3]


@dataclass(frozen=True)
class SkillQuery:
    """One query: its text and the instance id it names (0: no object, the answer is "no match")."""

    text: str
    instance_id: int


def skill_queries(gt: dict, categories: list[str], absent_per_room: int = 3) -> dict[str, list[SkillQuery]]:
    """gt: a liftgs_gt.json table; categories: the object categories the rooms are drawn from (absent
    queries name only these) -> {skill: queries}, every skill of SKILLS present (possibly empty)."""
    objects = gt["instances"]
    colour = Counter(o["color"] for o in objects)
    category = Counter(o["category"] for o in objects)
    pair = Counter((o["color"], o["category"]) for o in objects)
    sets: dict[str, list[SkillQuery]] = {skill: [] for skill in SKILLS}
    for o in objects:
        text, iid = f"the {o['color']} {o['category']}", o["instance_id"]
        if colour[o["color"]] == 1:
            sets["unique_colour"].append(SkillQuery(text, iid))
        elif pair[(o["color"], o["category"])] == 1:
            sets["shared_colour"].append(SkillQuery(text, iid))
        if category[o["category"]] == 1:
            sets["category"].append(SkillQuery(f"the {o['category']}", iid))
    near = [(c, k) for c in sorted(colour) for k in sorted(category) if (c, k) not in pair]
    far = [
        (c, k) for c in sorted(OBJECT_COLORS) for k in categories if (c, k) not in pair and (c, k) not in near
    ]
    rng = np.random.default_rng(int(gt.get("seed", 0)) + 31337)
    chosen = [near[i] for i in rng.permutation(len(near))[:absent_per_room]]
    if len(chosen) < absent_per_room:
        chosen += [far[i] for i in rng.permutation(len(far))[: absent_per_room - len(chosen)]]
    sets["absent"] = [SkillQuery(f"the {c} {k}", 0) for c, k in chosen]
    return sets
