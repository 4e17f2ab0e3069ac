"""``miil live``: Algorithm 1 on a robot, one push at a time, with a log that survives a crash.

    miil live --robot sim --actions 10 --out results/live            # the simulated PA-10, in-process
    miil live --robot sim --arm ur5e --actions 10 --out results/ur5e # the simulated UR5e
    miil bridge & miil live --robot ros --url ws://127.0.0.1:9090 ...  # any arm behind rosbridge
    miil live ... --resume                                            # continue an interrupted session

Each step: observe from the viewpoints, merge, segment (first step) or track, score every
candidate push, choose, check, push, and learn from the movement seen (``miil_jax.episode``;
the arm's side is ``hw.executor.Executor``: plan, safety envelope, execution, fault handling). Every step is
appended to ``DIR/log.jsonl`` and fsynced before the next one starts: what was seen, the
segments, the chosen push and its report, the parameters and counts, the timings. ``--resume``
rebuilds the state from the log (the counts are replayed from the logged pushes and checked
against the logged ones) and continues. A Ctrl-C (exit 130) or SIGTERM (exit 143: a service
manager's stop, ``docker stop``) stops the arm before the process exits; the log then ends with the
last complete step.

With ``--robot sim``, where the truth is known, each step also logs the average error per edge
and the session writes ``curves.csv`` and ``errors.png``. Pictures: ``DIR/session.rrd``, a Rerun
recording (cloud by segment and by most likely object, the push, the force trace, the posterior
per step), and ``DIR/steps/step_NN.png`` for those without the viewer.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import sys
import threading
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from miil_jax import episode, model, planner
from miil_jax.learning import ML_RESTART, Learning
from miil_jax.perception import REJECTIONS, SIDE_AIM, Aim, Segmentation
from robots import description
from studies import options
from studies.results import live_pictures, outputs
from studies.results.live_log import (
    SessionLog,
    counts_digest,
    invocation_seconds,
    jsonable,
    push_record,
    segmentation_from,
    segmentation_record,
    settle_dangling_push,
    step_record,
    steps_of,
)

__all__ = [
    "ARM_REJECTIONS", "OUTCOMES", "VIEWS", "Steps", "add_arguments", "check_options", "passed_over",
    "ros_table", "run", "views_of",
]  # fmt: skip

VIEWS = ((0.3, 0.0, 0.6), (0.35, -0.3, 0.5), (0.35, 0.3, 0.5))  # camera positions, as the study's


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """``miil live``'s options on ``parser``."""
    parser.add_argument(
        "--robot",
        choices=("sim", "ros"),
        default="sim",
        help="the simulated arm in-process, or an arm over rosbridge",
    )
    parser.add_argument(
        "--arm",
        default="pa10",
        help="the arm's description: pa10, ur5e, panda, or a path to an arm's MJCF (docs/hw.md, 'Arms'); "
        "its joints, limits and kinematics (and with --robot sim, the simulated arm)",
    )
    parser.add_argument("--url", default="ws://127.0.0.1:9090", help="rosbridge websocket (with --robot ros)")
    parser.add_argument(
        "--config", type=Path, default=None, help="TOML file with [ros], [safety] and [live] tables"
    )
    parser.add_argument(
        "--profile",
        default=None,
        help="with --robot ros: the arm's ROS driver (ur_robot_driver, franka_ros, or a .toml path; "
        "docs/hw.md, 'Driver profiles'): its topic, action and service names; --config's [ros] keys "
        "override it",
    )
    parser.add_argument("--actions", type=int, default=10, help="pushes in the session")
    parser.add_argument("--segments", type=int, default=30, help="segments (K)")
    parser.add_argument("--policy", choices=planner.POLICIES, default="informed", help="how to choose pushes")
    parser.add_argument("--seed", type=int, default=0, help="tie-breaking and (sim) the scene")
    parser.add_argument("--objects", type=int, default=4, help="objects on the table (sim)")
    parser.add_argument("--speed", type=float, default=1.0, help="simulated seconds per second (sim)")
    parser.add_argument("--push-speed", type=float, default=0.05, help="rod speed along a push, m/s")
    parser.add_argument("--out", type=Path, default=Path("results/live"), help="output folder")
    parser.add_argument("--resume", action="store_true", help="continue the session logged in --out")
    parser.add_argument(
        "--reconnect-timeout", type=float, default=30.0,
        help="seconds to wait for a dropped link to the arm to come back (--robot ros)",
    )  # fmt: skip
    parser.add_argument("--no-rerun", action="store_true", help="no Rerun recording")
    parser.add_argument("--no-png", action="store_true", help="no PNG per step")
    options.add_success_weighted(parser)
    options.add_learning(parser)


