"""``miil live``: Algorithm 1 on a robot, one push at a time, with a log that survives a crash.

    miil live --robot sim --actions 10 --out results/live            # the simulated PA-10, in-process
    miil live --robot sim --arm ur5e --actions 10 --out results/ur5e # the simulated UR5e
    miil bridge & miil live --robot ros --url ws://127.0.0.1:9090 ...  # any arm behind rosbridge
    miil live ... --resume                                            # continue an interrupted session

Each step: observe from the viewpoints, merge, segment (first step) or track, score every
candidate push, choose, check, push, and learn from the movement seen (``miil_jax.episode``;
the arm's side is ``hw.executor.Executor``: plan, safety envelope, execution, fault handling). Every
step is appended to ``DIR/log.jsonl`` and fsynced before the next one starts: what was seen, the
segments, the chosen push and its report, the parameters and counts, the timings. ``--resume``
rebuilds the state from the log (the counts are replayed from the logged pushes and checked
against the logged ones) and continues. A Ctrl-C (exit 130) or SIGTERM (exit 143: a service
manager's stop, ``docker stop``) stops the arm before the process exits; the log then ends with the
last complete step.

Where the driver knows the truth (``robots.interface.GroundTruth``: the simulator), each step also
logs the average error per edge and the session writes ``curves.csv`` and ``errors.png``.
Pictures: ``DIR/session.rrd``, a Rerun recording (cloud by segment and by most likely object, the
push, the force trace, the posterior per step), and ``DIR/steps/step_NN.png`` for those without the
viewer.

This module is the command: its options frozen once (``studies.live_options.LiveOptions``) and
checked, ``--out`` opened (a session to continue, or a folder to start in), the arm built, the
session (``studies.live_session.Session``) run with its outputs as sinks
(``studies.results.live_sinks``) under its signal handlers, and the summary written.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import threading
from pathlib import Path

from miil_jax.learning import ML_RESTART
from robots.interface import RobotError, WorldSnapshot
from studies.live_options import LiveOptions, add_arguments, check_options, ros_table
from studies.live_session import Session
from studies.results import live_pictures, outputs
from studies.results.live_log import (
    OUTCOMES,
    SessionLog,
    invocation_seconds,
    jsonable,
    settle_dangling_push,
    steps_of,
)
from studies.results.live_sinks import ConsoleSink, LogSink, PngSink, RerunSink

__all__ = ["OWN_FILES", "add_arguments", "run"]

# What `miil live` writes into --out: a folder holding only these (and no logged step) is the
# leftover of a run that failed before its first step, which a plain rerun or --resume may reuse.
OWN_FILES = ("log.jsonl", "log.jsonl.tmp", "summary.json", "curves.csv", "errors.png", "steps")
# The options a resumed session must share with the logged one (the begin record's `setting`).
SETTING = ("robot", "arm", "segments", "policy", "seed", "objects", "push_speed", "success_weighted")


def run(args: argparse.Namespace, make_driver=None) -> dict:
    """Runs (or resumes) a live session; returns its summary (module docstring).

    ``args``: ``add_arguments``'s parsed options (frozen here, once, into ``LiveOptions``).
    ``make_driver(options)``, if given, builds the arm's driver instead of ``--robot`` (a simulator
    with faults injected, in the tests); the safety envelope and ``hw.executor.Executor`` are the
    same."""
    from hw.config import load_config

    o = LiveOptions.from_args(args)
    config = load_config(o.config) if o.config else {}
    limits, cfg = check_options(o, config)
    out = Path(o.out)
    log = SessionLog(out / "log.jsonl")
    records = _records_to_continue(o, out, log)
    setting = {n: getattr(o, n) for n in SETTING}
    setting.update(learning=cfg.learning.as_dict(), warmup=cfg.warmup)
    records = settle_dangling_push(records)
    _check_setting(records, setting)
    world = next((r["world"] for r in reversed(records) if r.get("world") is not None), None)
    robot, driver = _make_robot(o, config, limits, make_driver)
    if world is not None and isinstance(driver, WorldSnapshot):
        driver.restore_world(world)  # the simulated world exactly as the last logged step left it
    out.mkdir(parents=True, exist_ok=True)
    if records:
        log.truncate_to(records)
    earlier = invocation_seconds(records)
    logged = LogSink(log, records, invocation=max(earlier, default=0) + 1)
    sinks = [logged]
    if not o.no_rerun:
        sinks.append(RerunSink(out, resumed=len(steps_of(records))))
    if not o.no_png:
        sinks.append(PngSink(out, workspace=(cfg.workspace_lower, cfg.workspace_upper)))
    sinks.append(ConsoleSink(o.actions))
    _drive(Session(o, cfg, robot, driver, sinks), records, setting, log, out)
    truth = records[0].get("truth")
    taken = steps_of(records)
    seconds = {**earlier, logged.invocation: logged.elapsed()}
    summary = {
        "steps": len(taken), "seconds": sum(seconds.values()),
        "invocations": [seconds[i] for i in sorted(seconds)], "log": str(log.path),
        "outcomes": {name: sum(r.get("outcome") == name for r in taken) for name in OUTCOMES},
    }  # fmt: skip
    if truth is not None:
        errors = [records[0]["error"], *(r["error"] for r in taken)]
        summary["error"] = errors
        live_pictures.write_curve(out, errors)
    for sink in sinks:
        sink.close()
    outputs.write_json(out / "summary.json", jsonable(summary), indent=1)
    return summary


def _records_to_continue(o: LiveOptions, out: Path, log: SessionLog) -> list[dict]:
    """The logged session ``--out`` holds (with ``--resume``), or none: a folder to start in (empty,
    absent, or the leftover of a run that failed before its first step, cleared)."""
    records = log.read() if out.is_dir() else []
    if records and not o.resume:
        raise ValueError(f"--out {out} holds a session: pass --resume to continue it, or another folder")
    if records:
        return records
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} is not a folder")
    if out.exists() and any(out.iterdir()):
        if not _ours_only(out):
            what = "holds no session to continue" if o.resume else "is not empty"
            raise ValueError(f"--out {out} {what} (files other than a live session's): pass another folder")
        print(f"miil live: {out} holds no logged step (an earlier run failed before its first "
              "step); starting the session afresh there", file=sys.stderr)  # fmt: skip
        _clear_leftovers(out)
    elif o.resume:
        print(f"miil live: --resume: {out} holds no logged step; starting the session afresh",
              file=sys.stderr)  # fmt: skip
    return records


def _check_setting(records: list[dict], setting: dict) -> None:
    """A resumed session's options are the logged session's (``ValueError`` if not)."""
    logged = records[0].get("setting") if records else None
    if isinstance(logged, dict) and "arm" not in logged:  # logged before --arm existed: the PA-10
        logged = {**logged, "arm": "pa10"}
    if isinstance(logged, dict) and "learning" not in logged:  # logged before the learning options
        logged = {**logged, "learning": ML_RESTART.as_dict(), "warmup": 0}
    if records and logged != setting:
        raise ValueError(
            f"--resume: the options differ from the logged session's {records[0].get('setting')}"
        )


def _make_robot(o: LiveOptions, config: dict, limits, make_driver=None):
    from hw.executor import Executor

    if make_driver is not None:
        driver = make_driver(o)
    elif o.robot == "sim":
        from sims.physics.driver import SimDriver

        driver = SimDriver(o.seed, objects=o.objects, speed=o.speed, arm=o.arm)
    else:
        from hw.ros.client import RosDriver

        driver = RosDriver(o.url, config=ros_table(config, o.arm, o.profile))
    return Executor(driver, limits=limits, arm=o.arm), driver


def _drive(session: Session, records: list[dict], setting: dict, log: SessionLog, out: Path) -> None:
    """Runs ``session`` with the arm connected and SIGINT/SIGTERM handled; a robot failure or a
    signal ends the process (``_leave``) saying what the log holds."""
    robot = session.robot
    received = []  # the signal that interrupted the session (SIGINT or SIGTERM), if one did
    handler = _interrupt(robot.cancel, received)
    previous = {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        with robot:
            session.run(records, setting)
    except RobotError as e:
        for sink in session.sinks:
            sink.close()
        logged = log.read()
        if not logged:
            _leave(1, f"miil live: the robot failed before the first step was logged: {e}; nothing was "
                      f"logged in {out}: run the same command again (with or without --resume) once the "
                      "robot is ready")  # fmt: skip
        _leave(1, f"miil live: the robot failed: {e}; {log.path} holds {len(steps_of(logged))} complete "
                  "steps (--resume continues)")  # fmt: skip
    except KeyboardInterrupt:
        for sink in session.sinks:
            sink.close()
        logged = log.read()
        where = (f"{log.path} holds {len(steps_of(logged))} complete steps (--resume continues)" if logged
                 else f"nothing was logged in {out} (run the same command again)")  # fmt: skip
        signum = received[0] if received else signal.SIGINT
        word = "terminated (SIGTERM)" if signum == signal.SIGTERM else "interrupted"
        _leave(128 + signum, f"\nmiil live: {word}; the arm was stopped and {where}")
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)


def _ours_only(out: Path) -> bool:
    """``out`` holds nothing but what `miil live` writes (see `OWN_FILES`)."""
    return all(p.name in OWN_FILES or (p.name.startswith("session") and p.suffix == ".rrd")
               for p in out.iterdir())  # fmt: skip


def _leave(code: int, message: str):
    """Ends the session with ``message`` on stderr and exit ``code``. The log is safe by now; as the
    cli does for its other commands, the ``miil`` process leaves with ``os._exit``: XLA's and the
    simulator's threads can crash the interpreter's shutdown under them (a segmentation fault,
    exit -11, seen after a Ctrl-C). Called from other code (a test, a notebook) it raises
    ``SystemExit``."""
    print(message, file=sys.stderr, flush=True)
    command = os.path.basename(sys.argv[0]) in ("miil", "cli.py") if sys.argv else False
    if command and threading.current_thread() is threading.main_thread():
        sys.stdout.flush()
        os._exit(code)
    raise SystemExit(code)


def _clear_leftovers(out: Path) -> None:
    """Removes what a run that logged nothing left in ``out`` (only `OWN_FILES` and recordings)."""
    import shutil

    for p in out.iterdir():
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p)
        else:
            p.unlink()


def _interrupt(cancel, received):
    """The SIGINT and SIGTERM handler (a service manager's stop, ``docker stop``: as Ctrl-C, exit
    128 + the signal) that never loses the interrupt: Python may deliver KeyboardInterrupt
    inside a callback that swallows it (JAX's garbage-collection hook does), so the handler also
    sets ``cancel``, which the arm's watch loop and every step check; the first signal's number
    is appended to ``received``."""

    def handler(signum, frame):
        if not received:
            received.append(signum)
        cancel.set()
        raise KeyboardInterrupt

    return handler
