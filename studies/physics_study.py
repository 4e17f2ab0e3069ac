"""``miil study --sim physics``: the paired study with MuJoCo MJX physics and a ray-cast camera.

Paired trials: trial i of both policies starts from the same scene (same key). Both policies run
in one batch of 2 x trials scenes (the policy is a traced flag), sharded over all local devices
along the batch axis with `jax.sharding`, so the same command uses one GPU or several. Trials
whose physics produced NaN or exploding states are reported (`physics.json`) and dropped with their
pair before the statistics, never averaged in.

Outputs (`--out`): curves.csv, curves.npz, summary.json, errors.png from `studies.results.report` (the
same files and keys as the abstract study; curves.npz laid out as `studies.results.curves` says),
physics.json (timings, failures, stopped pushes, `studies.results.physics_metrics`), and frame_*.png of
the first informed trial (`studies.results.frames`).

`--flip` is used only with `--movement truth`, as the probability of flipping each observed bit.

The outputs appear in `--out` complete or not at all (`studies.results.outputs`): the study works in
`.OUT.partial` beside it and saves a checkpoint there (`checkpoint/`: the loop state and the
records so far) every `--checkpoint-every` actions and after every chunk of scenes; an interrupted
run keeps that folder, and `--resume` continues from its last checkpoint with the same results as
an uninterrupted run (the options must be the same).
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import math
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from miil_jax import episode
from miil_jax.perception import SIDE_AIM, Aim
from sims.physics import batch, camera, env, loop, memory, native
from studies import options, physics_ray
from studies.results import curves, frames, outputs, physics_metrics, report

__all__ = ["AIMS", "add_arguments", "configs", "push_env", "run", "ttest_pair"]

# How `--push` aims (None: at the segment centre against its normal, the paper's push).
AIMS = {"side": SIDE_AIM, "careful": Aim(), "legacy": None}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Physics-only options; sets the physics defaults of the common options."""
    parser.set_defaults(objects=4, segments=30, actions=15, trials=100)
    parser.add_argument(
        "--movement",
        choices=("perception", "truth"),
        default="perception",
        help="detect movement by tracking segments, or from the simulator's ground truth",
    )
    parser.add_argument(
        "--width", type=int, default=camera.CameraConfig().width, help="camera image width (pixels)"
    )
    parser.add_argument(
        "--height", type=int, default=camera.CameraConfig().height, help="camera image height (pixels)"
    )
    parser.add_argument(
        "--batch", type=int, default=0, help="scenes per device batch (0: all 2 x trials at once)"
    )
    parser.add_argument(
        "--ttest",
        type=int,
        nargs=2,
        default=None,
        metavar=("RANDOM", "INFORMED"),
        help="action counts of the headline paired t-test (default: the paper's 8 6, "
        "scaled down when --actions is smaller)",
    )
    parser.add_argument("--frames", type=int, default=3, help="PNG frames of the first informed trial")
    options.add_engine(parser)
    parser.add_argument(
        "--push", choices=tuple(AIMS), default="side",
        help="side (default): the compliant, slow push aimed from the cloud, and where a segment's "
        "own face cannot be pushed, the best of 8 side pushes of the object under it (docs/physics.md, "
        "'Side pushes'; about 3x the time per action on a CPU); careful: the aimed push of the segment's "
        "own face only (the default before issue 22: most segments get no push); legacy: the stiff "
        "0.15 m/s push at the segment centre of the studies before it",
    )  # fmt: skip
    defaults = env.EnvConfig()
    parser.add_argument(
        "--settle-time", type=float, default=defaults.settle_time,
        help="simulated seconds the scene settles after each push's retract",
    )  # fmt: skip
    parser.add_argument(
        "--retract-time", type=float, default=defaults.retract_time,
        help="simulated seconds of the rod's retract after each push",
    )  # fmt: skip
    parser.add_argument(
        "--time-limit", type=float, default=0.0,
        help="soft limit in seconds (0: none): no action starts that would run past it, judged by the "
        "last action after the first (which compiles); the results then cover the actions done by "
        "every trial",
    )  # fmt: skip
    parser.add_argument(
        "--checkpoint-every", type=int, default=5,
        help="save a checkpoint (in .OUT.partial beside --out) every N actions and after every chunk of "
        "scenes (0: none)",
    )  # fmt: skip
    parser.add_argument(
        "--resume", action="store_true",
        help="continue an interrupted run from its last checkpoint (same options; same results as "
        "an uninterrupted run)",
    )  # fmt: skip
    parser.add_argument(
        "--ray", metavar="auto|ADDRESS", default=None,
        help="run the trial pairs as Ray tasks in chunks (native engine; auto: a running cluster, else "
        "a local one on 127.0.0.1); the same curves as without it (pip install 'miil-jax[ray]')",
    )  # fmt: skip
    parser.add_argument(
        "--ray-chunk", type=int, default=0, metavar="TRIALS",
        help="with --ray: trials per task, both policies together (0: one chunk per task slot)",
    )  # fmt: skip