# ------------------------------------------------------------------------------------- the options
LENGTH, APPROACH = 0.06, 0.05  # m: the push past the contact, and the free travel before it
# What `miil live` writes into --out: a folder holding only these (and no logged step) is the
# leftover of a run that failed before its first step, which a plain rerun or --resume may reuse.
OWN_FILES = ("log.jsonl", "log.jsonl.tmp", "summary.json", "curves.csv", "errors.png", "steps")


def _finite(x) -> bool:
    return isinstance(x, int | float) and math.isfinite(x)


def check_options(args, config: dict):
    """Every option and config table, before anything starts (no robot, no folder, no JAX):
    returns ``(limits, episode config)`` or raises ``ValueError`` naming the first bad one."""
    from hw import safety
    from hw.ros.settings import RosConfig

    if args.actions < 1:
        raise ValueError(f"--actions must be >= 1; got {args.actions}")
    if args.segments < 2:
        raise ValueError(f"--segments must be >= 2; got {args.segments}")
    if args.objects < 1:
        raise ValueError(f"--objects must be >= 1; got {args.objects}")
    if not (_finite(args.speed) and args.speed > 0):
        raise ValueError(f"--speed must be a finite number > 0; got {args.speed}")
    if not (_finite(args.push_speed) and args.push_speed > 0):
        raise ValueError(f"--push-speed must be a finite number of m/s > 0; got {args.push_speed}")
    if not (_finite(args.reconnect_timeout) and args.reconnect_timeout >= 0):
        raise ValueError(f"--reconnect-timeout must be finite seconds >= 0; got {args.reconnect_timeout}")
    if args.robot == "ros" and not str(args.url).startswith(("ws://", "wss://")):
        raise ValueError(f"--url must be a ws:// or wss:// address; got {args.url!r}")
    unknown = sorted(set(config) - {"ros", "safety", "live"})
    if unknown:
        raise ValueError(f"--config: unknown tables {unknown}")
    arm = description.load(args.arm)  # ValueError naming the known arms
    limits = safety.limits_from_toml(config.get("safety", {}), base=safety.default_limits(arm=arm))
    if args.push_speed > limits.max_cartesian_speed:
        raise ValueError(
            f"--push-speed {args.push_speed} m/s is above the safety envelope's max_cartesian_speed "
            f"{limits.max_cartesian_speed} m/s: every push would be rejected"
        )
    if args.profile is not None and args.robot != "ros":
        raise ValueError("--profile names a ROS driver: it needs --robot ros")
    RosConfig.from_table(ros_table(config, arm, args.profile))  # a bad [ros] table is named now
    live = dict(config.get("live", {}))
    unknown = sorted(set(live) - {"episode"})
    if unknown:
        raise ValueError(f"[live] has unknown keys {unknown}; known: ['episode']")
    learning = options.learning_of(args)  # ValueError naming the field
    episode_options = {
        "success_weighted": args.success_weighted, "warmup": args.warmup, **live.get("episode", {})
    }  # fmt: skip
    unknown = sorted(set(episode_options) - set(episode.EpisodeConfig._fields))
    if unknown:
        raise ValueError(f"[live.episode] has unknown keys {unknown}; known: {episode.EpisodeConfig._fields}")
    aim = episode_options.pop("aim", True)  # the study's aim (`SIDE_AIM`); false: centre and normal only
    if aim is True:
        aim = SIDE_AIM
    elif aim is False:
        aim = None
    elif isinstance(aim, dict):
        bad = sorted(set(aim) - set(Aim._fields))
        if bad:
            raise ValueError(f"[live.episode.aim] has unknown keys {bad}; known: {Aim._fields}")
        aim = SIDE_AIM._replace(**aim)  # the fields given, the kept aim's for the rest
    else:
        raise ValueError(f"[live.episode] aim must be true, false or a table of Aim's fields; got {aim!r}")
    table = episode_options.pop("learning", {})  # [live.episode.learning]: fields over the options'
    if not isinstance(table, dict):
        raise ValueError(f"[live.episode] learning must be a table of Learning's fields; got {table!r}")
    try:
        learning = Learning.from_dict({**learning.as_dict(), **table})
    except ValueError as e:
        raise ValueError(f"[live.episode.learning]: {e}") from None
    if (
        isinstance(episode_options["warmup"], bool)
        or not isinstance(episode_options["warmup"], int)
        or (episode_options["warmup"] < 0)
    ):
        raise ValueError(f"--warmup must be an integer >= 0; got {episode_options['warmup']!r}")
    cfg = episode.EpisodeConfig(segments=args.segments, aim=aim, learning=learning, **episode_options)
    return limits, cfg


