"""Where a physics study's pushes went and what they taught: a replay of its recorded outcomes.

    miil diagnose results/study-physics                    # writes diagnosis.json there
    miil diagnose run-seed0 run-seed1 --out both.json      # pooled over studies
    (or python -m studies.diagnose ...)

Reads the study's ``curves.npz`` (``studies.results.curves``: ``pushed``, ``moved``, ``moved_truth``,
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

Nothing read is trusted: ``curves.load`` checks every array against the one layout
(``studies.results.curves``) and a study with no trial, no action or no stable pair is refused, each with
a ``ValueError`` that names the file and the field (``miil diagnose: error: ...``, exit code 2).
``diagnosis.json`` is strict JSON: a rate or mean with nothing to average is ``null``, with a
``<name>_why`` field next to it saying why. It is written atomically (a temporary file in the
same folder, then ``os.replace``) and never through a symbolic link: a link at the output's name
is replaced by the file, and what it pointed to is left alone. Links among the folders above it
are followed (a results folder may well be a link to a larger disk).
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import os
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from miil_jax import model, planner
from miil_jax.learning import ML_RESTART, Learning
from studies import options
from studies.results import curves, outputs

__all__ = ["add_arguments", "combine", "diagnose", "error_after_successes", "load", "main", "replay", "run"]

LABELS = curves.PHYSICS_LABELS  # ground truth per segment; older studies lack them
NEEDED = ("pushed", "moved", "moved_truth", "unstable", *curves.ERRORS)  # names of curves.PHYSICS


def load(results: Path) -> curves.Curves:
    """The checked arrays of ``results/curves.npz`` (``LABELS`` only where the study saved them).
    Raises ``curves.CurvesError`` (a ``ValueError``) naming the file and the field."""
    try:
        data = curves.load(results, NEEDED, LABELS)
    except curves.CurvesError as e:
        if e.missing:
            raise curves.CurvesError(
                e.path,
                e.field,
                f"{e.problem}: run `miil study --sim physics --out {results}` first",
                missing=True,
            ) from None
        if e.field is None and e.problem.startswith("lacks"):
            raise curves.CurvesError(e.path, None, f"{e.problem}: not a physics study's curves.npz") from None
        raise
    if data.sizes["scenes"] == 0:
        raise curves.CurvesError(data.path, "pushed", "no trials (0 scenes): nothing to diagnose")
    if data.sizes["actions"] == 0:
        raise curves.CurvesError(data.path, "pushed", "no actions: nothing to diagnose")
    return data


def combine(datas: list) -> dict:
    """Several studies' arrays as one (trials of each policy concatenated; same actions and K)."""
    if len(datas) == 1:
        return datas[0]
    shapes = {d["moved"].shape[1:] for d in datas}
    if len(shapes) > 1:
        where = ", ".join(f"{getattr(d, 'path', i)} {d['moved'].shape[1:]}" for i, d in enumerate(datas))
        raise ValueError(f"studies differ in (actions, segments): {where}")
    out = {}
    for name in [n for n in (*NEEDED, *LABELS) if all(n in d for d in datas)]:
        if name in ("informed", "random"):
            out[name] = np.concatenate([d[name] for d in datas])
        else:
            halves = [(d[name][: len(d[name]) // 2], d[name][len(d[name]) // 2 :]) for d in datas]
            out[name] = np.concatenate([h[0] for h in halves] + [h[1] for h in halves])
    return out


@functools.partial(jax.jit, static_argnames="learning")
def replay(pushed, moved, learning: Learning):
    """Final edge posterior ``(B, K, K)`` and ``theta`` ``(B, 2, 2)`` of every trial, replayed from
    its recorded ``pushed (B, A)`` and ``moved (B, A, K)`` with ``learning`` (the study's own, as
    ``study_learning`` reads it, unless the command's options change it)."""
    K = moved.shape[-1]

    def one(p, m):
        def step(state, pm):
            return planner.update_traced(state, pm[0], pm[1], learning=learning), None

        state, _ = jax.lax.scan(step, planner.init(K, learning.start()), (p, m))
        return planner.posterior(state), state.params.theta

    return jax.vmap(one)(pushed, moved)


def study_learning(results: Path) -> Learning:
    """The learning configuration a study ran with: its ``summary.json``'s ``config.learning``;
    ``learning.ML_RESTART`` for a study written before the learning options (or without a
    readable summary, which ``load`` has already vouched the curves for). ``ValueError`` for a
    recorded configuration that is not one."""
    try:
        config = json.loads((Path(results) / "summary.json").read_text()).get("config", {})
    except (OSError, ValueError, AttributeError):
        return ML_RESTART
    recorded = config.get("learning") if isinstance(config, dict) else None
    if recorded is None:
        return ML_RESTART
    try:
        return Learning.from_dict(recorded)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{results}/summary.json: config.learning: {e}") from None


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
        "false_positive_rate": float((moved & still).sum() / still.sum()) if still.any() else None,
        "miss_rate": float((~moved & went).sum() / went.sum()) if went.any() else None,
        "pushed_segment_missed": float((~_at_pushed(moved, pushed) & _at_pushed(truth, pushed)).mean()),
    }


def _mean(x):
    """``x.mean()`` as a float, None when ``x`` is empty (nothing to average)."""
    return float(x.mean()) if x.size else None


def _final_error(q, objects, evaluated):
    K = q.shape[-1]
    g = objects[:, :, None] == objects[:, None, :]
    valid = evaluated[:, :, None] & evaluated[:, None, :] & np.asarray(model.upper_triangle(K))
    err = np.abs(g - q)
    return {
        "all": _mean(np.array([err[i][valid[i]].mean() for i in range(len(q)) if valid[i].any()])),
        "same_object_edges": _mean(err[valid & g]),
        "different_object_edges": _mean(err[valid & ~g]),
        "same_object_edge_share": float((valid & g).sum() / valid.sum()) if valid.any() else None,
    }


# Why a reading is null (nothing to count or average), by its name; ``_explain`` adds each as
# ``<name>_why`` next to the null.
_WHY = {
    "successes_per_trial": "no trial",
    "false_positive_rate": "no segment other than the pushed one stayed still (simulator)",
    "miss_rate": "no segment other than the pushed one moved (simulator)",
    "success_when_evaluated": "no push at an evaluated segment",
    "success_when_left_out": "every push was at an evaluated segment",
    "share_first_push_at_object": "no push at an evaluated segment",
    "share_after_only_failures": "no push at an evaluated segment",
    "share_after_a_success": "no push at an evaluated segment",
    "success_first_push_at_object": "no push at an object not pushed before",
    "success_after_only_failures": "no push at an object whose earlier pushes all failed",
    "success_after_a_success": "no push at an object that an earlier push moved",
    "same_object": "no successful push at an evaluated segment whose object has another evaluated one",
    "different_object": "no successful push at an evaluated segment while another object had one evaluated",
    "all": "no trial has two evaluated segments",
    "same_object_edges": "no two evaluated segments of one object",
    "different_object_edges": "no two evaluated segments of different objects",
    "same_object_edge_share": "no two evaluated segments",
}


def _explain(value, name=None):
    """``value`` (the report, or a part of it) with every non-finite float made None, and the
    reason each None is there: ``(value, why)``; a dict gets ``<name>_why`` next to each null."""
    if isinstance(value, dict):
        out = {}
        for key, v in value.items():
            out[key], why = _explain(v, key)
            if why:
                out[key + "_why"] = why
        return out, None
    if isinstance(value, list | tuple):
        parts = [_explain(v, name) for v in value]
        whys = sorted({why for _, why in parts if why})
        return [v for v, _ in parts], "; ".join(whys) or None
    if isinstance(value, float) and not math.isfinite(value):
        return None, f"computed {value} (not a number JSON can hold)"
    if value is None:
        return None, _WHY.get(name, "nothing to count")
    return value, None


def diagnose(data: dict, learning: Learning = ML_RESTART) -> dict:
    """The report described in the module docstring, from ``load``'s arrays; the replay refits with
    ``learning``."""
    missing = [name for name in NEEDED if name not in data]
    if missing:
        raise ValueError(f"diagnose's arrays lack {', '.join(missing)}")
    sizes = curves.check(data, "diagnose's arrays")
    if not sizes["scenes"]:
        raise ValueError("no trials: nothing to diagnose")
    if not sizes["actions"]:
        raise ValueError("no actions: nothing to diagnose")
    trials = sizes["scenes"] // 2
    keep = ~(data["unstable"][:trials] | data["unstable"][trials:])
    if not keep.any():
        raise ValueError(f"every one of the {trials} pairs had an unstable scene: nothing to diagnose")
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
        q, theta = map(np.asarray, replay(jnp.asarray(pushed), jnp.asarray(moved), learning))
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
    return _explain(out)[0]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """``miil diagnose``'s options on ``parser``."""
    parser.add_argument("results", type=Path, nargs="+", help="physics studies' --out folders (pooled)")
    parser.add_argument(
        "--out", type=Path, default=None, help="JSON file (default: RESULTS/diagnosis.json for one study)"
    )
    options.add_learning(parser, inherit="the study's, from its summary.json")


def _write_text(path: Path, text: str) -> None:
    """``text`` to ``path`` atomically and never through a link (``outputs.write_text``: a
    temporary file beside it, then ``os.replace``, which replaces a link at ``path``, not what it
    points to). ``path``'s folder must exist (``_check_out``); an ``OSError`` becomes a
    ``ValueError`` naming ``path``."""
    _check_out(path)
    try:
        outputs.write_text(path, text)
    except OSError as e:
        raise ValueError(f"cannot write {path}: {e.strerror or e}") from None


def _check_out(path: Path) -> None:
    """Refuses a JSON path that is a folder or whose folder does not exist (nothing is created)."""
    if path.is_dir() and not path.is_symlink():
        raise ValueError(f"cannot write {path}: it is a folder")
    parent = path.absolute().parent
    if not parent.is_dir():
        what = "is a file, not a folder" if parent.exists() else "does not exist (create it first)"
        raise ValueError(f"--out {path}: {parent} {what}")


def _format(x, spec: str) -> str:
    return "n/a" if x is None else format(x, spec)


def run(args: argparse.Namespace) -> None:
    """Writes the report to ``args.out`` and prints the per-success error curves. Raises a
    ``ValueError`` (``curves.CurvesError`` for a file) for anything it cannot use."""
    if len(args.results) > 1 and args.out is None:
        raise ValueError("--out is required with several studies")
    out = args.out or args.results[0] / "diagnosis.json"
    if args.out is not None:
        _check_out(Path(out))  # before any work (the default's folder is checked by load)
    datas = [load(r) for r in args.results]
    if os.path.realpath(out) in {os.path.realpath(d.path) for d in datas}:
        raise ValueError(f"--out {out} is a study's curves.npz")
    if not any(d.sizes["trials"] for d in datas):  # the error curves keep the stable pairs only
        where = ", ".join(str(d.path) for d in datas)
        raise ValueError(f"{where}: unstable: every pair had an unstable scene: nothing to diagnose")
    recorded = {study_learning(r) for r in args.results}
    if len(recorded) > 1:
        raise ValueError(
            "the studies were made with different learning configurations: diagnose them one by one"
        )
    learning = options.learning_of(args, base=recorded.pop())
    report = diagnose(combine(datas), learning)
    report["studies"] = [str(r) for r in args.results]
    report["replay_learning"] = learning.as_dict()
    text = json.dumps(report, indent=1, allow_nan=False) + "\n"  # strict JSON, the last guard
    _write_text(Path(out), text)
    for name in ("informed", "random"):
        r = report[name]
        curve = " ".join(
            f"{row['successes']}:{_format(row['error'], '.3f')}({row['trials']})"
            for row in r["error_after_successes"][:11]
        )
        per_trial = _format(r["successes_per_trial"], ".2f")
        print(f"{name}: {per_trial} successful pushes per trial; error after k of them: {curve}")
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
    except ValueError as e:  # as argparse words its errors, without exiting
        parser.print_usage(sys.stderr)
        print(f"{parser.prog}: error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
