"""``miil study --sim physics``: the paired study with MuJoCo MJX physics and a ray-cast camera.

Paired trials: trial i of both policies starts from the same scene (same key). Both policies run
in one batch of 2 x trials scenes (the policy is a traced flag), sharded over all local devices
along the batch axis with `jax.sharding`, so the same command uses one GPU or several. Trials
whose physics produced NaN or exploding states are reported (`physics.json`) and dropped with their
pair before the statistics, never averaged in.

Outputs (`--out`): curves.csv, curves.npz, summary.json, errors.png from `sims.report` (the same
files and keys as the abstract study), physics.json (timings, failures, stopped pushes), and
frame_*.png of the first informed trial (scene image, segments, chosen push).

`--flip` is used only with `--movement truth`, as the probability of flipping each observed bit.
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from sims import report
from sims.physics import camera, env, loop


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Physics-only options; sets the physics defaults of the common options."""
    parser.set_defaults(objects=4, segments=30, actions=15, trials=100)
    parser.add_argument(
        "--movement",
        choices=("perception", "truth"),
        default="perception",
        help="detect movement by tracking segments, or from the simulator's ground truth",
    )
    parser.add_argument("--width", type=int, default=64, help="camera image width (pixels)")
    parser.add_argument("--height", type=int, default=48, help="camera image height (pixels)")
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
    parser.add_argument(
        "--success-weighted", action="store_true",
        help="informed policy: weight each push's gain by its estimated chance of moving the segment",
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
        help="soft limit in seconds (0: none): no action starts that would run past it; the results "
        "then cover the actions done by every trial",
    )  # fmt: skip