# ------------------------------------------------------------------------------------- the robot
def ros_table(config: dict, arm, profile=None) -> dict:
    """The ``[ros]`` table over ``profile``'s (a driver profile's name or path, or None), with the
    arm's joint names unless one of the two names them (a vendor driver's names are its own).

    Raises:
      ValueError: an unknown profile or a bad profile file.
    """
    from hw.ros.settings import profile_table

    table = {**(profile_table(profile) if profile is not None else {}), **config.get("ros", {})}
    table.setdefault("joint_names", list(description.load(arm).joint_names))
    return table


def _make_robot(args, config: dict, limits, make_driver=None):
    from hw.executor import Executor

    if make_driver is not None:
        driver = make_driver(args)
    elif args.robot == "sim":
        from sims.physics.driver import SimDriver

        driver = SimDriver(args.seed, objects=args.objects, speed=args.speed, arm=args.arm)
    else:
        from hw.ros.client import RosDriver

        driver = RosDriver(args.url, config=ros_table(config, args.arm, args.profile))
    return Executor(driver, limits=limits, arm=args.arm), driver


def views_of(cloud) -> episode.Views:
    """A base-frame ``hw.PointCloud`` as ``episode.Views`` (camera-frame points and poses)."""
    return episode.Views(
        jnp.asarray(cloud.in_camera_frames(), jnp.float32), jnp.asarray(cloud.colors, jnp.float32),
        jnp.asarray(cloud.valid, bool), jnp.asarray(cloud.camera_poses, jnp.float32),
    )  # fmt: skip


# ------------------------------------------------------------------------------------- the step
class Steps:
    """The jitted perception-level steps (compiled once per session; shapes are fixed)."""

    def __init__(self, cfg: episode.EpisodeConfig):
        self.cfg = cfg
        self.observe = jax.jit(lambda v, k: episode.observe(cfg, v, k))
        self.begin = jax.jit(lambda o, k: episode.begin(cfg, o, k))
        self.track = jax.jit(lambda ep, o: episode.track(cfg, ep, o))
        self.learn = jax.jit(lambda ep, v, moved, seg: episode.learn(cfg, ep, v, moved, seg))
        self.scores = jax.jit(lambda ep: planner.scores(ep.planner))
        # Aimed from the cloud the segments were last tracked in, as the physics study aims them.
        self.candidates = jax.jit(
            lambda ep, cloud: episode.candidates(cfg, ep, length=LENGTH, approach=APPROACH, cloud=cloud)
        )
        self.select = jax.jit(lambda ep, k, f, informed: episode.select(cfg, ep, k, f, informed))


def _truth(driver, obs, seg, cfg):
    """The simulator's ground truth of every segment (sim only: ``SimDriver.segment_truth``), a
    segment counted only where it is reliable: ``(g (K,), evaluated (K,))``."""
    g, evaluated = driver.segment_truth(obs, seg.labels, cfg)
    return g, evaluated & np.asarray(seg.reliable)


def _ours_only(out: Path) -> bool:
    """``out`` holds nothing but what `miil live` writes (see `OWN_FILES`)."""
    return all(p.name in OWN_FILES or (p.name.startswith("session") and p.suffix == ".rrd")
               for p in out.iterdir())  # fmt: skip


