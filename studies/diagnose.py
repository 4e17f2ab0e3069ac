"""Where a physics study's pushes went and what they taught: a replay of its recorded outcomes.

    miil diagnose results/study-physics                    # writes diagnosis.json there
    miil diagnose run-seed0 run-seed1 --out both.json      # pooled over studies
    (or python -m studies.diagnose ...)

Reads the study's ``curves.npz`` (``studies.curves``: ``pushed``, ``moved``, ``moved_truth``,
``reliable``, ``objects``, ``evaluated``, ``unstable`` and the two error curves) and reports, per policy over
the pairs the study kept (no unstable scene):

- ``successes_per_trial``: pushes whose pushed segment was seen to move. Only those update the
  pushed segment's edges (docs/model.md, section 2); a failed push teaches little.
- ``error_after_successes``: the mean error per edge at the first action after which a trial has
  had ``k`` successful pushes, with the number of trials that got that far. It compares what a
  policy learns per successful push. Trials that reach a high ``k`` are a selected subset (those
  whose pushes kept working), so compare the two policies at the same ``k``, and mind the counts.
- ``pushed_targets``: the share of pushes aimed at a segment that counts in the error
  (``evaluated``), a table fragment, or another segment left out (mixed or too few points), and
  the share whose segment perception could not track reliably at that action.
- ``object_history``: push success by what earlier pushes at the same true object did (first
  push at it, only failures before, moved before), and how pushes spread over those cases.
- ``co_motion``: how often another evaluated segment was seen (and truly) moving when the pushed
  one was seen to move, split by same and different object: the data's own ``theta[1, 0]`` and
  ``theta[0, 0]`` (docs/model.md, section 1), next to the EM estimate after the last action.
- ``final_error``: the error per edge after the last action, over same-object and
  different-object edges separately (the replayed posterior; it matches the study's curve).
- ``perception_vs_simulator``: perception's false-positive and miss rates on the segments other
  than the pushed one, and how often it missed the pushed segment's true movement.

Only ``successes_per_trial``, ``error_after_successes`` and ``perception_vs_simulator`` are
reported for a study written before ``reliable``, ``objects`` and ``evaluated`` were saved.

Nothing here is specific to a simulator except the ground truth it is compared with.
"""

from __future__ import annotations

import argparse
import functools
import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from miil_jax import model, planner
from studies import curves

__all__ = ["add_arguments", "combine", "diagnose", "error_after_successes", "load", "main", "replay", "run"]

LABELS = curves.PHYSICS_LABELS  # ground truth per segment; older studies lack them
NEEDED = ("pushed", "moved", "moved_truth", "unstable", *curves.ERRORS)  # names of curves.PHYSICS


def load(results: Path) -> dict:
    """The arrays of ``results/curves.npz`` (``LABELS`` only where the study saved them)."""
    try:
        return curves.load(results, NEEDED, LABELS)
    except FileNotFoundError as e:
        raise FileNotFoundError(f"{e}: run `miil study --sim physics --out {results}` first") from None
    except ValueError as e:
        raise ValueError(f"{e}: not a physics study's curves.npz") from None


