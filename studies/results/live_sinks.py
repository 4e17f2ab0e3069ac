"""Where a live session's steps go: the log, the Rerun recording, the PNGs, the console.

The session (``studies.live_session``) says what happened, one event at a time, to every ``Sink``
in its list; each sink keeps what it shows and ignores the rest:

    event       record                      LogSink  RerunSink  PngSink  ConsoleSink
    begun       begin (the first look)      line     step 0     step_00  -
    looked      observe (a fresh look)      line     -          -        "observed afresh ..."
    pushing     push (before it runs)       line     -          -        "pushing segment v", passed over
    stepped     step (the push's end)       line     if seen    if seen  "pushed v (status) ..."
    kept        link, an interrupted step   line     -          -        -
    note        a remark                    -        -          -        stderr

``Frame`` carries what the pictures draw of a step whose outcome was seen.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Any, NamedTuple, Protocol

from miil_jax.perception import REJECTIONS
from studies.results import live_pictures
from studies.results.live_log import ARM_REJECTIONS, SessionLog, jsonable

__all__ = ["ConsoleSink", "Frame", "LogSink", "PngSink", "RerunSink", "Sink", "rejections"]


class Frame(NamedTuple):
    """A look the pictures draw: the step (0: the first look), what was seen and the push before it."""

    step: int
    obs: Any  # episode.Observation
    ep: Any  # episode.Episode after the look (and what was learnt from it)
    command: Any = None  # robots.interface.PushCommand (None: the first look)
    report: Any = None  # robots.interface.PushReport
    pushed: int | None = None  # the segment pushed


class Sink(Protocol):
    """One output of a live session; a method it does not use does nothing (the table above)."""

    def begun(self, record: dict, frame: Frame) -> None:
        """The first look: its ``begin`` record."""

    def looked(self, record: dict) -> None:
        """A fresh look before a step (an ``observe`` record): tracked, never learnt from."""

    def pushing(self, record: dict, passed: list[dict]) -> None:
        """A push about to run (its ``push`` record) and the more informative ones passed over."""

    def stepped(self, record: dict, frame: Frame | None) -> None:
        """A step's end (its ``step`` record); ``frame`` where its outcome was seen, else None."""

    def kept(self, record: dict) -> None:
        """A record for the log alone: a ``link`` record, or a step the session was interrupted in."""

    def note(self, text: str) -> None:
        """A remark for whoever watches (a sparse look, a link lost and back, why the session stops)."""

    def close(self) -> None:
        """The session is over (or interrupted): flush what is kept."""


class LogSink(Sink):
    """``log.jsonl`` (``SessionLog``): every record, stamped with this invocation's clock, written
    and fsynced before the session goes on; ``records`` holds them all as the log reads them back."""

    def __init__(self, log: SessionLog, records: list[dict], invocation: int):
        self.log, self.records, self.invocation = log, records, invocation
        self.t0 = time.perf_counter()

    def elapsed(self) -> float:
        """Seconds since this invocation started."""
        return time.perf_counter() - self.t0

    def write(self, record: dict) -> None:
        record["wall"] = {"invocation": self.invocation, "elapsed_s": self.elapsed()}
        self.log.append(record)
        self.records.append(json.loads(json.dumps(jsonable(record), allow_nan=False)))

    def begun(self, record, frame):
        self.write(record)

    def looked(self, record):
        self.write(record)

    def pushing(self, record, passed):
        self.write(record)

    def stepped(self, record, frame):
        self.write(record)

    def kept(self, record):
        self.write(record)


class RerunSink(Sink):
    """``DIR/session.rrd`` (``live_pictures.Recorder``): every look seen, the push before it."""

    def __init__(self, out: Path, resumed: int):
        self.recorder = live_pictures.Recorder(out, resumed=resumed)

    def begun(self, record, frame):
        self._draw(frame)

    def stepped(self, record, frame):
        if frame is not None:
            self._draw(frame)

    def _draw(self, f: Frame) -> None:
        self.recorder.step(f.step, f.obs, f.ep, f.command, f.report, f.pushed)

    def close(self):
        self.recorder.close()


class PngSink(Sink):
    """``DIR/steps/step_NN.png`` (``live_pictures.write_step_png``) of every look seen, on the fixed
    axes of ``workspace`` (the episode's ``(lower, upper)``)."""

    def __init__(self, out: Path, workspace):
        self.out, self.workspace = Path(out), workspace

    def begun(self, record, frame):
        self._draw(frame, record)

    def stepped(self, record, frame):
        if frame is not None:
            self._draw(frame, record)

    def _draw(self, f: Frame, record: dict) -> None:
        live_pictures.write_step_png(
            self.out / "steps" / f"step_{f.step:02d}.png", f.obs, f.ep, f.command, f.report, f.pushed,
            step=f.step, error=record.get("error"), workspace=self.workspace,
        )  # fmt: skip


class ConsoleSink(Sink):
    """The console: a line per push on stdout (its number of ``actions``), remarks on stderr."""

    def __init__(self, actions: int):
        self.actions = actions

    def looked(self, record):
        print(f"miil live: observed afresh before step {record['before_step']} ({record['why']}); "
              "nothing learnt from it", flush=True)  # fmt: skip

    def pushing(self, record, passed):
        step = f"step {record['step']}/{self.actions}"
        print(f"{step}: pushing segment {record['pushed']}", flush=True)
        if passed:
            said = "; ".join(f"{p['segment']} ({_short(p['why'])})" for p in passed)
            print(f"{step}: passed over {len(passed)} more informative: {said}", flush=True)

    def stepped(self, record, frame):
        report = record["report"]
        err = f", error {record['error']:.4f}" if "error" in record else ""
        status = report["status"] + (f": {report['reason']}" if report["reason"] else "")
        if record["outcome"] == "unknown":
            status += (f"; the look afterwards failed ({record['look_error']}): outcome unknown, "
                       "observed again first")  # fmt: skip
        moved, seconds = int(sum(bool(m) for m in record["moved"])), sum(record["timings"].values())
        print(f"step {record['step']}/{self.actions}: pushed {record['pushed']} ({status}), {moved} segments "
              f"moved{err}, {seconds:.1f} s; {rejections(record['reasons'])}", flush=True)  # fmt: skip

    def note(self, text):
        print(text, file=sys.stderr, flush=True)


def _short(text: str, width: int = 90) -> str:
    return text if len(text) <= width else text[: width - 3] + "..."


def rejections(reasons) -> str:
    """The candidates in words: how many were feasible, and why the others were rejected."""
    counts = {n: reasons.count(n) for n in (*REJECTIONS, *ARM_REJECTIONS)}
    why = ", ".join(f"{c} {n}" for n, c in counts.items() if c and n != "ok")
    return f"{counts['ok']} of {len(reasons)} pushes feasible" + (f" (rejected: {why})" if why else "")