def run(args: argparse.Namespace, make_driver=None) -> dict:
    """Runs (or resumes) a live session; returns its summary (module docstring).

    ``make_driver(args)``, if given, builds the arm's driver instead of ``--robot`` (a simulator
    with faults injected, in the tests); the safety envelope and ``hw.executor.Executor`` are the same."""
    from hw.config import load_config
    from robots.interface import RobotError

    if not hasattr(args, "reconnect_timeout"):
        args.reconnect_timeout = 30.0
    if not hasattr(args, "arm"):
        args.arm = "pa10"
    if not hasattr(args, "profile"):
        args.profile = None
    config = load_config(args.config) if args.config else {}
    limits, cfg = check_options(args, config)
    out = Path(args.out)
    log = SessionLog(out / "log.jsonl")
    records = log.read() if out.is_dir() else []
    if records and not args.resume:
        raise ValueError(f"--out {out} holds a session: pass --resume to continue it, or another folder")
    if not records:
        if out.exists() and not out.is_dir():
            raise ValueError(f"--out {out} is not a folder")
        if out.exists() and any(out.iterdir()):
            if not _ours_only(out):
                what = "holds no session to continue" if args.resume else "is not empty"
                raise ValueError(f"--out {out} {what} (files other than a live session's): "
                                 "pass another folder")  # fmt: skip
            print(f"miil live: {out} holds no logged step (an earlier run failed before its first "
                  "step); starting the session afresh there", file=sys.stderr)  # fmt: skip
            _clear_leftovers(out)
        elif args.resume:
            print(f"miil live: --resume: {out} holds no logged step; starting the session afresh",
                  file=sys.stderr)  # fmt: skip
    names = ("robot", "arm", "segments", "policy", "seed", "objects", "push_speed", "success_weighted")
    setting = {n: getattr(args, n) for n in names}
    setting.update(learning=cfg.learning.as_dict(), warmup=cfg.warmup)
    records = settle_dangling_push(records)
    logged = records[0].get("setting") if records else None
    if isinstance(logged, dict) and "arm" not in logged:  # logged before --arm existed: the PA-10
        logged = {**logged, "arm": "pa10"}
    if isinstance(logged, dict) and "learning" not in logged:  # logged before the learning options
        logged = {**logged, "learning": ML_RESTART.as_dict(), "warmup": 0}
    if records and logged != setting:
        raise ValueError(
            f"--resume: the options differ from the logged session's {records[0].get('setting')}"
        )
    world = next((r["world"] for r in reversed(records) if r.get("world") is not None), None)
    robot, driver = _make_robot(args, config, limits, make_driver)
    if world is not None and hasattr(driver, "restore_world"):
        driver.restore_world(world)  # the simulated world exactly as the last logged step left it
    out.mkdir(parents=True, exist_ok=True)
    if records:
        log.truncate_to(records)
    earlier = invocation_seconds(records)
    invocation = max(earlier, default=0) + 1
    steps = Steps(cfg)
    key = jax.random.key(args.seed)
    recorder = None if args.no_rerun else live_pictures.Recorder(out, resumed=len(steps_of(records)))
    clock = _Clock(invocation)
    received = []  # the signal that interrupted the session (SIGINT or SIGTERM), if one did
    handler = _interrupt(robot.cancel, received)
    previous = {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        with robot:
            records = _session(args, robot, driver, steps, cfg, key, log, records, recorder, setting, clock)
    except RobotError as e:
        if recorder:
            recorder.close()
        logged = log.read()
        if not logged:
            _leave(1, f"miil live: the robot failed before the first step was logged: {e}; nothing was "
                      f"logged in {out}: run the same command again (with or without --resume) once the "
                      "robot is ready")  # fmt: skip
        _leave(1, f"miil live: the robot failed: {e}; {log.path} holds {len(steps_of(logged))} complete "
                  "steps (--resume continues)")  # fmt: skip
    except KeyboardInterrupt:
        if recorder:
            recorder.close()
        logged = log.read()
        where = (f"{log.path} holds {len(steps_of(logged))} complete steps (--resume continues)" if logged
                 else f"nothing was logged in {out} (run the same command again)")  # fmt: skip
        signum = received[0] if received else signal.SIGINT
        word = "terminated (SIGTERM)" if signum == signal.SIGTERM else "interrupted"
        _leave(128 + signum, f"\nmiil live: {word}; the arm was stopped and {where}")
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)
    truth = records[0].get("truth")
    taken = steps_of(records)
    seconds = {**earlier, invocation: clock.elapsed()}
    summary = {
        "steps": len(taken), "seconds": sum(seconds.values()),
        "invocations": [seconds[i] for i in sorted(seconds)], "log": str(log.path),
        "outcomes": {o: sum(r.get("outcome") == o for r in taken) for o in OUTCOMES},
    }  # fmt: skip
    if truth is not None:
        errors = [records[0]["error"], *(r["error"] for r in taken)]
        summary["error"] = errors
        live_pictures.write_curve(out, errors)
    if recorder:
        recorder.close()
    outputs.write_json(out / "summary.json", jsonable(summary), indent=1)
    return summary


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


