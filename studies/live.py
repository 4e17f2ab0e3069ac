"""``miil live``: Algorithm 1 on a robot, one push at a time, with a log that survives a crash.

    miil live --robot sim --actions 10 --out results/live            # the simulated PA-10, in-process
    miil bridge & miil live --robot ros --url ws://127.0.0.1:9090 ...  # any arm behind rosbridge
    miil live ... --resume                                            # continue an interrupted session

Each step: observe from the viewpoints, merge, segment (first step) or track, score every
candidate push, choose, check, push, and learn from the movement seen (``miil_jax.episode``;
the arm's side is ``hw.Arm``: plan, safety envelope, execution, fault handling). Every step is
appended to ``DIR/log.jsonl`` and fsynced before the next one starts: what was seen, the
segments, the chosen push and its report, the parameters and counts, the timings. ``--resume``
rebuilds the state from the log (the counts are replayed from the logged pushes and checked
against the logged ones) and continues. A Ctrl-C stops the arm before the process exits; the log
then ends with the last complete step.

With ``--robot sim``, where the truth is known, each step also logs the average error per edge
and the session writes ``curves.csv`` and ``errors.png``. Pictures: ``DIR/session.rrd``, a Rerun
recording (cloud by segment and by most likely object, the push, the force trace, the posterior
per step), and ``DIR/steps/step_NN.png`` for those without the viewer.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import signal
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from miil_jax import episode, model, planner
from miil_jax.perception import Segmentation
from studies import live_pictures, options, outputs

__all__ = ["VIEWS", "SessionLog", "Steps", "add_arguments", "run", "views_of"]

VIEWS = ((0.3, 0.0, 0.6), (0.35, -0.3, 0.5), (0.35, 0.3, 0.5))  # camera positions, as the study's


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--robot",
        choices=("sim", "ros"),
        default="sim",
        help="the simulated PA-10 in-process, or an arm over rosbridge",
    )
    parser.add_argument("--url", default="ws://127.0.0.1:9090", help="rosbridge websocket (with --robot ros)")
    parser.add_argument(
        "--config", type=Path, default=None, help="TOML file with [ros], [safety] and [live] tables"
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
    parser.add_argument("--no-rerun", action="store_true", help="no Rerun recording")
    parser.add_argument("--no-png", action="store_true", help="no PNG per step")
    options.add_success_weighted(parser)


# ------------------------------------------------------------------------------------- the log
def _jsonable(x):
    """Plain JSON values (arrays to lists; NaN and infinities, which strict JSON lacks, to null)."""
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if hasattr(x, "tolist"):  # arrays and numpy scalars (a numpy NaN too)
        return _jsonable(x.tolist())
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
                f.write(json.dumps(_jsonable(r), allow_nan=False) + "\n")
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, self.path)

    def append(self, record: dict) -> None:
        with open(self.path, "a") as f:
            f.write(json.dumps(_jsonable(record), allow_nan=False) + "\n")
            f.flush()
            os.fsync(f.fileno())


def _counts_digest(counts) -> str:
    return hashlib.sha256(np.ascontiguousarray(np.asarray(counts, np.float32)).tobytes()).hexdigest()[:16]


def _segmentation_record(seg: Segmentation) -> dict:
    return {name: np.asarray(getattr(seg, name)) for name in seg._fields}


def _segmentation_from(record: dict, like: Segmentation) -> Segmentation:
    return Segmentation(*(jnp.asarray(np.asarray(record[n]), getattr(like, n).dtype) for n in like._fields))


# ------------------------------------------------------------------------------------- the robot
def _make_robot(args, config: dict):
    from hw import safety
    from hw.arm import Arm

    limits = safety.limits_from_toml(config.get("safety", {}))
    if args.push_speed > limits.max_cartesian_speed:
        raise ValueError(
            f"--push-speed {args.push_speed} m/s is above the safety envelope's max_cartesian_speed "
            f"{limits.max_cartesian_speed} m/s: every push would be rejected"
        )
    if args.robot == "sim":
        from sims.physics.driver import SimDriver

        driver = SimDriver(args.seed, objects=args.objects, speed=args.speed)
    else:
        from hw.ros import RosDriver

        driver = RosDriver(args.url, config=config.get("ros", {}))
    return Arm(driver, limits=limits), driver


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
        self.learn = jax.jit(episode.learn)
        self.scores = jax.jit(lambda ep: planner.scores(ep.planner))
        self.candidates = jax.jit(
            lambda ep, length, approach: episode.candidates(cfg, ep, length=length, approach=approach)
        )
        self.select = jax.jit(lambda ep, k, f, informed: episode.select(cfg, ep, k, f, informed))


def _truth(driver, obs, seg, k):
    """Majority object of every segment's points (sim only): ``(g (K,), evaluated (K,))``."""
    objects = np.concatenate(driver.frame_objects[-len(VIEWS) :])  # (V * P,) the views just taken
    row = np.asarray(obs.index).reshape(-1)
    labels = np.asarray(seg.labels)
    segment = np.where(row >= 0, labels[np.maximum(row, 0)], -1)
    g, evaluated = np.zeros(k, int), np.zeros(k, bool)
    for s in range(k):
        obj = objects[(segment == s) & (objects >= 0)]
        if obj.size:
            values, counts = np.unique(obj, return_counts=True)
            g[s] = values[counts.argmax()]
            evaluated[s] = obj.size >= 5 and counts.max() >= 0.8 * obj.size and g[s] > 0
    return g, evaluated & np.asarray(seg.reliable)


