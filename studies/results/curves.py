"""The layout of a study's ``curves.npz``, defined once, and the one reader that checks it.

``report.write_study_outputs`` writes it; ``diagnose`` reads it through ``load``. Each field
declares its axes as named sizes (``SIZES``), its dtype kind and the range of its values:

- ``trials``: paired trials per policy in the error curves. A physics study drops a pair when
  either of its scenes went unstable, so there ``trials`` counts the pairs kept.
- ``scenes``: a physics study's scenes, both policies in one batch, informed first: twice the
  trials run, dropped pairs included (row ``i`` and row ``i + scenes / 2`` are a pair).
- ``actions``: actions per trial; the error curves have ``actions + 1`` columns (index 0 is
  before any action).
- ``K``: segments per scene.

``load`` checks every field of the file that the layout knows (its dtype kind, its axes against
the sizes the other fields give, its values: integers in range, floats finite and in range),
and the relations between fields (``scenes`` even; a physics study's ``trials`` is the number of
pairs with neither scene unstable). Anything else is a ``CurvesError`` that names the file and
the field: never an ``IndexError`` later, never a silently wrong number.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np

__all__ = [
    "ABSTRACT",
    "ABSTRACT_LEARNING",
    "ERRORS",
    "FIELDS",
    "PHYSICS",
    "PHYSICS_LABELS",
    "SIZES",
    "Curves",
    "CurvesError",
    "Field",
    "check",
    "load",
]

SIZES = {
    "trials": "paired trials per policy in the error curves (physics: the pairs kept)",
    "scenes": "a physics study's scenes: both policies, informed first, dropped pairs included",
    "actions": "actions per trial",
    "K": "segments per scene",
    "estimate": "the five numbers of an estimate: theta[0, 0], theta[0, 1], theta[1, 0], theta[1, 1], pi",
}

_KINDS = {"b": "bool", "i": "int", "f": "float"}


class Field(NamedTuple):
    """One array of ``curves.npz``: its dimensions, its kind and what it holds."""

    dims: tuple[str, ...]  # a name of SIZES, or "actions + 1"
    kind: str  # "b" bool, "i" integer (signed or unsigned), "f" float (always finite)
    doc: str
    low: float | None = None  # the smallest value allowed
    below: str | float | None = None  # values are less than this (a size's name, or a number)
    at_most: float | None = None  # the largest value allowed


_CURVE = {"low": 0.0, "at_most": 1.0}  # an average error per edge

ERRORS = {
    "informed": Field(
        ("trials", "actions + 1"), "f", "average error per edge, index 0 before any action", **_CURVE
    ),
    "random": Field(
        ("trials", "actions + 1"), "f", "the same for the random policy (paired trials)", **_CURVE
    ),
}

ABSTRACT = {
    "labels": Field(("trials", "K"), "i", "object of every segment", low=0),
    "stuck": Field(("trials", "K"), "b", "segments whose pushes fail (--stuck)"),
    "pushed_informed": Field(("trials", "actions"), "i", "segment pushed at each action", low=0, below="K"),
    "pushed_random": Field(("trials", "actions"), "i", "segment pushed at each action", low=0, below="K"),
    **{
        f"{name}_{policy}": spec
        for policy in ("informed", "random")
        for name, spec in {
            "em_steps": Field(("trials", "actions"), "i", "EM steps of the refit after each action", low=0),
            "converged": Field(("trials", "actions"), "b", "the refit met its tolerance (else: the cap)"),
            "params": Field(
                ("trials", "actions", "estimate"), "f", "the estimate after each action", low=0.0, at_most=1.0
            ),
        }.items()
    },
}
# The learning fields (em_steps_*, converged_*, params_*) came with the learning configuration
# (2026-12-24): abstract studies written before lack them.
ABSTRACT_LEARNING = tuple(name for name in ABSTRACT if name.split("_")[0] in ("em", "converged", "params"))

PHYSICS = {
    "pushed": Field(("scenes", "actions"), "i", "segment pushed at each action", low=0, below="K"),
    "unstable": Field(("scenes",), "b", "the scene's physics went unstable (the pair is dropped)"),
    "stopped": Field(("scenes", "actions"), "b", "the force limit stopped the push"),
    "moved": Field(("scenes", "actions", "K"), "b", "movement as observed (the planner's input)"),
    "moved_truth": Field(("scenes", "actions", "K"), "b", "movement according to the simulator"),
    "reliable": Field(("scenes", "actions", "K"), "b", "enough points before and after the action"),
    "objects": Field(("scenes", "K"), "i", "true object of every segment, 0 = table", low=0),
    "evaluated": Field(("scenes", "K"), "b", "segments counted in the error"),
}

PHYSICS_LABELS = ("reliable", "objects", "evaluated")  # ground truth; studies before 2026-12 lack them

FIELDS = {**ERRORS, **ABSTRACT, **PHYSICS}  # every name a curves.npz may hold


class CurvesError(ValueError):
    """A ``curves.npz`` that cannot be used: ``path`` (the file, or the arrays' source), ``field``
    (None for the file as a whole), and ``missing`` (True when the file does not exist)."""

    def __init__(self, path, field: str | None, problem: str, *, missing: bool = False):
        self.path, self.field, self.problem, self.missing = path, field, problem, missing
        super().__init__(f"{path}: {problem}" if field is None else f"{path}: {field}: {problem}")


@dataclass(frozen=True, eq=False)
class Curves(Mapping):
    """The checked arrays of one ``curves.npz`` (a mapping from field name to array), with the
    file's ``path`` and the ``sizes`` its fields agree on."""

    path: Path
    arrays: dict = field(repr=False)
    sizes: dict

    def __getitem__(self, name: str) -> np.ndarray:
        return self.arrays[name]

    def __iter__(self) -> Iterator[str]:
        return iter(self.arrays)

    def __len__(self) -> int:
        return len(self.arrays)


def _dim(spec: str) -> tuple[str, int]:
    """``"actions + 1"`` -> ``("actions", 1)``; ``"K"`` -> ``("K", 0)``."""
    name, _, plus = spec.partition("+")
    return name.strip(), int(plus) if plus else 0


def check(arrays: Mapping, source="arrays") -> dict:
    """Checks every field of ``arrays`` that ``FIELDS`` knows (names it does not know are left
    alone) against the layout; returns the sizes they agree on. Raises ``CurvesError`` naming
    ``source`` and the field."""
    known = [name for name in FIELDS if name in arrays]
    sizes: dict[str, int] = {}
    given_by: dict[str, str] = {}
    for name in known:  # dtype kinds and axes
        x, spec = arrays[name], FIELDS[name]
        if not isinstance(x, np.ndarray):
            raise CurvesError(source, name, f"a {type(x).__name__}, not an array")
        kinds = "iu" if spec.kind == "i" else spec.kind
        if x.dtype.kind not in kinds:
            raise CurvesError(source, name, f"{x.dtype} values; the layout says {_KINDS[spec.kind]}")
        if x.ndim != len(spec.dims):
            raise CurvesError(
                source,
                name,
                f"shape {x.shape}; the layout says ({', '.join(spec.dims)}) ({len(spec.dims)} axes)",
            )
        for axis, (dim, n) in enumerate(zip(spec.dims, x.shape, strict=True)):
            size, plus = _dim(dim)
            if n - plus < 0:
                raise CurvesError(
                    source, name, f"{n} entries on axis {axis}; the layout says {dim} (at least {plus})"
                )
            if size not in sizes:
                sizes[size], given_by[size] = n - plus, name
            elif sizes[size] != n - plus:
                raise CurvesError(
                    source,
                    name,
                    f"{dim} = {n} on axis {axis}, but {given_by[size]} has {size} = {sizes[size]}",
                )
    for name in known:  # values
        x, spec = arrays[name], FIELDS[name]
        if x.dtype.kind == "f" and not np.isfinite(x).all():
            bad = x[~np.isfinite(x)][0]
            where = tuple(int(i) for i in np.argwhere(~np.isfinite(x))[0])
            raise CurvesError(source, name, f"{(~np.isfinite(x)).sum()} values not finite ({bad} at {where})")
        if x.dtype.kind == "b" or x.size == 0:
            continue
        below = sizes.get(spec.below) if isinstance(spec.below, str) else spec.below
        lo, hi = x.min(), x.max()
        bounds = []
        if spec.low is not None and lo < spec.low:
            bounds.append(f"at least {spec.low}")
        if below is not None and hi >= below:
            bounds.append(f"below {spec.below}" + (f" = {below}" if below != spec.below else ""))
        if spec.at_most is not None and hi > spec.at_most:
            bounds.append(f"at most {spec.at_most}")
        if bounds:
            raise CurvesError(
                source, name, f"values from {lo} to {hi}; the layout says {' and '.join(bounds)}"
            )
    if "scenes" in sizes and sizes["scenes"] % 2:
        raise CurvesError(
            source, given_by["scenes"], f"{sizes['scenes']} scenes: not two policies' paired trials"
        )
    if "unstable" in arrays and "trials" in sizes and "scenes" in sizes:
        half = sizes["scenes"] // 2
        unstable = arrays["unstable"]
        kept = int((~(unstable[:half] | unstable[half:])).sum())
        if kept != sizes["trials"]:
            raise CurvesError(
                source,
                given_by["trials"],
                f"{sizes['trials']} trials, but unstable leaves {kept} of {half} pairs stable",
            )
    return sizes


def load(results, required, optional=()) -> Curves:
    """The checked arrays of ``RESULTS/curves.npz``: every name in ``required``, and those of
    ``optional`` that the file has. Every field the layout knows is checked (``check``), asked
    for or not. Raises ``CurvesError`` (a ``ValueError``) naming the file and the field."""
    results = Path(results)
    path = results / "curves.npz"
    try:
        if not results.exists():
            raise CurvesError(results, None, "not found (no such folder)", missing=True)
        if not results.is_dir():
            raise CurvesError(results, None, "not a folder (give the study's --out folder)")
        if not path.exists():
            raise CurvesError(path, None, "not found", missing=True)
        if not path.is_file():
            raise CurvesError(path, None, "not a file")
        if path.stat().st_size == 0:
            raise CurvesError(path, None, "empty (0 bytes)")
    except OSError as e:  # a folder that cannot be searched, ...
        raise CurvesError(path, None, f"cannot be read ({e.strerror or e})") from None
    arrays = {}
    try:
        with open(path, "rb") as fh:  # opened here: np.load leaves its own open when it fails
            magic = fh.read(6)
            fh.seek(0)
            if magic.startswith(b"\x93NUMPY"):
                raise CurvesError(path, None, "a single .npy array, not an .npz archive")
            if not magic.startswith(b"PK"):
                raise CurvesError(path, None, f"not an .npz archive (no zip signature; it starts {magic!r})")
            try:
                f = np.load(fh, allow_pickle=False)
            except Exception as e:  # not a zip, a truncated one, pickled data
                raise CurvesError(
                    path, None, f"not a readable .npz archive ({type(e).__name__}: {e})"
                ) from None
            if not isinstance(f, np.lib.npyio.NpzFile):
                raise CurvesError(path, None, "a single .npy array, not an .npz archive")
            with f:
                missing = [name for name in required if name not in f.files]
                if missing:
                    raise CurvesError(path, None, f"lacks {', '.join(missing)}")
                for name in [n for n in f.files if n in FIELDS or n in optional]:
                    try:
                        arrays[name] = f[name]
                    except Exception as e:  # a damaged member, an object array (pickled)
                        raise CurvesError(path, name, f"cannot be read ({type(e).__name__}: {e})") from None
    except OSError as e:
        raise CurvesError(path, None, f"cannot be read ({e.strerror or e})") from None
    sizes = check(arrays, path)
    wanted = {name: arrays[name] for name in (*required, *optional) if name in arrays}
    return Curves(path, wanted, sizes)