def configs(args):
    """``(EnvConfig, LoopConfig)`` of the physics study's parsed options; ``ValueError`` names a bad
    option."""
    times = {
        "--settle-time": args.settle_time,
        "--retract-time": args.retract_time,
        "--time-limit": args.time_limit,
    }
    for flag, value in times.items():  # NaN too: a --time-limit of NaN was no limit at all
        if not (math.isfinite(value) and value >= 0):
            raise ValueError(f"{flag} must be a finite number of seconds >= 0; got {value}")
    legacy = getattr(args, "push", "careful") == "legacy"
    env_cfg = env.default_config(
        objects=args.objects, settle_time=args.settle_time, retract_time=args.retract_time,
        **(env.LEGACY_PUSH if legacy else {}),
    )  # fmt: skip
    if args.width < 4 or args.height < 4:
        raise ValueError("--width and --height must be at least 4")
    if args.trials < 1 or args.actions < 1:
        raise ValueError("--trials and --actions must be at least 1")
    if args.batch < 0 or args.checkpoint_every < 0 or args.frames < 0 or getattr(args, "workers", 0) < 0:
        raise ValueError("--batch, --checkpoint-every, --frames and --workers must be >= 0")
    if getattr(args, "ray", None) is not None:
        if getattr(args, "ray_chunk", 0) < 0:
            raise ValueError(f"--ray-chunk must be >= 0 (0: one chunk per task slot), got {args.ray_chunk}")
        if options.engine_of(args) != "mujoco":
            raise ValueError("--ray runs the native engine: use --engine mujoco (or auto on a CPU)")
        if args.time_limit:
            raise ValueError("--time-limit cannot be combined with --ray (the chunks run side by side)")
        if args.batch:
            raise ValueError("--batch is the in-process chunk; with --ray use --ray-chunk")
    elif getattr(args, "ray_chunk", 0):
        raise ValueError("--ray-chunk needs --ray")
    flip = args.flip if args.movement == "truth" else 0.0
    loop_cfg = loop.LoopConfig(
        episode=episode.EpisodeConfig(
            segments=args.segments, success_weighted=args.success_weighted,
            aim=AIMS[getattr(args, "push", "side")], learning=options.learning_of(args), warmup=args.warmup,
        ),
        movement=args.movement, flip=flip, camera=camera.CameraConfig(width=args.width, height=args.height),
    )  # fmt: skip
    return env_cfg, loop_cfg


def ttest_pair(requested, actions: int) -> tuple[int, int]:
    """(random, informed) action counts of the headline t-test: `requested` (None: the paper's
    8 vs 6, scaled down when there are fewer actions), checked against `actions`."""
    if requested is not None:
        r, i = requested
    else:
        r, i = (8, 6) if actions >= 8 else (actions, max(1, actions - 1))
    if not (0 <= r <= actions and 0 <= i <= actions):
        raise ValueError(f"--ttest {r} {i} outside 0..{actions}")
    return int(r), int(i)