class _Clock:
    """Seconds since this invocation started, stamped on every record (``wall``)."""

    def __init__(self, invocation: int):
        self.invocation, self.t0 = invocation, time.perf_counter()

    def elapsed(self) -> float:
        return time.perf_counter() - self.t0

    def stamp(self) -> dict:
        return {"invocation": self.invocation, "elapsed_s": self.elapsed()}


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


def _checkpoint(cancel):
    if cancel.is_set():
        raise KeyboardInterrupt


# How a step's push ended for the planner: its outcome was seen ("observed"), the envelope refused
# it and nothing moved ("rejected"), it ran but the look afterwards failed ("unknown": observed
# again before the next push, learnt from never), or the session was interrupted while it ran or
# while the camera looked ("interrupted": likewise).
OUTCOMES = ("observed", "rejected", "unknown", "interrupted")


def _world_of(driver):
    """The simulated world's exact state, or None for a real arm."""
    return driver.world_state() if hasattr(driver, "world_state") else None


def _truth_positions(args, driver):
    return driver.object_positions() if args.robot == "sim" else None


def _session(args, robot, driver, steps, cfg, key, log, records, recorder, setting, clock):
    """The steps of a session (module docstring); returns every record of the log."""
    from robots.interface import NotConnected, PushCommand, PushStatus, RobotError, SafetyViolation

    informed = args.policy == "informed"
    workspace = (cfg.workspace_lower, cfg.workspace_upper)  # the step pictures' fixed axes

    def look(k):
        t0 = time.perf_counter()
        cloud = robot.observe(VIEWS)
        t_observe = time.perf_counter() - t0
        return steps.observe(views_of(cloud), k), t_observe

    def write(record):
        record["wall"] = clock.stamp()
        log.append(record)
        records.append(json.loads(json.dumps(jsonable(record), allow_nan=False)))

    if not records:
        try:
            obs, t_observe = look(jax.random.fold_in(key, 0))
        except RobotError as e:  # a stale stream or a link that dropped: wait for it, unlogged
            if isinstance(e, SafetyViolation) or args.reconnect_timeout <= 0:
                raise
            _wait_for_link(args, robot, driver, None, 0, e)
            obs, t_observe = look(jax.random.fold_in(key, 0))
        ep = steps.begin(obs, jax.random.fold_in(key, 1))
        _say_if_sparse(cfg, obs, ep.segmentation, "the first look")
        truth = _truth(driver, obs, ep.segmentation, cfg) if args.robot == "sim" else None
        aim = None if cfg.aim is None else cfg.aim._asdict()
        begin = {
            "kind": "begin", "setting": setting,
            "episode_config": {**cfg._asdict(), "aim": aim, "learning": cfg.learning.as_dict()},
            "arm": {"name": robot.arm.name, "joint_names": list(robot.arm.joint_names)},
            "segmentation": segmentation_record(ep.segmentation), "timings": {"observe_s": t_observe},
            "truth": None if truth is None else {"objects": truth[0], "evaluated": truth[1]},
            "points": int(np.asarray(obs.cloud.valid).sum()),
            "world": _world_of(driver), "object_positions": _truth_positions(args, driver),
        }  # fmt: skip
        if truth is not None:
            begin["error"] = _error(ep, truth)
        write(begin)
        if recorder:
            recorder.step(0, obs, ep, None, None, None)
        if not args.no_png:
            live_pictures.write_step_png(Path(args.out) / "steps" / "step_00.png", obs, ep, None, None, None,
                                         step=0, error=begin.get("error"), workspace=workspace)  # fmt: skip
        stale = None
    else:
        ep = _rebuild(records, steps, cfg, key)
        obs = None
        stale = "resume"  # observe afresh: nothing between the sessions is credited to a push
    truth = records[0].get("truth")
    truth = None if truth is None else (np.asarray(truth["objects"]), np.asarray(truth["evaluated"], bool))
    done = len(steps_of(records))
    refused = np.zeros(cfg.segments, bool)  # pushes the envelope rejected since the last observation
    for step in range(done + 1, args.actions + 1):
        _checkpoint(robot.cancel)
        if stale is not None:  # a new baseline: tracked, never learnt from
            try:
                obs, t_observe = look(jax.random.fold_in(key, 3000 + step))
            except RobotError as e:
                if isinstance(e, SafetyViolation) or args.reconnect_timeout <= 0:
                    raise
                _wait_for_link(args, robot, driver, write, step, e)
                obs, t_observe = look(jax.random.fold_in(key, 3000 + step))
            seg, _ = steps.track(ep, obs)
            _say_if_sparse(cfg, obs, seg, f"the look before step {step}")
            ep = ep._replace(segmentation=seg)
            write({
                "kind": "observe", "before_step": step, "why": stale,
                "segmentation": segmentation_record(seg), "points": int(np.asarray(obs.cloud.valid).sum()),
                "timings": {"observe_s": t_observe},
                "object_positions": _truth_positions(args, driver),
            })  # fmt: skip
            print(f"miil live: observed afresh before step {step} ({stale}); nothing learnt from it",
                  flush=True)  # fmt: skip
            stale = None
            refused[:] = False
        timings = {}
        t0 = time.perf_counter()
        push = steps.candidates(ep, obs.cloud)
        reasons = [REJECTIONS[i] for i in np.asarray(push.reason).tolist()]
        commands = [PushCommand(np.asarray(push.contact[i], float), np.asarray(push.direction[i], float),
                                length=LENGTH, approach=APPROACH, speed=args.push_speed)
                    for i in range(cfg.segments)]  # fmt: skip
        # The paper's III-F: an infeasible or dangerous push is never chosen; the next most
        # informative feasible one is. Every push the aim kept is planned and checked by the arm
        # (IK reachability and the whole envelope, from the joints now), nothing sent.
        try:
            refusals = _arm_refusals(robot, commands, np.asarray(push.feasible) & ~refused)
        except RobotError as e:  # no fresh joint state to plan from: wait for the arm, then check again
            if isinstance(e, SafetyViolation) or args.reconnect_timeout <= 0:
                raise
            _wait_for_link(args, robot, driver, write, step, e)
            refusals = _arm_refusals(robot, commands, np.asarray(push.feasible) & ~refused)
        for i, why in enumerate(refusals):
            if why:
                reasons[i] = "unreachable" if why.startswith("ik:") else "envelope"
        feasible = np.asarray(push.feasible) & ~refused & np.array([not w for w in refusals])
        if not feasible.any():
            print(f"miil live: no feasible push ({_rejections(reasons)}, the others refused by the "
                  "controller since the last look); stopping", file=sys.stderr)  # fmt: skip
            break
        k_step = jax.random.fold_in(key, 1000 + step)
        scores = np.asarray(steps.scores(ep))
        v = int(steps.select(ep, k_step, jnp.asarray(feasible), informed))
        command = commands[v]
        passed = passed_over(v, scores, feasible, reasons, refusals, refused) if informed else []
        timings["choose_s"] = time.perf_counter() - t0
        report, look_error, moved = None, "", np.zeros(cfg.segments, bool)
        print(f"step {step}/{args.actions}: pushing segment {v}", flush=True)
        if passed:
            said = "; ".join(f"{p['segment']} ({_short(p['why'])})" for p in passed)
            print(
                f"step {step}/{args.actions}: passed over {len(passed)} more informative: {said}", flush=True
            )
        write({"kind": "push", "step": step, "pushed": v, "push": push_record(command)})  # before it runs
        try:
            t0 = time.perf_counter()
            report = robot.execute(command)
            timings["execute_s"] = time.perf_counter() - t0
            ran = report.status is not PushStatus.REJECTED  # a rejected push sent nothing: no action
            outcome = "observed" if ran else "rejected"
            lost = None  # the link lost during the push and not back in time
            if ran and report.status is PushStatus.COMMS_LOST and args.reconnect_timeout > 0:
                # The link dropped during the push: wait for it here, read the arm's state back (the
                # link record), then resolve the step by looking (observed) or, failing that, unknown.
                try:
                    _wait_for_link(args, robot, driver, write, step, NotConnected(report.reason), during=True)
                except NotConnected as e:
                    lost, outcome, look_error = e, "unknown", f"NotConnected: {e}"
            if ran and lost is None:
                _checkpoint(robot.cancel)
                t0 = time.perf_counter()
                try:
                    new_obs, timings["observe_s"] = look(jax.random.fold_in(key, 2000 + step))
                except RobotError as e:  # the push ran; what it did is unknown
                    outcome, look_error = "unknown", f"{type(e).__name__}: {e}"
                if outcome == "observed":
                    _checkpoint(robot.cancel)
                    t0 = time.perf_counter()
                    obs = new_obs
                    seg, seen = steps.track(ep, obs)
                    _say_if_sparse(cfg, obs, seg, f"the look after step {step}")
                    moved = np.asarray(seen.moved)
                    ep = jax.block_until_ready(steps.learn(ep, v, jnp.asarray(moved), seg))
                    timings["learn_s"] = time.perf_counter() - t0
        except KeyboardInterrupt:
            robot.stop()
            record = step_record(step, v, "interrupted", moved, feasible, scores, command, report, ep,
                                  timings)  # fmt: skip
            record.update(reasons=reasons, arm_refusals=refusals, passed_over=passed, world=_world_of(driver),
                          object_positions=_truth_positions(args, driver))  # fmt: skip
            if truth is not None:
                record["error"] = _error(ep, truth)
            write(record)
            raise
        rejected_now = np.arange(cfg.segments) == v
        refused = refused | rejected_now if outcome == "rejected" else np.zeros_like(refused)
        record = step_record(step, v, outcome, moved, feasible, scores, command, report, ep, timings)
        record["reasons"] = reasons
        record["arm_refusals"] = refusals
        record["passed_over"] = passed
        record["look_error"] = look_error or None
        record["points"] = int(np.asarray(obs.cloud.valid).sum()) if outcome == "observed" else None
        if truth is not None:
            record["error"] = _error(ep, truth)
        record["world"] = _world_of(driver)
        record["object_positions"] = _truth_positions(args, driver)
        write(record)
        if outcome == "observed":
            if recorder:
                recorder.step(step, obs, ep, command, report, v)
            if not args.no_png:
                live_pictures.write_step_png(
                    Path(args.out) / "steps" / f"step_{step:02d}.png",
                    obs,
                    ep,
                    command,
                    report,
                    v,
                    step=step,
                    error=record.get("error"),
                    workspace=workspace,
                )
        err = f", error {record['error']:.4f}" if "error" in record else ""
        status = report.status.value + (f": {report.reason}" if report.reason else "")
        if outcome == "unknown":
            stale = "unknown outcome"
            status += f"; the look afterwards failed ({look_error}): outcome unknown, observed again first"
        print(f"step {step}/{args.actions}: pushed {v} ({status}), {int(moved.sum())} segments "
              f"moved{err}, {sum(timings.values()):.1f} s; {_rejections(reasons)}", flush=True)  # fmt: skip
        if lost is not None:  # logged complete; the arm did not come back: end as before the next push
            raise lost
        if report.status is PushStatus.PROTECTIVE_STOP:
            print("miil live: the arm is in a protective stop; recover it, then --resume", file=sys.stderr)
            break
    return records