def combine(datas: list[dict]) -> dict:
    """Several studies' arrays as one (trials of each policy concatenated; same actions and K)."""
    if len(datas) == 1:
        return datas[0]
    shapes = {d["moved"].shape[1:] for d in datas}
    if len(shapes) > 1:
        raise ValueError(f"studies differ in (actions, segments): {sorted(shapes)}")
    out = {}
    for name in [n for n in (*NEEDED, *LABELS) if all(n in d for d in datas)]:
        if name in ("informed", "random"):
            out[name] = np.concatenate([d[name] for d in datas])
        else:
            halves = [(d[name][: len(d[name]) // 2], d[name][len(d[name]) // 2 :]) for d in datas]
            out[name] = np.concatenate([h[0] for h in halves] + [h[1] for h in halves])
    return out


@jax.jit
def replay(pushed, moved):
    """Final edge posterior ``(B, K, K)`` and ``theta`` ``(B, 2, 2)`` of every trial, replayed from
    its recorded ``pushed (B, A)`` and ``moved (B, A, K)`` (default EM settings, as the study)."""
    K = moved.shape[-1]

    def one(p, m):
        def step(state, pm):
            return planner.observe_traced(state, pm[0], pm[1]), None

        state, _ = jax.lax.scan(step, planner.init(K), (p, m))
        return planner.posterior(state), state.params.theta

    return jax.vmap(one)(pushed, moved)


def error_after_successes(errors, success) -> list[dict]:
    """Mean error at the first action count with ``k`` successes, for ``k = 0..A``."""
    cum = np.concatenate([np.zeros((success.shape[0], 1), int), np.cumsum(success, 1)], 1)
    rows = []
    for k in range(success.shape[1] + 1):
        reach = cum[:, -1] >= k
        if not reach.any():
            break
        first = np.argmax(cum[reach] >= k, 1)
        rows.append({"successes": k, "trials": int(reach.sum()), "error": float(errors[reach, first].mean())})
    return rows


def _at_pushed(x, pushed):
    """``x[b, a, pushed[b, a]]``: a (trials, actions, K) array at the pushed segment."""
    return np.take_along_axis(x, pushed[:, :, None], 2)[:, :, 0]


def _co_motion(moved, pushed, success, objects, evaluated):
    """P(another evaluated segment moved | the pushed one moved), same and different object."""
    n, A, K = moved.shape
    same, diff = [0, 0], [0, 0]  # [moved, total]
    for i in range(n):
        for a in range(A):
            v = pushed[i, a]
            if not (success[i, a] and evaluated[i, v]):
                continue
            others = evaluated[i].copy()
            others[v] = False
            is_same = others & (objects[i] == objects[i, v])
            is_diff = others & (objects[i] != objects[i, v])
            same[0] += int(moved[i, a][is_same].sum())
            same[1] += int(is_same.sum())
            diff[0] += int(moved[i, a][is_diff].sum())
            diff[1] += int(is_diff.sum())
    rate = lambda c: c[0] / c[1] if c[1] else None  # noqa: E731
    return {"same_object": rate(same), "different_object": rate(diff), "pairs": [same[1], diff[1]]}


def _object_history(pushed, success, objects, evaluated):
    """Push success by what earlier pushes at the same (true) object did.

    Over pushes at evaluated segments: the share aimed at an object that an earlier push had
    already moved, and the success rate of pushes at an object not pushed before, at one whose
    earlier pushes all failed, and at one already moved. Push failures that belong to the object
    (jammed, heavy) rather than to the segment show as a low rate after failures.
    """
    groups = {"first_push_at_object": [0, 0], "after_only_failures": [0, 0], "after_a_success": [0, 0]}
    for i in range(pushed.shape[0]):
        history = {}  # object -> [pushes, successes]
        for a in range(pushed.shape[1]):
            v = pushed[i, a]
            if not evaluated[i, v]:
                continue
            obj = int(objects[i, v])
            tried, moved = history.get(obj, (0, 0))
            group = (
                "first_push_at_object" if not tried else "after_a_success" if moved else "after_only_failures"
            )
            groups[group][0] += 1
            groups[group][1] += int(success[i, a])
            history[obj] = (tried + 1, moved + int(success[i, a]))
    total = sum(g[0] for g in groups.values())
    out = {"share_" + k: g[0] / total if total else None for k, g in groups.items()}
    out.update({"success_" + k: g[1] / g[0] if g[0] else None for k, g in groups.items()})
    return out


def _perception(moved, truth, pushed):
    """Perception's movement against the simulator's on the segments other than the pushed one."""
    others = np.ones_like(moved)
    np.put_along_axis(others, pushed[:, :, None], False, 2)
    still, went = others & ~truth, others & truth
    return {
        "false_positive_rate": float((moved & still).sum() / max(still.sum(), 1)),
        "miss_rate": float((~moved & went).sum() / max(went.sum(), 1)),
        "pushed_segment_missed": float((~_at_pushed(moved, pushed) & _at_pushed(truth, pushed)).mean()),
    }


def _final_error(q, objects, evaluated):
    K = q.shape[-1]
    g = objects[:, :, None] == objects[:, None, :]
    valid = evaluated[:, :, None] & evaluated[:, None, :] & np.asarray(model.upper_triangle(K))
    err = np.abs(g - q)
    return {
        "all": float(np.mean([err[i][valid[i]].mean() for i in range(len(q)) if valid[i].any()])),
        "same_object_edges": float(err[valid & g].mean()),
        "different_object_edges": float(err[valid & ~g].mean()),
        "same_object_edge_share": float((valid & g).sum() / valid.sum()),
    }


def diagnose(data: dict) -> dict:
    """The report described in the module docstring, from ``load``'s arrays."""
    B = data["pushed"].shape[0]
    trials = B // 2
    keep = ~(data["unstable"][:trials] | data["unstable"][trials:])
    out = {"pairs": int(keep.sum())}
    for name, rows in (("informed", slice(0, trials)), ("random", slice(trials, None))):
        pushed = data["pushed"][rows][keep]
        moved, truth = data["moved"][rows][keep], data["moved_truth"][rows][keep]
        take = functools.partial(_at_pushed, pushed=pushed)
        success = take(moved)
        report = {
            "successes_per_trial": float(success.sum(1).mean()),
            "error_after_successes": error_after_successes(data[name], success),
            "perception_vs_simulator": _perception(moved, truth, pushed),
            "final_error_study_curve": float(data[name][:, -1].mean()),
        }
        out[name] = report
        if not all(label in data for label in LABELS):
            continue  # the rest needs each segment's true object
        reliable = data["reliable"][rows][keep]
        objects, evaluated = data["objects"][rows][keep], data["evaluated"][rows][keep]
        target_eval = np.take_along_axis(evaluated, pushed, 1)
        target_obj = np.take_along_axis(objects, pushed, 1)
        q, theta = map(np.asarray, replay(jnp.asarray(pushed), jnp.asarray(moved)))
        report.update(
            {
                "pushed_targets": {
                    "evaluated": float(target_eval.mean()),
                    "table": float(((~target_eval) & (target_obj == 0)).mean()),
                    "other_left_out": float(((~target_eval) & (target_obj > 0)).mean()),
                    "unreliable_at_push": float((~take(reliable)).mean()),
                    "success_when_evaluated": float(success[target_eval].mean())
                    if target_eval.any()
                    else None,
                    "success_when_left_out": float(success[~target_eval].mean())
                    if (~target_eval).any()
                    else None,
                },
                "object_history": _object_history(pushed, success, objects, evaluated),
                "co_motion": {
                    "seen": _co_motion(moved, pushed, success, objects, evaluated),
                    "simulator": _co_motion(truth, pushed, take(truth), objects, evaluated),
                    "em_theta_final_mean": theta.mean(0).tolist(),
                },
                "final_error": _final_error(q, objects, evaluated),
            }
        )
    if not all(label in data for label in LABELS):
        out["note"] = f"no {', '.join(LABELS)} in curves.npz (an older study): only the readings without them"
    return out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("results", type=Path, nargs="+", help="physics studies' --out folders (pooled)")
    parser.add_argument(
        "--out", type=Path, default=None, help="JSON file (default: RESULTS/diagnosis.json for one study)"
    )


def run(args: argparse.Namespace) -> None:
    """Writes the report to ``args.out`` and prints the per-success error curves."""
    if len(args.results) > 1 and args.out is None:
        raise ValueError("--out is required with several studies")
    try:
        data = combine([load(r) for r in args.results])
    except FileNotFoundError as e:
        raise ValueError(str(e)) from None
    report = diagnose(data)
    report["studies"] = [str(r) for r in args.results]
    out = args.out or args.results[0] / "diagnosis.json"
    out.write_text(json.dumps(report, indent=1) + "\n")
    for name in ("informed", "random"):
        r = report[name]
        curve = " ".join(
            f"{row['successes']}:{row['error']:.3f}({row['trials']})"
            for row in r["error_after_successes"][:11]
        )
        per_trial = r["successes_per_trial"]
        print(f"{name}: {per_trial:.2f} successful pushes per trial; error after k of them: {curve}")
    print(f"wrote {out}")


def main(argv=None) -> int:
    """``python -m studies.diagnose``; the same as ``miil diagnose``."""
    parser = argparse.ArgumentParser(
        prog="python -m studies.diagnose",
        description=__doc__.split("\n\n")[0] + " Writes diagnosis.json next to curves.npz.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    add_arguments(parser)
    args = parser.parse_args(argv)
    try:
        run(args)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