def run(args: argparse.Namespace) -> dict:
    """Runs (or with `args.resume` continues) the study and writes its outputs to `args.out`, all
    or nothing (module docstring); returns the summary."""
    env_cfg, loop_cfg = configs(args)
    ttest = ttest_pair(args.ttest, args.actions)
    memory.check_memory(
        args.batch or 2 * args.trials, args.segments, args.width, args.height, len(loop_cfg.views)
    )
    resume = getattr(args, "resume", False)
    with outputs.output_dir(args.out, args.overwrite, resumable=True, resume=resume) as work:
        return _run(args, env_cfg, loop_cfg, ttest, work)


def checkpoint_config(args, env_cfg, loop_cfg) -> dict:
    """What a checkpoint must have been made with for `--resume` to give the uninterrupted results."""
    names = ("trials", "actions", "objects", "segments", "movement", "seed", "width", "height", "batch")
    config = {n: getattr(args, n) for n in names}
    engine = options.engine_of(args)
    config.update(env=dataclasses.asdict(env_cfg), loop=repr(loop_cfg), engine=engine)
    if getattr(args, "ray", None) is not None:  # a checkpoint of chunks (studies.physics_ray)
        config.update(ray=True, ray_chunk=args.ray_chunk)
    if engine == "mjx":  # the native engine's results do not depend on its workers or devices
        config["devices"] = len(jax.devices())
    return json.loads(json.dumps(config, allow_nan=False))  # as the manifest holds it


def push_env(env_cfg: env.EnvConfig, engine: str = "mjx", workers: int = 0) -> env.PushSetup:
    """The environment of `engine` ("mjx": `env.PushEnv`, "mujoco": `native.NativeEnv` with
    `workers` processes, 0: one per core), one per configuration, so that a second run in the
    process reuses its compiled loop (`sims.physics.batch` caches it per env object and loop config)."""
    try:
        return _cached_env(env_cfg, engine, workers)
    except TypeError:  # a configuration that cannot be hashed
        return _make_env(env_cfg, engine, workers)


def _make_env(env_cfg, engine, workers):
    if engine == "mjx":
        return env.PushEnv(env_cfg)
    if engine == "mujoco":
        return native.NativeEnv(env_cfg, workers=workers or None)
    raise ValueError(f"engine must be 'mujoco' or 'mjx', got {engine!r}")


_cached_env = functools.lru_cache(maxsize=2)(_make_env)