# What the arm adds to the aim's reasons (`REJECTIONS`): IK cannot reach a waypoint (the physics
# study's word), or another rule of the safety envelope refuses the plan (`arm_refusals` says which).
ARM_REJECTIONS = ("unreachable", "envelope")


def _say_if_sparse(cfg, obs, seg, which: str) -> None:
    """The console's line when a look is too sparse to trust (`episode.sparse_look`)."""
    why = episode.sparse_look(cfg, obs, seg)
    if why:
        print(f"miil live: {which} is too sparse to trust: {why}", file=sys.stderr, flush=True)


def _arm_refusals(robot, commands, candidates) -> list:
    """Per push: None where it is not a candidate, else ``robot.check``'s answer ("" = it would be
    sent; else the envelope's ``"rule: reason"``)."""
    return [robot.check(c) if ok else None for c, ok in zip(commands, candidates.tolist(), strict=True)]


def passed_over(v, scores, feasible, reasons, refusals, refused) -> list[dict]:
    """The pushes more informative than the chosen ``v`` (expected gain above its), most
    informative first, each with why it was passed over."""
    out = []
    for i in np.argsort(-scores, kind="stable").tolist():
        if scores[i] <= scores[v]:
            break
        if feasible[i]:  # as informative but not drawn (warm-up or success weighting): no reason
            why = "feasible, not chosen (warm-up or success weighting)"
        elif refusals[i]:
            why = f"{reasons[i]}: {refusals[i]}"
        elif refused[i]:
            why = "refused by the controller since the last look"
        else:
            why = reasons[i]
        out.append({"segment": i, "gain": float(scores[i]), "why": why})
    return out


