"""The layout of a study's ``curves.npz``, defined once.

``report.write_study_outputs`` writes it; ``diagnose`` reads it. Shapes name their axes:
``trials`` paired trials, ``actions`` actions per trial, ``K`` segments; physics studies keep
both policies' rows in one batch, informed first (``2 trials``).
"""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import numpy as np

__all__ = ["ABSTRACT", "ERRORS", "PHYSICS", "PHYSICS_LABELS", "Field", "load"]


class Field(NamedTuple):
    shape: tuple[str, ...]  # axis names
    kind: str  # numpy dtype kind: "f" float, "i" integer, "b" bool
    doc: str


ERRORS = {
    "informed": Field(("trials", "actions + 1"), "f", "average error per edge, index 0 before any action"),
    "random": Field(("trials", "actions + 1"), "f", "the same for the random policy (paired trials)"),
}

ABSTRACT = {
    "labels": Field(("trials", "K"), "i", "object of every segment"),
    "stuck": Field(("trials", "K"), "b", "segments whose pushes fail (--stuck)"),
    "pushed_informed": Field(("trials", "actions"), "i", "segment pushed at each action"),
    "pushed_random": Field(("trials", "actions"), "i", "segment pushed at each action"),
}

PHYSICS = {
    "pushed": Field(("2 trials", "actions"), "i", "segment pushed at each action"),
    "unstable": Field(("2 trials",), "b", "the scene's physics went unstable (the pair is dropped)"),
    "stopped": Field(("2 trials", "actions"), "b", "the force limit stopped the push"),
    "moved": Field(("2 trials", "actions", "K"), "b", "movement as observed (the planner's input)"),
    "moved_truth": Field(("2 trials", "actions", "K"), "b", "movement according to the simulator"),
    "reliable": Field(("2 trials", "actions", "K"), "b", "enough points before and after the action"),
    "objects": Field(("2 trials", "K"), "i", "true object of every segment, 0 = table"),
    "evaluated": Field(("2 trials", "K"), "b", "segments counted in the error"),
}

PHYSICS_LABELS = ("reliable", "objects", "evaluated")  # ground truth; studies before 2026-12 lack them


def load(results, required, optional=()) -> dict:
    """The arrays of ``RESULTS/curves.npz``: every name in ``required``, and those of ``optional``
    that the file has. Raises ``FileNotFoundError`` or a ``ValueError`` naming what is missing."""
    path = Path(results) / "curves.npz"
    if not path.exists():
        raise FileNotFoundError(f"{path} not found")
    with np.load(path) as f:
        missing = [name for name in required if name not in f.files]
        if missing:
            raise ValueError(f"{path} lacks {', '.join(missing)}")
        return {name: f[name] for name in (*required, *optional) if name in f.files}