def run(args: argparse.Namespace) -> dict:
    """Runs (or resumes) a live session; returns its summary (module docstring)."""
    from hw.config import load_config
    from robots.interface import RobotError

    if args.actions < 1 or args.segments < 2 or args.speed <= 0 or args.push_speed <= 0:
        raise ValueError("--actions >= 1, --segments >= 2, --speed > 0 and --push-speed > 0 are required")
    config = load_config(args.config) if args.config else {}
    out = Path(args.out)
    log = SessionLog(out / "log.jsonl")
    records = log.read() if args.resume else []
    if args.resume and not records:
        raise ValueError(f"--resume: {log.path} holds no session to continue")
    if not args.resume and out.exists() and any(out.iterdir()):
        raise ValueError(
            f"--out {out} is not empty: pass --resume to continue its session, or another folder"
        )
    names = ("robot", "segments", "policy", "seed", "objects", "push_speed", "success_weighted")
    setting = {n: getattr(args, n) for n in names}
    if records and records[0].get("setting") != setting:
        raise ValueError(
            f"--resume: the options differ from the logged session's {records[0].get('setting')}"
        )
    episode_options = {"success_weighted": args.success_weighted, **config.get("live", {}).get("episode", {})}
    unknown = sorted(set(episode_options) - set(episode.EpisodeConfig._fields))
    if unknown:
        raise ValueError(f"[live.episode] has unknown keys {unknown}; known: {episode.EpisodeConfig._fields}")
    cfg = episode.EpisodeConfig(segments=args.segments, **episode_options)
    robot, driver = _make_robot(args, config)  # checks the options against the envelope first
    out.mkdir(parents=True, exist_ok=True)
    if args.resume:
        log.truncate_to(records)
    steps = Steps(cfg)
    key = jax.random.key(args.seed)
    recorder = None if args.no_rerun else live_pictures.Recorder(out, resumed=len(records))
    t_session = time.perf_counter()
    previous = signal.signal(signal.SIGINT, _interrupt(robot.cancel))
    try:
        with robot:
            records = _session(args, robot, driver, steps, cfg, key, log, records, recorder, setting)
    except RobotError as e:
        if recorder:
            recorder.close()
        done = len(log.read()) - 1
        raise SystemExit(
            f"miil live: the robot failed: {e}; {log.path} holds {done} complete steps (--resume continues)"
        ) from None
    except KeyboardInterrupt:
        if recorder:
            recorder.close()
        print(f"\nmiil live: interrupted; the arm was stopped and {log.path} holds {len(log.read()) - 1} "
              "complete steps (--resume continues)", file=sys.stderr)  # fmt: skip
        raise SystemExit(130) from None
    finally:
        signal.signal(signal.SIGINT, previous)
    truth = records[0].get("truth")
    summary = {"steps": len(records) - 1, "seconds": time.perf_counter() - t_session, "log": str(log.path)}
    if truth is not None:
        errors = [records[0]["error"], *(r["error"] for r in records[1:])]
        summary["error"] = errors
        live_pictures.write_curve(out, errors)
    if recorder:
        recorder.close()
    outputs.write_json(out / "summary.json", _jsonable(summary), indent=1)
    return summary