def _short(text: str, width: int = 90) -> str:
    return text if len(text) <= width else text[: width - 3] + "..."


def _rejections(reasons) -> str:
    """The candidates in words: how many were feasible, and why the others were rejected."""
    counts = {n: reasons.count(n) for n in (*REJECTIONS, *ARM_REJECTIONS)}
    why = ", ".join(f"{c} {n}" for n, c in counts.items() if c and n != "ok")
    return f"{counts['ok']} of {len(reasons)} pushes feasible" + (f" (rejected: {why})" if why else "")


def _wait_for_link(args, robot, driver, write, step, error, during=False) -> None:
    """Waits at most ``--reconnect-timeout`` s for the arm to answer again: every attempt rebuilds
    the client (``driver.reconnect()``, where the driver has one: a new roslibpy client, topics
    and services registered again) and checks the arm's state (connected, a fresh joint state, no
    protective stop); attempts back off from 0.5 s to 8 s. Logs a ``link`` record either way
    (with ``write``; None before the log has begun; ``during``: the link was lost during step
    ``step``'s push, else before it), with the arm's state read back when it is (joints, protective
    stop), and raises ``NotConnected`` if the arm did not come back."""
    from robots.interface import NotConnected, RobotError

    print(f"miil live: the arm does not answer ({type(error).__name__}: {error}); waiting up to "
          f"{args.reconnect_timeout:g} s for the link", file=sys.stderr, flush=True)  # fmt: skip
    t0, delay, attempts, last = time.monotonic(), 0.5, 0, str(error)
    lost = f"{type(error).__name__}: {error}"
    where = {"during_step": step} if during else {"before_step": step}
    log = write or (lambda record: None)
    while True:
        _checkpoint(robot.cancel)
        attempts += 1
        try:
            if hasattr(driver, "reconnect"):
                driver.reconnect()
            state = robot.state()
            if state.ok:
                waited = time.monotonic() - t0
                log({"kind": "link", **where, "lost": lost, "ok": True, "attempts": attempts,
                     "waited_s": waited, "joints": state.joints,
                     "protective_stop": state.protective_stop})  # fmt: skip
                print(f"miil live: the link is back after {waited:.1f} s ({attempts} attempts)",
                      file=sys.stderr)  # fmt: skip
                return
            last = "protective stop" if state.protective_stop else "no fresh joint state"
        except RobotError as e:
            last = f"{type(e).__name__}: {e}"
        if time.monotonic() - t0 + delay > args.reconnect_timeout:
            log({"kind": "link", **where, "lost": lost, "ok": False, "attempts": attempts,
                 "waited_s": time.monotonic() - t0, "last": last})  # fmt: skip
            raise NotConnected(
                f"the arm did not come back within --reconnect-timeout {args.reconnect_timeout:g} s "
                f"({attempts} attempts; last: {last})"
            )
        time.sleep(delay)
        delay = min(2 * delay, 8.0)