def configs(args):
    if args.settle_time < 0 or args.retract_time < 0 or args.time_limit < 0:
        raise ValueError("--settle-time, --retract-time and --time-limit must be >= 0")
    env_cfg = env.default_config(
        objects=args.objects, settle_time=args.settle_time, retract_time=args.retract_time
    )
    if args.width < 4 or args.height < 4:
        raise ValueError("--width and --height must be at least 4")
    if args.trials < 1 or args.actions < 1:
        raise ValueError("--trials and --actions must be at least 1")
    flip = args.flip if args.movement == "truth" else 0.0
    loop_cfg = loop.LoopConfig(
        segments=args.segments, movement=args.movement, flip=flip,
        camera=camera.CameraConfig(width=args.width, height=args.height),
        success_weighted=args.success_weighted,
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


def _sharding():
    """NamedSharding over a 1-D mesh of all local devices, the batch axis split across them."""
    devices = np.array(jax.devices())
    return NamedSharding(Mesh(devices, ("batch",)), PartitionSpec("batch")), len(devices)


def pad_batch(x, size: int):
    """Pads the leading axis of `x` to `size` rows by repeating its rows cyclically."""
    n = x.shape[0]
    if size < n:
        raise ValueError(f"cannot pad a batch of {n} to {size}")
    return x if size == n else x[jnp.arange(size) % n]


def chunk_size(batch: int, requested: int, devices: int) -> int:
    """Scenes per chunk: `requested` (0: the whole batch) rounded up to a multiple of `devices`."""
    if requested < 0:
        raise ValueError(f"--batch must be >= 0, got {requested}")
    size = batch if requested == 0 else min(requested, batch)
    return math.ceil(size / devices) * devices


def run_batches(
    env_obj, loop_cfg, keys, informed, actions, *, batch=0, progress=True, timings=None, keep_carry=False,
    time_limit=None,
):  # fmt: skip
    """Runs trials (one per key, `informed` (B,) bool) for `actions` actions.

    `time_limit` (seconds, None: none) is soft: an action is not started if the previous one's
    time would take the run past it; later chunks then run only as many actions as completed, and
    every chunk is cut to the fewest actions done, so all trials stay paired and equally long
    (`timings["actions_done"]`).

    The B trials run in chunks of `batch` scenes (0: all at once; bounds device memory), each
    chunk padded to a multiple of the device count and sharded along its batch axis over all
    local devices (`jax.sharding.NamedSharding`); every chunk reuses the same compiled step.

    Returns:
      dict of numpy arrays: errors (B, actions + 1), unstable (B,), stopped, pushed, feasible
      (B, actions), moved and moved_truth (B, actions, K), evaluated and objects (ground-truth
      object of each segment, 0 = table) (B, K), and `frames` of
      trial 0 (segment centres, truth, actions); with `keep_carry`, `carry`: the first chunk's
      final loop state (padded, on the devices).
    """
    init, act, error = loop.make_loop(env_obj, loop_cfg)
    sharding, n_dev = _sharding()
    total = keys.shape[0]
    size = chunk_size(total, batch, n_dev)
    init_b = jax.jit(jax.vmap(init), out_shardings=sharding)
    act_b = jax.jit(jax.vmap(act), out_shardings=sharding)
    err_b = jax.jit(jax.vmap(error))
    timings = {} if timings is None else timings
    timings.setdefault("init_s", [])
    timings.setdefault("action_s", [])
    timings["chunk_scenes"] = size
    timings["devices"] = n_dev
    chunks = []
    frames = []
    deadline = None if time_limit is None else time.perf_counter() + time_limit
    bar = _progress(actions * math.ceil(total / size), progress)
    for lo in range(0, total, size):
        n = min(size, total - lo)
        k = jax.device_put(pad_batch(keys[lo : lo + n], size), sharding)
        inf = jax.device_put(pad_batch(informed[lo : lo + n], size), sharding)
        t0 = time.perf_counter()
        carry = jax.block_until_ready(init_b(k))
        timings["init_s"].append(time.perf_counter() - t0)
        errors = [np.asarray(err_b(carry))]
        if lo == 0:
            frames.append(_frame(carry, None, 0))
            first = carry
        records = []
        for _ in range(actions):
            last = timings["action_s"][-1] if timings["action_s"] else 0.0
            if deadline is not None and time.perf_counter() + last > deadline:
                actions = len(records)  # later chunks run only as many
                print(f"physics study: --time-limit reached after {actions} actions", file=sys.stderr)
                break
            t0 = time.perf_counter()
            carry, rec = act_b(carry, inf)
            rec = jax.block_until_ready(rec)
            timings["action_s"].append(time.perf_counter() - t0)
            records.append(jax.tree.map(np.asarray, rec))
            errors.append(records[-1].error)
            if lo == 0:
                frames.append(_frame(carry, records[-1], 0))
                first = carry
            bar.update(1)
        stack = functools.partial(_stack, records, n)
        chunks.append(
            {
                "errors": np.stack(errors, 1)[:n],
                "unstable": stack("unstable").any(1),
                "stopped": stack("stopped"),
                "pushed": stack("pushed"),
                "feasible": stack("feasible").sum(-1),
                "moved": stack("moved"),
                "moved_truth": stack("moved_truth"),
                "reliable": stack("reliable"),
                "displacement": stack("displacement"),
                "displacement_truth": stack("displacement_truth"),
                "evaluated": np.asarray(carry.evaluated)[:n],
                "objects": np.asarray(carry.g)[:n],
            }
        )
    bar.close()
    result, done = combine_chunks(chunks)
    timings["actions_done"] = done
    result["frames"] = frames[: done + 1]
    if keep_carry:
        result["carry"] = first
    result["segments_evaluated"] = result["evaluated"].sum(-1)
    return result


_PER_TRIAL = ("unstable", "evaluated", "objects")  # (n, ...) per trial, not per action


def combine_chunks(chunks):
    """Concatenates the chunks' arrays along the trial axis, cut to the fewest actions any ran.

    Returns (result, actions done)."""
    done = min(c["stopped"].shape[1] for c in chunks)
    return {name: np.concatenate([_cut(name, c[name], done) for c in chunks]) for name in chunks[0]}, done


def _cut(name, x, done):
    """A chunk's array cut to `done` actions (errors keep the value before the first action)."""
    if name in _PER_TRIAL:
        return x
    return x[:, : done + 1] if name == "errors" else x[:, :done]


def _stack(records, n, name):
    """(n, actions, ...) of one Record field over the actions of a chunk, padding dropped."""
    return np.stack([getattr(r, name) for r in records], 1)[:n]


def push_outcomes(result, trials: int) -> dict:
    """Per policy (the first `trials` rows informed, the rest random): how pushes turned out.

    Fractions over all actions of all trials (unstable ones included):
    force-stopped pushes, pushes whose pushed segment was observed to move (only those update the
    pushed segment's edges, MODEL-NOTES section 2), the same according to the simulator, and
    pushes of the same segment as the action before.
    """
    pushed = result["pushed"]
    rows = np.arange(pushed.shape[0])[:, None]
    cols = np.arange(pushed.shape[1])[None, :]
    pushed_moved = result["moved"][rows, cols, pushed]
    pushed_moved_truth = result["moved_truth"][rows, cols, pushed]
    out = {}
    for name, sl in (("informed", slice(0, trials)), ("random", slice(trials, None))):
        out[name] = {
            "stopped": float(result["stopped"][sl].mean()),
            "pushed_segment_moved": float(pushed_moved[sl].mean()),
            "pushed_segment_moved_truth": float(pushed_moved_truth[sl].mean()),
            "same_segment_as_before": float((pushed[sl, 1:] == pushed[sl, :-1]).mean())
            if pushed.shape[1] > 1
            else None,
        }
    return out


def movement_accuracy(result) -> dict:
    """Observed vs ground-truth movement over the evaluated segments of every action.

    Args:
      result: `run_batches`' dict: moved, moved_truth, reliable (B, A, K) bool, displacement and
        displacement_truth (B, A, K) metres, evaluated (B, K) bool.
    """
    moved, truth = result["moved"], result["moved_truth"]
    mask = np.broadcast_to(result["evaluated"][:, None, :], moved.shape)
    m, t = moved[mask], truth[mask]
    tp, fp, fn = int((m & t).sum()), int((m & ~t).sum()), int((~m & t).sum())
    total = int(mask.sum())
    missed = mask & truth & ~moved
    true_moved = mask & truth
    ratio = result["displacement"][true_moved] / np.maximum(result["displacement_truth"][true_moved], 1e-9)
    still = mask & ~truth & result["reliable"]
    return {
        "segment_actions": total,
        "true_positive": tp,
        "false_positive": fp,
        "false_negative": fn,
        "true_negative": total - tp - fp - fn,
        "accuracy": (total - fp - fn) / max(total, 1),
        "recall_moved": tp / (tp + fn) if tp + fn else None,
        "false_positive_rate": fp / (total - tp - fn) if total - tp - fn else None,
        "missed_unreliable": int((missed & ~result["reliable"]).sum()),
        "observed_over_true_displacement_median": float(np.nanmedian(ratio)) if ratio.size else None,
        "unmoved_displacement_p95_m": float(np.nanpercentile(result["displacement"][still], 95))
        if still.any()
        else None,
    }


def _frame(carry, record, i):
    seg = carry.segmentation
    return {
        "centers": np.asarray(seg.centers[i]),
        "valid": np.asarray(seg.valid[i]),
        "g": np.asarray(carry.g[i]),
        "evaluated": np.asarray(carry.evaluated[i]),
        "action": None if record is None else np.asarray(record.action[i]),
        "pushed": None if record is None else int(record.pushed[i]),
        "moved": None if record is None else np.asarray(record.moved[i]),
    }


class _NoBar:
    def update(self, n):
        pass

    def close(self):
        pass


class _PrintBar:
    """A line per action on stderr (progress where tqdm is not installed)."""

    def __init__(self, total):
        self.total, self.done, self.start = total, 0, time.perf_counter()

    def update(self, n):
        self.done += n
        print(f"physics study: action {self.done}/{self.total}, {time.perf_counter() - self.start:.1f} s",
              file=sys.stderr, flush=True)  # fmt: skip

    def close(self):
        pass


def _progress(total, show):
    if not show:
        return _NoBar()
    try:
        from tqdm import tqdm
    except ImportError:
        return _PrintBar(total)
    return tqdm(total=total, desc="physics study (actions)", unit="action")


def write_frames(out: Path, frames, count: int, env_obj) -> list[str]:
    """Top-down PNGs of segment centres (coloured by segment, ringed by true object) and the push."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = []
    cmap = plt.get_cmap("tab20")
    for a, f in enumerate(frames[: count + 1]):
        fig, ax = plt.subplots(figsize=(4, 4))
        c, ok = f["centers"], f["valid"]
        ax.scatter(
            c[ok, 1],
            c[ok, 0],
            c=[cmap(i % 20) for i in np.where(ok)[0]],
            s=60,
            edgecolors=[plt.get_cmap("Set1")(g % 9) for g in f["g"][ok]],
            linewidths=2,
        )
        if f["moved"] is not None:
            m = f["moved"] & ok
            ax.scatter(c[m, 1], c[m, 0], marker="x", c="k", s=30, label="moved")
            if m.any():
                ax.legend(loc="lower left", fontsize=7)
        if f["action"] is not None:
            p, u = f["action"][:3], f["action"][3:]
            head = (p[1] + 0.08 * u[1], p[0] + 0.08 * u[0])
            tail = (p[1] - 0.05 * u[1], p[0] - 0.05 * u[0])
            # Not clipped (an annotation whose head is outside the axes is not drawn) and inside
            # the limits.
            ax.annotate(
                "", xy=head, xytext=tail, annotation_clip=False,
                arrowprops={"arrowstyle": "->", "lw": 2, "color": "k"},
            )  # fmt: skip
            ax.update_datalim([head, tail])
            ax.autoscale_view()
        ax.set_xlabel("y (m)")
        ax.set_ylabel("x (m)")
        ax.set_aspect("equal")
        ax.invert_xaxis()
        ax.set_title(f"after {a} actions" if a else "initial segments", fontsize=9)
        name = f"frame_{a:02d}.png"
        fig.tight_layout()
        fig.savefig(out / name)
        plt.close(fig)
        names.append(name)
    return names


def run(args: argparse.Namespace) -> dict:
    """Runs the study and writes its outputs to `args.out`; returns the summary."""
    env_cfg, loop_cfg = configs(args)
    ttest = ttest_pair(args.ttest, args.actions)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    env_obj = env.PushEnv(env_cfg)
    keys = jax.random.split(jax.random.key(args.seed), args.trials)
    keys = jnp.concatenate([keys, keys])  # paired: the same scenes for both policies
    informed = jnp.arange(2 * args.trials) < args.trials
    timings = {}
    result = run_batches(
        env_obj, loop_cfg, keys, informed, args.actions, batch=args.batch,
        progress=not args.no_progress, timings=timings, time_limit=args.time_limit or None,
    )  # fmt: skip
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
        "success_weighted": loop_cfg.success_weighted,
        "settle_time": env_cfg.settle_time,
        "retract_time": env_cfg.retract_time,
        "trials_used": int(keep.sum()),
    }
    if keep.sum() == 0:
        raise RuntimeError("every trial produced an unstable physics state; see physics.json")
    summary = report.write_study_outputs(
        out,
        errors,
        config,
        title=f"physics simulation: {args.objects} objects, {args.segments} segments",
        ttest_actions=ttest,
        extra_arrays={
            "pushed": result["pushed"],
            "unstable": result["unstable"],
            "stopped": result["stopped"],
            "moved": result["moved"],
            "moved_truth": result["moved_truth"],
            "reliable": result["reliable"],
            "objects": result["objects"],
            "evaluated": result["evaluated"],
        },  # fmt: skip
    )
    frames = write_frames(out, result["frames"], args.frames, env_obj) if args.frames > 0 else []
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
        "movement_vs_truth": movement_accuracy(result),
        "push_outcomes": push_outcomes(result, n),
        "chunk_scenes": timings["chunk_scenes"],
        "init_s": timings["init_s"],
        "first_action_s (includes compile)": action_s[0] if action_s else None,
        "action_s_median": median,
        "physics_steps_per_action": steps_per_action,
        "simulated_steps_per_s": timings["chunk_scenes"] * steps_per_action / median if median else None,
        "wall_s": wall,
        "devices": [str(d) for d in jax.devices()],
        "frames": frames,
    }
    with open(out / "physics.json", "w") as f:
        json.dump(physics, f, indent=2)
    keys = ("pairs_dropped", "wall_s", "simulated_steps_per_s", "movement_vs_truth")
    summary["physics"] = {k: physics[k] for k in keys}
    return summary