def _interrupt(cancel):
    """A SIGINT handler that never loses the interrupt: Python may deliver KeyboardInterrupt
    inside a callback that swallows it (JAX's garbage-collection hook does), so the handler also
    sets ``cancel``, which the arm's watch loop and every step check."""

    def handler(signum, frame):
        cancel.set()
        raise KeyboardInterrupt

    return handler


def _checkpoint(cancel):
    if cancel.is_set():
        raise KeyboardInterrupt


def _session(args, robot, driver, steps, cfg, key, log, records, recorder, setting):
    """The steps of a session (module docstring); returns every record of the log."""
    from robots.interface import PushCommand, PushStatus

    informed = args.policy == "informed"
    if not records:
        t0 = time.perf_counter()
        cloud = robot.observe(VIEWS)
        t_observe = time.perf_counter() - t0
        obs = steps.observe(views_of(cloud), jax.random.fold_in(key, 0))
        ep = steps.begin(obs, jax.random.fold_in(key, 1))
        truth = _truth(driver, obs, ep.segmentation, cfg.segments) if args.robot == "sim" else None
        begin = {
            "kind": "begin", "setting": setting, "episode_config": cfg._asdict(),
            "segmentation": _segmentation_record(ep.segmentation), "timings": {"observe_s": t_observe},
            "truth": None if truth is None else {"objects": truth[0], "evaluated": truth[1]},
            "points": int(np.asarray(obs.cloud.valid).sum()),
        }  # fmt: skip
        if truth is not None:
            begin["error"] = _error(ep, truth)
        log.append(begin)
        records = [json.loads(json.dumps(_jsonable(begin), allow_nan=False))]
        if recorder:
            recorder.step(0, obs, ep, None, None, None)
    else:
        ep = _rebuild(records, steps, cfg, key)
        obs = None
    truth = records[0].get("truth")
    truth = None if truth is None else (np.asarray(truth["objects"]), np.asarray(truth["evaluated"], bool))
    done = len(records) - 1
    refused = np.zeros(cfg.segments, bool)  # pushes the envelope rejected since the last observation
    for step in range(done + 1, args.actions + 1):
        _checkpoint(robot.cancel)
        timings = {}
        t0 = time.perf_counter()
        push = steps.candidates(ep, 0.06, 0.05)
        feasible = np.asarray(push.feasible) & ~refused
        if not feasible.any():
            print(
                "miil live: no feasible push (no reliable segment inside the workspace); stopping",
                file=sys.stderr,
            )
            break
        k_step = jax.random.fold_in(key, 1000 + step)
        scores = np.asarray(steps.scores(ep))
        v = int(steps.select(ep, k_step, jnp.asarray(feasible), informed))
        command = PushCommand(np.asarray(push.contact[v], float), np.asarray(push.direction[v], float),
                              length=0.06, approach=0.05, speed=args.push_speed)  # fmt: skip
        timings["choose_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        report = robot.execute(command)
        timings["execute_s"] = time.perf_counter() - t0
        learnt = report.status is not PushStatus.REJECTED  # a rejected push sent nothing: no action
        refused = np.zeros_like(refused) if learnt else refused | (np.arange(cfg.segments) == v)
        moved = np.zeros(cfg.segments, bool)
        if learnt:
            _checkpoint(robot.cancel)
            t0 = time.perf_counter()
            cloud = robot.observe(VIEWS)
            timings["observe_s"] = time.perf_counter() - t0
            _checkpoint(robot.cancel)
            t0 = time.perf_counter()
            obs = steps.observe(views_of(cloud), jax.random.fold_in(key, 2000 + step))
            seg, seen = steps.track(ep, obs)
            moved = np.asarray(seen.moved)
            ep = jax.block_until_ready(steps.learn(ep, v, jnp.asarray(moved), seg))
            timings["learn_s"] = time.perf_counter() - t0
        record = _step_record(step, v, learnt, moved, feasible, scores, command, report, ep, timings)
        record["points"] = int(np.asarray(obs.cloud.valid).sum()) if learnt else None
        if truth is not None:
            record["error"] = _error(ep, truth)
        log.append(record)
        records.append(record)
        if recorder and obs is not None:
            recorder.step(step, obs, ep, command, report, v)
        if not args.no_png and obs is not None:
            live_pictures.write_step_png(
                Path(args.out) / "steps" / f"step_{step:02d}.png", obs, ep, command, report, v
            )
        err = f", error {record['error']:.4f}" if "error" in record else ""
        print(f"step {step}/{args.actions}: pushed {v} ({report.status.value}), {int(moved.sum())} segments "
              f"moved{err}, {sum(timings.values()):.1f} s", flush=True)  # fmt: skip
        if report.status is PushStatus.PROTECTIVE_STOP:
            print("miil live: the arm is in a protective stop; recover it, then --resume", file=sys.stderr)
            break
    return records


def _step_record(step, v, learnt, moved, feasible, scores, command, report, ep, timings) -> dict:
    """One line of ``log.jsonl`` after a push (the joints and forces of the push at every 10th reading)."""
    return {
        "kind": "step",
        "step": step,
        "pushed": v,
        "learnt": learnt,
        "moved": moved,
        "feasible": feasible,
        "scores": scores,
        "push": {
            "contact": command.contact,
            "direction": command.direction,
            "length": command.length,
            "approach": command.approach,
            "speed": command.speed,
        },
        "report": {
            "status": report.status.value,
            "reason": report.reason,
            "peak_force": report.peak_force,
            "duration_s": report.duration,
            "trajectory": report.trajectory[::10],
            "forces": report.forces[::10],
        },
        "segmentation": _segmentation_record(ep.segmentation),
        "params": {"theta": ep.planner.params.theta, "pi": ep.planner.params.pi},
        "counts_digest": _counts_digest(ep.planner.counts),
        "timings": timings,
    }


def _error(ep, truth) -> float:
    g, evaluated = truth
    q = planner.posterior(ep.planner)
    return float(model.average_edge_error(q, model.same_object(jnp.asarray(g)), jnp.asarray(evaluated)))


def _rebuild(records, steps, cfg, key):
    """The episode after the last logged step: its segmentation, and counts replayed from the pushes."""
    like = planner.init(cfg.segments)
    seg0 = records[0]["segmentation"]
    template = Segmentation(*(jnp.asarray(np.asarray(seg0[n])) for n in Segmentation._fields))
    ep = episode.Episode(template, like)
    for r in records[1:]:
        if not r["learnt"]:
            continue
        seg = _segmentation_from(r["segmentation"], template)
        ep = steps.learn(ep, r["pushed"], jnp.asarray(np.asarray(r["moved"], bool)), seg)
        if _counts_digest(ep.planner.counts) != r["counts_digest"]:
            raise ValueError(f"--resume: replayed counts differ from the logged ones at step {r['step']}")
    return ep