def _error(ep, truth) -> float:
    g, evaluated = truth
    q = planner.posterior(ep.planner)
    return float(model.average_edge_error(q, model.same_object(jnp.asarray(g)), jnp.asarray(evaluated)))


def _rebuild(records, steps, cfg, key):
    """The episode after the last logged record: counts replayed from the pushes learnt from (and
    checked against the logged digests), the segmentation of the last step or fresh observation."""
    like = planner.init(cfg.segments, cfg.learning.start())
    seg0 = records[0]["segmentation"]
    template = Segmentation(*(jnp.asarray(np.asarray(seg0[n])) for n in Segmentation._fields))
    ep = episode.Episode(template, like)
    for r in records[1:]:
        if r["kind"] == "observe":
            ep = ep._replace(segmentation=segmentation_from(r["segmentation"], template))
            continue
        if r["kind"] != "step" or not r["learnt"]:  # a link record, or a push not learnt from
            continue
        seg = segmentation_from(r["segmentation"], template)
        ep = steps.learn(ep, r["pushed"], jnp.asarray(np.asarray(r["moved"], bool)), seg)
        if counts_digest(ep.planner.counts) != r["counts_digest"]:
            raise ValueError(f"--resume: replayed counts differ from the logged ones at step {r['step']}")
    return ep
