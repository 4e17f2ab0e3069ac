"""``DIR/log.jsonl`` of a live session (``miil live``): the log that survives a crash, and its records.

One JSON object a line (``SessionLog``), each written, flushed and fsynced before the next step
starts; strict JSON (``jsonable``: arrays to lists, NaN and infinities to null). The records: a
``begin`` (the setting, the first segmentation, the truth where the simulator knows it), then per
push a ``push`` written before it runs and its ``step`` after (``step_record``), ``observe`` records
for a fresh look and ``link`` records for a dropped link; ``settle_dangling_push`` turns a ``push``
whose process died during it into its step, outcome unknown. The counts are logged as a digest
(``counts_digest``), which ``--resume`` checks its replayed counts against.
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from miil_jax.perception import Segmentation

__all__ = [
    "ARM_REJECTIONS", "OUTCOMES", "SessionLog", "counts_digest", "invocation_seconds", "jsonable",
    "push_record", "report_record", "segmentation_from", "segmentation_record", "settle_dangling_push",
    "step_record", "steps_of",
]  # fmt: skip

# How a step's push ended for the planner: its outcome was seen ("observed"), the envelope refused
# it and nothing moved ("rejected"), it ran but the look afterwards failed ("unknown": observed
# again before the next push, learnt from never), or the session was interrupted while it ran or
# while the camera looked ("interrupted": likewise).
OUTCOMES = ("observed", "rejected", "unknown", "interrupted")
# What the arm adds to the aim's reasons (`perception.REJECTIONS`) in a step's ``reasons``: IK cannot
# reach a waypoint (the physics study's word), or another rule of the safety envelope refuses the
# plan (``arm_refusals`` says which).
ARM_REJECTIONS = ("unreachable", "envelope")


def jsonable(x):
    """Plain JSON values (arrays to lists; NaN and infinities, which strict JSON lacks, to null)."""
    if isinstance(x, dict):
        return {k: jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [jsonable(v) for v in x]
    if hasattr(x, "tolist"):  # arrays and numpy scalars (a numpy NaN too)
        return jsonable(x.tolist())
    if isinstance(x, float) and not np.isfinite(x):
        return None
    return x


class SessionLog:
    """``log.jsonl``: one JSON object per line, each written, flushed and fsynced on its own.

    A crash can leave at most a partial last line; ``read`` drops it (and says so).
    """

    def __init__(self, path: Path):
        self.path = Path(path)

    def read(self) -> list[dict]:
        """The log's complete records (a torn last line, left by a crash mid-write, is dropped)."""
        if not self.path.exists():
            return []
        records, lines = [], self.path.read_bytes().split(b"\n")
        for n, line in enumerate(lines):
            if not line.strip():
                continue
            try:
                records.append(json.loads(line))
            except json.JSONDecodeError:
                if n < len(lines) - 1 and any(rest.strip() for rest in lines[n + 1 :]):
                    raise ValueError(
                        f"{self.path}: line {n + 1} is not JSON (not a crash's partial line)"
                    ) from None
                print(f"miil live: dropped a partial last line of {self.path}", file=sys.stderr)
        return records

    def truncate_to(self, records: list[dict]) -> None:
        """Rewrites the log with ``records`` only (drops a partial last line), atomically."""
        tmp = self.path.with_suffix(".jsonl.tmp")
        with open(tmp, "w") as f:
            for r in records:
                f.write(json.dumps(jsonable(r), allow_nan=False) + "\n")
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, self.path)

    def append(self, record: dict) -> None:
        """Appends one record as a JSON line and flushes it to disk before returning."""
        with open(self.path, "a") as f:
            f.write(json.dumps(jsonable(record), allow_nan=False) + "\n")
            f.flush()
            os.fsync(f.fileno())


def counts_digest(counts) -> str:
    """A short hash of the planner's counts: equal digests, equal counts (what a resume checks)."""
    return hashlib.sha256(np.ascontiguousarray(np.asarray(counts, np.float32)).tobytes()).hexdigest()[:16]


def segmentation_record(seg: Segmentation) -> dict:
    """A ``Segmentation`` as a dict of arrays for the log."""
    return {name: np.asarray(getattr(seg, name)) for name in seg._fields}


def segmentation_from(record: dict, like: Segmentation) -> Segmentation:
    """The ``Segmentation`` of a logged record, with the dtypes of ``like``."""
    return Segmentation(*(jnp.asarray(np.asarray(record[n]), getattr(like, n).dtype) for n in like._fields))


def steps_of(records) -> list[dict]:
    """The step records of a log, in order."""
    return [r for r in records if r.get("kind") == "step"]


def invocation_seconds(records) -> dict[int, float]:
    """Seconds of every earlier invocation, up to its last logged record."""
    seconds: dict[int, float] = {}
    for r in records:
        wall = r.get("wall") or {}
        if "invocation" in wall:
            seconds[wall["invocation"]] = max(seconds.get(wall["invocation"], 0.0), wall["elapsed_s"])
    return seconds


def push_record(command) -> dict:
    """A ``PushCommand`` as a log record."""
    return {
        "contact": command.contact,
        "direction": command.direction,
        "length": command.length,
        "approach": command.approach,
        "speed": command.speed,
    }


def settle_dangling_push(records: list[dict]) -> list[dict]:
    """A log that ends with a ``push`` record (written before a push ran) lost its process during
    that push (killed, power gone): the push is turned into its step, outcome unknown (no report,
    nothing learnt), so that it is logged exactly once and the next session observes afresh."""
    if not records or records[-1].get("kind") != "push":
        return records
    intent = records[-1]
    last = next(r for r in reversed(records) if "segmentation" in r)
    previous = next(r for r in reversed(records) if r.get("kind") in ("begin", "step"))
    step = {
        "kind": "step", "step": intent["step"], "pushed": intent["pushed"], "outcome": "unknown",
        "learnt": False, "moved": [False] * len(np.asarray(last["segmentation"]["reliable"])),
        "push": intent["push"],
        "report": None, "look_error": "the session ended during the push (no report); found on --resume",
        "segmentation": last["segmentation"], "counts_digest": previous.get("counts_digest"),
        "wall": intent.get("wall"),
    }  # fmt: skip
    if "error" in previous:
        step["error"] = previous["error"]
    return [*records, step]


def report_record(report) -> dict | None:
    """A ``PushReport`` as a log record (None if the push was interrupted before the arm answered)."""
    if report is None:  # interrupted before the arm answered
        return None
    return {
        "status": report.status.value,
        "reason": report.reason,
        "peak_force": report.peak_force,
        "duration_s": report.duration,
        "trajectory": report.trajectory[::10],
        "forces": report.forces[::10],
    }


def step_record(step, v, outcome, moved, feasible, scores, command, report, ep, timings) -> dict:
    """One line of ``log.jsonl`` after a push (the joints and forces of the push at every 10th reading)."""
    return {
        "kind": "step",
        "step": step,
        "pushed": v,
        "outcome": outcome,
        "learnt": outcome == "observed",
        "moved": moved,
        "feasible": feasible,
        "scores": scores,
        "push": push_record(command),
        "report": report_record(report),
        "segmentation": segmentation_record(ep.segmentation),
        "params": {"theta": ep.planner.params.theta, "pi": ep.planner.params.pi},
        "counts_digest": counts_digest(ep.planner.counts),
        "timings": timings,
    }