def _run(args, env_cfg, loop_cfg, ttest, out) -> dict:
    t_start = time.perf_counter()
    checked = checkpoint_config(args, env_cfg, loop_cfg)
    resume = None
    if getattr(args, "resume", False):
        arrays, manifest = outputs.read_checkpoint(out / outputs.CHECKPOINT)
        theirs = manifest["config"]
        differ = sorted(k for k in set(theirs) | set(checked) if theirs.get(k) != checked.get(k))
        if differ:
            there = ", ".join(f"{k}: {theirs.get(k)!r} there, {checked.get(k)!r} here" for k in differ)
            raise ValueError(
                f"--resume: the options differ from the interrupted run's ({there}); rerun with its "
                "options, or without --resume and with --overwrite to discard it"
            )
        resume = (arrays, manifest["progress"])

    def save(arrays, meta):
        outputs.check_interrupt()  # a Ctrl-C that a callback swallowed stops the run here
        outputs.write_checkpoint(out / outputs.CHECKPOINT, arrays, {"config": checked, "progress": meta})

    engine = options.engine_of(args)
    keys = jax.random.split(jax.random.key(args.seed), args.trials)
    outputs.phase("run")
    if getattr(args, "ray", None) is not None:
        env_obj = None
        result, timings = physics_ray.run(
            env_cfg, loop_cfg, keys, args.actions, address=args.ray, pairs=args.ray_chunk,
            save=save if args.checkpoint_every else None, resume=resume, progress=not args.no_progress,
        )  # fmt: skip
    else:
        env_obj = push_env(env_cfg, engine, getattr(args, "workers", 0))
        keys = jnp.concatenate([keys, keys])  # paired: the same scenes for both policies
        informed = jnp.arange(2 * args.trials) < args.trials
        timings = {}
        result = batch.run_batches(
            env_obj, loop_cfg, keys, informed, args.actions, batch=args.batch,
            progress=not args.no_progress, timings=timings, time_limit=args.time_limit or None,
            save=save if args.checkpoint_every else None, checkpoint_every=args.checkpoint_every,
            resume=resume,
        )  # fmt: skip
    outputs.phase("write")
    actions = timings["actions_done"]  # fewer than asked when --time-limit was reached
    if actions < 1:
        raise RuntimeError(f"--time-limit {args.time_limit} s was reached before the first action")
    if actions < args.actions:
        print(f"physics study: {actions} of {args.actions} actions done within --time-limit", file=sys.stderr)
        if max(ttest) > actions:
            ttest = ttest_pair(None, actions)
    n = args.trials
    bad = result["unstable"][:n] | result["unstable"][n:]
    keep = ~bad
    errors = {"informed": result["errors"][:n][keep], "random": result["errors"][n:][keep]}
    config = {
        "sim": "physics",
        "engine": engine,
        "trials": n,
        "actions": actions,
        "actions_requested": args.actions,
        "objects": args.objects,
        "segments": args.segments,
        "movement": args.movement,
        "flip": loop_cfg.flip,
        "seed": args.seed,
        "width": args.width,
        "height": args.height,
        "batch": args.batch,
        "success_weighted": loop_cfg.episode.success_weighted,
        "warmup": loop_cfg.episode.warmup,
        "learning": loop_cfg.episode.learning.as_dict(),
        "settle_time": env_cfg.settle_time,
        "retract_time": env_cfg.retract_time,
        "trials_used": int(keep.sum()),
    }
    if keep.sum() == 0:
        raise ValueError("every trial produced an unstable physics state: nothing to report")
    summary = report.write_study_outputs(
        out,
        errors,
        config,
        title=f"physics simulation: {args.objects} objects, {args.segments} segments",
        ttest_actions=ttest,
        extra_arrays={name: result[name] for name in curves.PHYSICS},
    )
    pngs = frames.write_frames(out, result["frames"], args.frames) if args.frames > 0 else []
    steps_per_action = sum(env_cfg.phase_steps())
    wall = time.perf_counter() - t_start
    action_s = timings["action_s"]
    median = float(np.median(action_s[1:])) if len(action_s) > 1 else None
    physics = {
        "unstable_trials": np.where(result["unstable"])[0].tolist(),
        "pairs_dropped": int(bad.sum()),
        "stopped_fraction": float(result["stopped"].mean()),
        "segments_evaluated_mean": float(result["segments_evaluated"].mean()),
        "feasible_mean": float(result["feasible"].mean()),
        "movement_vs_truth": physics_metrics.movement_accuracy(result),
        "push_outcomes": physics_metrics.push_outcomes(result, n),
        "chunk_scenes": timings["chunk_scenes"],
        "init_s": timings["init_s"],
        "first_action_s (includes compile)": action_s[0] if action_s else None,
        "action_s_median": median,
        "physics_steps_per_action": steps_per_action,
        "simulated_steps_per_s": timings["chunk_scenes"] * steps_per_action / median if median else None,
        "wall_s": wall,
        "engine": engine,
        "workers": getattr(env_obj, "workers", None) if env_obj is not None else 1,  # --ray: 1 per task
        "engine_s": timings.get("engine_s"),
        "devices": [str(d) for d in jax.devices()],
        "frames": pngs,
    }
    physics["resumed"] = resume is not None
    if "ray" in timings:
        physics["ray"] = timings["ray"]
    _nulls(physics["movement_vs_truth"], "NaN displacements (unstable physics) in every segment counted")
    outputs.write_json(out / "physics.json", physics)
    keys = ("pairs_dropped", "wall_s", "simulated_steps_per_s", "movement_vs_truth")
    summary["physics"] = {k: physics[k] for k in keys}
    return summary


def _nulls(d: dict, why: str) -> None:
    """Replaces each non-finite float of `d` by null with `why` beside it (strict JSON)."""
    for k, v in list(d.items()):
        if isinstance(v, float) and outputs.finite_or_null(v) is None:
            d[k], d[f"{k}_why"] = None, why
