"""liftgs: posed RGB-D scans to a 3D vision-language grounding model without 3D annotation (LIFT-GS).

Every part installs under this one namespace: `liftgs.schemas` (the data contracts), `liftgs.labeler`,
`liftgs.trainer`, `liftgs.inference`, `liftgs.evaluation`, `liftgs.viewer`, `liftgs.pipelines`.

The Python API (`liftgs.inference.api`), imported on first use so that `import liftgs.labeler` loads no
model code:

    model = liftgs.load(run, clip=bundle, device="cpu")
    encoded = model.encode(liftgs.read_cloud("scan.ply", voxel=model.voxel))
    answers = model.ask(encoded, ["the red chair"])
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from liftgs.inference.api import (
        Answer,
        Answers,
        Cloud,
        CloudError,
        Encoded,
        Model,
        RunError,
        load,
        prepare_cloud,
        read_cloud,
        store_cloud,
    )

__all__ = [
    "Answer",
    "Answers",
    "Cloud",
    "CloudError",
    "Encoded",
    "Model",
    "RunError",
    "load",
    "prepare_cloud",
    "read_cloud",
    "store_cloud",
]


def __getattr__(name: str) -> Any:
    """`liftgs.load` and the other API names, from liftgs.inference.api on first use (PEP 562)."""
    if name in __all__:
        return getattr(importlib.import_module("liftgs.inference.api"), name)
    raise AttributeError(f"module 'liftgs' has no attribute {name!r}")
