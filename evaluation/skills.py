"""Grounding skills, each scored on its own query set (the learning benchmark's zero-shot table).

A room's query sets are {skill: [(text, instance id)]}; instance id 0 means the text names no object of the
room, and the right answer is "no match". Present skills are scored as evaluation.zero_shot scores any
query (mask IoU, best-slot IoU, text sensitivity, box IoU), each set decoded on its own. "No match" is
scored with every query of the room decoded together, present and absent, as a user would ask them: the
precision and recall of the "no match" answers (positives: the absent queries), and their F1.

A method is the model (`model_skills`) or any function giving, for a list of texts, one mask per text, its
text sensitivity and whether it answers "no match" (`method_skills`: the training-free baselines).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from liftgs.evaluation.zero_shot import (
    ZeroShotResult,
    one_mask_results,
    summarize_zero_shot,
    zero_shot_queries,
)
from liftgs.inference.cleanup import COMPONENT_RADIUS
from liftgs.inference.query import answer_encoded, embed_queries, encode_cloud
from liftgs.schemas.reader import Chunk
from liftgs.schemas.text_tower import ClipTextTower
from liftgs.trainer.model.lift_gs import LiftGS

QuerySets = dict[str, list[tuple[str, int]]]  # skill -> (text, instance id; 0: names no object)
ABSENT = "absent"
# texts [Q] -> (masks [Q] x [N] bool, text sensitivities [Q], says "no match" [Q])
Method = Callable[[list[str]], tuple[list[np.ndarray], list[float], list[bool]]]


@dataclass
class SkillResults:
    """Per present skill, its queries' results; per query of the no-match decode, whether it names no
    object and whether the method said "no match". Rooms add up with `extend`."""

    present: dict[str, list[ZeroShotResult]] = field(default_factory=dict)
    absent: list[bool] = field(default_factory=list)  # the query names no object
    said_no_match: list[bool] = field(default_factory=list)

    def extend(self, other: SkillResults) -> None:
        for skill, results in other.present.items():
            self.present.setdefault(skill, []).extend(results)
        self.absent += other.absent
        self.said_no_match += other.said_no_match


def model_skills(
    model: LiftGS, clip: ClipTextTower, cloud: Chunk, sets: QuerySets, radius: float = COMPONENT_RADIUS
) -> SkillResults:
    """The model on one room's query sets (cloud.gt_instance holds the instance ids)."""
    out = SkillResults()
    encoded = encode_cloud(model, cloud.xyz, cloud.rgb)  # once for every query set
    for skill, queries in sets.items():
        if skill != ABSENT and queries:
            texts, ids = zip(*queries, strict=True)
            out.present[skill] = zero_shot_queries(
                model, clip, cloud, list(texts), list(ids), radius, encoded
            )
    every = [q for queries in sets.values() for q in queries]
    if every:
        text = embed_queries(clip, [t for t, _ in every])
        answers = answer_encoded(model, encoded, text, cloud.xyz, radius)[1]
        out.absent = [i == 0 for _, i in every]
        out.said_no_match = [a.says_no_match for a in answers]
    return out


def method_skills(method: Method, xyz: np.ndarray, gt_instance: np.ndarray, sets: QuerySets) -> SkillResults:
    """A one-mask-per-text method on one room's query sets, scored as the model is (xyz [N,3],
    gt_instance [N])."""
    out = SkillResults()
    for skill, queries in sets.items():
        if skill != ABSENT and queries:
            masks, sensitivities, _ = method([t for t, _ in queries])
            ids = [i for _, i in queries]
            out.present[skill] = one_mask_results(xyz, masks, gt_instance, ids, sensitivities)
    every = [q for queries in sets.values() for q in queries]
    if every:
        out.absent = [i == 0 for _, i in every]
        out.said_no_match = list(method([t for t, _ in every])[2])
    return out


def no_match_summary(absent: list[bool], said_no_match: list[bool]) -> dict[str, float | int | None]:
    """Precision, recall and F1 of "no match" answers (positives: queries naming no object); None where
    a ratio has nothing to divide (no "no match" answer: precision; no absent query: recall)."""
    a, s = np.asarray(absent, bool), np.asarray(said_no_match, bool)
    hits = int((a & s).sum())
    precision = hits / int(s.sum()) if s.any() else None
    recall = hits / int(a.sum()) if a.any() else None
    if recall is None:
        f1 = None
    elif not precision or not recall:  # no "no match" answer, or none of them right
        f1 = 0.0
    else:
        f1 = 2 * precision * recall / (precision + recall)
    return {
        "queries": int(a.sum()),
        "present_queries": int((~a).sum()),
        "no_match_precision": precision,
        "no_match_recall": recall,
        "no_match_f1": f1,
    }


def summarize_skills(results: SkillResults) -> dict:
    """{skill: evaluation.zero_shot summary} for each present skill, "present": the summary over all of
    them, ABSENT: no_match_summary."""
    out = {skill: summarize_zero_shot(r) for skill, r in results.present.items()}
    out["present"] = summarize_zero_shot([r for rs in results.present.values() for r in rs])
    out[ABSENT] = no_match_summary(results.absent, results.said_no_match)
    return out
