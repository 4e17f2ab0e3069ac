"""What a physics study's records say about its pushes and its movement detection (physics.json)."""

from __future__ import annotations

import numpy as np

__all__ = ["movement_accuracy", "push_outcomes"]


def push_outcomes(result, trials: int) -> dict:
    """Per policy (the first `trials` rows informed, the rest random): how pushes turned out.

    Fractions over all actions of all trials (unstable ones included):
    force-stopped pushes, pushes whose pushed segment was observed to move (only those update the
    pushed segment's edges, docs/model.md, section 2), the same according to the simulator, and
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
