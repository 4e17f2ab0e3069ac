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
from miil_jax.learning import Learning
from miil_jax.perception import SIDE_AIM, Aim
from sims.physics import batch, camera, env, loop, memory, native
from studies import options, physics_ray
from studies.results import curves, frames, outputs, physics_metrics, report

__all__ = [
    "AIMS", "PhysicsOptions", "add_arguments", "checkpoint_config", "configs", "engine_workers", "push_env",
    "run", "ttest_pair",
]  # fmt: skip

# How `--push` aims (None: at the segment centre against its normal, the paper's push).
AIMS = {"side": SIDE_AIM, "careful": Aim(), "legacy": None}

_LEARNING, _ENV, _CAMERA = Learning(), env.EnvConfig(), camera.CameraConfig()


@dataclasses.dataclass(frozen=True)
class PhysicsOptions:
    """The options of ``miil study --sim physics``, frozen once from the parsed command line
    (``from_args``) and passed down; the defaults are the command's (``PhysicsOptions()`` is
    ``miil study --sim physics`` with no options). The learning options are ``add_learning``'s, as
    parsed (``learning`` makes the ``Learning``)."""

    sim: str = "physics"
    trials: int = 100
    actions: int = 15
    objects: int = 4
    segments: int = 30
    flip: float = 0.1
    seed: int = 0
    out: str = "results/study-physics"
    overwrite: bool = False
    no_progress: bool = False
    success_weighted: bool = False
    prior: str = _LEARNING.prior
    prior_strength: float = _LEARNING.prior_strength
    init_theta: tuple[float, float, float, float] = _LEARNING.init_theta
    init_pi: float = _LEARNING.init_pi
    em_start: str = "warm" if _LEARNING.warm_start else "restart"
    em_iters: int = _LEARNING.iterations
    em_tol: float = _LEARNING.tol
    em_method: str = _LEARNING.method
    pi_update: str = _LEARNING.pi_update
    labels: str = _LEARNING.labels
    warmup: int = 0
    movement: str = "perception"
    width: int = _CAMERA.width
    height: int = _CAMERA.height
    batch: int = 0
    ttest: tuple[int, int] | None = None
    frames: int = 3
    engine: str = "auto"
    workers: int = 0
    push: str = "side"
    settle_time: float = _ENV.settle_time
    retract_time: float = _ENV.retract_time
    time_limit: float = 0.0
    checkpoint_every: int = 5
    resume: bool = False
    ray: str | None = None
    ray_chunk: int = 0

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> PhysicsOptions:
        """The parsed options, every one of them (an option missing or unknown is a ``TypeError``:
        the namespace is that of ``miil study --sim physics``'s parser); lists as tuples."""
        values = dict(vars(args))
        missing = sorted({f.name for f in dataclasses.fields(cls)} - set(values))
        if missing:
            raise TypeError(f"not the options of miil study --sim physics: {missing} missing")
        for name in ("ttest", "init_theta"):
            if values[name] is not None:
                values[name] = tuple(values[name])
        return cls(**values)

    @property
    def learning(self) -> Learning:
        """The checked ``Learning`` of the learning options (``options.learning_of``)."""
        return options.learning_of(self)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Physics-only options; sets the physics defaults of the common options."""
    d = PhysicsOptions()
    parser.set_defaults(objects=d.objects, segments=d.segments, actions=d.actions, trials=d.trials)
    parser.add_argument(
        "--movement",
        choices=("perception", "truth"),
        default=d.movement,
        help="detect movement by tracking segments, or from the simulator's ground truth",
    )
    parser.add_argument("--width", type=int, default=d.width, help="camera image width (pixels)")
    parser.add_argument("--height", type=int, default=d.height, help="camera image height (pixels)")
    parser.add_argument(
        "--batch", type=int, default=d.batch, help="scenes per device batch (0: all 2 x trials at once)"
    )
    parser.add_argument(
        "--ttest",
        type=int,
        nargs=2,
        default=d.ttest,
        metavar=("RANDOM", "INFORMED"),
        help="action counts of the headline paired t-test (default: the paper's 8 6, "
        "scaled down when --actions is smaller)",
    )
    parser.add_argument("--frames", type=int, default=d.frames, help="PNG frames of the first informed trial")
    options.add_engine(parser)
    parser.add_argument(
        "--push", choices=tuple(AIMS), default=d.push,
        help="side (default): the compliant, slow push aimed from the cloud, and where a segment's "
        "own face cannot be pushed, the best of 8 side pushes of the object under it (docs/physics.md, "
        "'Side pushes'; about 3x the time per action on a CPU); careful: the aimed push of the segment's "
        "own face only (the default before issue 22: most segments get no push); legacy: the stiff "
        "0.15 m/s push at the segment centre of the studies before it",
    )  # fmt: skip
    parser.add_argument(
        "--settle-time", type=float, default=d.settle_time,
        help="simulated seconds the scene settles after each push's retract",
    )  # fmt: skip
    parser.add_argument(
        "--retract-time", type=float, default=d.retract_time,
        help="simulated seconds of the rod's retract after each push",
    )  # fmt: skip
    parser.add_argument(
        "--time-limit", type=float, default=d.time_limit,
        help="soft limit in seconds (0: none): no action starts that would run past it, judged by the "
        "last action after the first (which compiles); the results then cover the actions done by "
        "every trial",
    )  # fmt: skip
    parser.add_argument(
        "--checkpoint-every", type=int, default=d.checkpoint_every,
        help="save a checkpoint (in .OUT.partial beside --out) every N actions and after every chunk of "
        "scenes (0: none)",
    )  # fmt: skip
    parser.add_argument(
        "--resume", action="store_true",
        help="continue an interrupted run from its last checkpoint (same options; same results as "
        "an uninterrupted run)",
    )  # fmt: skip
    parser.add_argument(
        "--ray", metavar="auto|ADDRESS", default=d.ray,
        help="run the trial pairs as Ray tasks in chunks (native engine; auto: a running cluster, else "
        "a local one on 127.0.0.1); the same curves as without it (pip install 'miil-jax[ray]')",
    )  # fmt: skip
    parser.add_argument(
        "--ray-chunk", type=int, default=d.ray_chunk, metavar="TRIALS",
        help="with --ray: trials per task, both policies together (0: one chunk per task slot)",
    )  # fmt: skip


def configs(opts: PhysicsOptions) -> tuple[env.EnvConfig, loop.LoopConfig]:
    """``(EnvConfig, LoopConfig)`` of the physics study's options; ``ValueError`` names a bad
    option."""
    times = {
        "--settle-time": opts.settle_time,
        "--retract-time": opts.retract_time,
        "--time-limit": opts.time_limit,
    }
    for flag, value in times.items():  # NaN too: a --time-limit of NaN was no limit at all
        if not (math.isfinite(value) and value >= 0):
            raise ValueError(f"{flag} must be a finite number of seconds >= 0; got {value}")
    env_cfg = env.default_config(
        objects=opts.objects, settle_time=opts.settle_time, retract_time=opts.retract_time,
        **(env.LEGACY_PUSH if opts.push == "legacy" else {}),
    )  # fmt: skip
    if opts.width < 4 or opts.height < 4:
        raise ValueError("--width and --height must be at least 4")
    if opts.trials < 1 or opts.actions < 1:
        raise ValueError("--trials and --actions must be at least 1")
    if opts.batch < 0 or opts.checkpoint_every < 0 or opts.frames < 0 or opts.workers < 0:
        raise ValueError("--batch, --checkpoint-every, --frames and --workers must be >= 0")
    if opts.ray is not None:
        if opts.ray_chunk < 0:
            raise ValueError(f"--ray-chunk must be >= 0 (0: one chunk per task slot), got {opts.ray_chunk}")
        if options.engine_of(opts) != "mujoco":
            raise ValueError("--ray runs the native engine: use --engine mujoco (or auto on a CPU)")
        if opts.time_limit:
            raise ValueError("--time-limit cannot be combined with --ray (the chunks run side by side)")
        if opts.batch:
            raise ValueError("--batch is the in-process chunk; with --ray use --ray-chunk")
    elif opts.ray_chunk:
        raise ValueError("--ray-chunk needs --ray")
    flip = opts.flip if opts.movement == "truth" else 0.0
    loop_cfg = loop.LoopConfig(
        episode=episode.EpisodeConfig(
            segments=opts.segments, success_weighted=opts.success_weighted, aim=AIMS[opts.push],
            learning=opts.learning, warmup=opts.warmup,
        ),
        movement=opts.movement, flip=flip, camera=camera.CameraConfig(width=opts.width, height=opts.height),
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
    """``miil study --sim physics``: its options frozen (``PhysicsOptions.from_args``), the study run
    (or with ``--resume`` continued) and its outputs written to ``--out``, all or nothing (module
    docstring); returns the summary."""
    opts = PhysicsOptions.from_args(args)
    env_cfg, loop_cfg = configs(opts)
    ttest = ttest_pair(opts.ttest, opts.actions)
    memory.check_memory(
        opts.batch or 2 * opts.trials, opts.segments, opts.width, opts.height, len(loop_cfg.views)
    )
    with outputs.output_dir(opts.out, opts.overwrite, resumable=True, resume=opts.resume) as work:
        return _run(opts, env_cfg, loop_cfg, ttest, work)


def checkpoint_config(opts: PhysicsOptions, env_cfg, loop_cfg) -> dict:
    """What a checkpoint must have been made with for `--resume` to give the uninterrupted results."""
    names = ("trials", "actions", "objects", "segments", "movement", "seed", "width", "height", "batch")
    config = {n: getattr(opts, n) for n in names}
    engine = options.engine_of(opts)
    config.update(env=dataclasses.asdict(env_cfg), loop=repr(loop_cfg), engine=engine)
    if opts.ray is not None:  # a checkpoint of chunks (studies.physics_ray)
        config.update(ray=True, ray_chunk=opts.ray_chunk)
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


def engine_workers(env_obj: env.PushSetup) -> int | None:
    """The worker processes of a native environment (None for MJX, which has none)."""
    return env_obj.workers if isinstance(env_obj, native.NativeEnv) else None


def _run(opts: PhysicsOptions, env_cfg, loop_cfg, ttest, out) -> dict:
    """The study in the work folder ``out``: simulated (``_simulate``), its pairs with unstable
    physics dropped, its outputs written (``report.write_study_outputs``, frames, ``physics.json``)."""
    t_start = time.perf_counter()
    result, timings, workers, resumed = _simulate(opts, env_cfg, loop_cfg, out)
    outputs.phase("write")
    actions = timings["actions_done"]  # fewer than asked when --time-limit was reached
    if actions < 1:
        raise RuntimeError(f"--time-limit {opts.time_limit} s was reached before the first action")
    if actions < opts.actions:
        print(f"physics study: {actions} of {opts.actions} actions done within --time-limit", file=sys.stderr)
        if max(ttest) > actions:
            ttest = ttest_pair(None, actions)
    n = opts.trials
    bad = result["unstable"][:n] | result["unstable"][n:]
    keep = ~bad
    errors = {"informed": result["errors"][:n][keep], "random": result["errors"][n:][keep]}
    if keep.sum() == 0:
        raise ValueError("every trial produced an unstable physics state: nothing to report")
    summary = report.write_study_outputs(
        out,
        errors,
        _summary_config(opts, env_cfg, loop_cfg, actions, int(keep.sum())),
        title=f"physics simulation: {opts.objects} objects, {opts.segments} segments",
        ttest_actions=ttest,
        extra_arrays={name: result[name] for name in curves.PHYSICS},
    )
    pngs = frames.write_frames(out, result["frames"], opts.frames) if opts.frames > 0 else []
    physics = _physics_facts(result, timings, env_cfg, n, bad, time.perf_counter() - t_start)
    physics.update(
        engine=options.engine_of(opts), workers=workers, engine_s=timings.get("engine_s"),
        devices=[str(d) for d in jax.devices()], frames=pngs, resumed=resumed,
    )  # fmt: skip
    if "ray" in timings:
        physics["ray"] = timings["ray"]
    _nulls(physics["movement_vs_truth"], "NaN displacements (unstable physics) in every segment counted")
    outputs.write_json(out / "physics.json", physics)
    keys = ("pairs_dropped", "wall_s", "simulated_steps_per_s", "movement_vs_truth")
    summary["physics"] = {k: physics[k] for k in keys}
    return summary


def _resume_from(opts: PhysicsOptions, checked: dict, out):
    """With ``--resume``, the checkpoint's arrays and progress, refused when it was made with other
    options than ``checked`` (``checkpoint_config``); None without."""
    if not opts.resume:
        return None
    arrays, manifest = outputs.read_checkpoint(out / outputs.CHECKPOINT)
    theirs = manifest["config"]
    differ = sorted(k for k in set(theirs) | set(checked) if theirs.get(k) != checked.get(k))
    if differ:
        there = ", ".join(f"{k}: {theirs.get(k)!r} there, {checked.get(k)!r} here" for k in differ)
        raise ValueError(
            f"--resume: the options differ from the interrupted run's ({there}); rerun with its "
            "options, or without --resume and with --overwrite to discard it"
        )
    return arrays, manifest["progress"]


def _simulate(opts: PhysicsOptions, env_cfg, loop_cfg, out) -> tuple[dict, dict, int | None, bool]:
    """Both policies' trials run (as Ray chunks with ``--ray``, else ``batch.run_batches`` in this
    process), checkpointed into ``out`` and resumed from it: the records, the timings, the engine's
    workers (1 per task with ``--ray``) and whether it resumed."""
    checked = checkpoint_config(opts, env_cfg, loop_cfg)
    resume = _resume_from(opts, checked, out)

    def save(arrays, meta):
        outputs.check_interrupt()  # a Ctrl-C that a callback swallowed stops the run here
        outputs.write_checkpoint(out / outputs.CHECKPOINT, arrays, {"config": checked, "progress": meta})

    save = save if opts.checkpoint_every else None
    keys = jax.random.split(jax.random.key(opts.seed), opts.trials)
    outputs.phase("run")
    if opts.ray is not None:
        result, timings = physics_ray.run(
            env_cfg, loop_cfg, keys, opts.actions, address=opts.ray, pairs=opts.ray_chunk, save=save,
            resume=resume, progress=not opts.no_progress,
        )  # fmt: skip
        return result, timings, 1, resume is not None
    env_obj = push_env(env_cfg, options.engine_of(opts), opts.workers)
    keys = jnp.concatenate([keys, keys])  # paired: the same scenes for both policies
    informed = jnp.arange(2 * opts.trials) < opts.trials
    timings = {}
    result = batch.run_batches(
        env_obj, loop_cfg, keys, informed, opts.actions, batch=opts.batch, progress=not opts.no_progress,
        timings=timings, time_limit=opts.time_limit or None, save=save,
        checkpoint_every=opts.checkpoint_every, resume=resume,
    )  # fmt: skip
    return result, timings, engine_workers(env_obj), resume is not None


def _summary_config(opts: PhysicsOptions, env_cfg, loop_cfg, actions: int, trials_used: int) -> dict:
    """The summary's ``config``: what the study ran (``actions``: those done)."""
    return {
        "sim": "physics",
        "engine": options.engine_of(opts),
        "trials": opts.trials,
        "actions": actions,
        "actions_requested": opts.actions,
        "objects": opts.objects,
        "segments": opts.segments,
        "movement": opts.movement,
        "flip": loop_cfg.flip,
        "seed": opts.seed,
        "width": opts.width,
        "height": opts.height,
        "batch": opts.batch,
        "success_weighted": loop_cfg.episode.success_weighted,
        "warmup": loop_cfg.episode.warmup,
        "learning": loop_cfg.episode.learning.as_dict(),
        "settle_time": env_cfg.settle_time,
        "retract_time": env_cfg.retract_time,
        "trials_used": trials_used,
    }


def _physics_facts(result: dict, timings: dict, env_cfg, n: int, bad, wall: float) -> dict:
    """``physics.json``'s facts of the records and timings: unstable trials, stopped pushes, movement
    detection against the truth, push outcomes, time per action and simulated steps per second."""
    steps_per_action = sum(env_cfg.phase_steps())
    action_s = timings["action_s"]
    median = float(np.median(action_s[1:])) if len(action_s) > 1 else None
    return {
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
    }


def _nulls(d: dict, why: str) -> None:
    """Replaces each non-finite float of `d` by null with `why` beside it (strict JSON)."""
    for k, v in list(d.items()):
        if isinstance(v, float) and outputs.finite_or_null(v) is None:
            d[k], d[f"{k}_why"] = None, why
