"""Study outputs shared by every simulation: CSV, NPZ, summary JSON and a Fig. 5/6-style plot.

Statistics follow the paper (section IV-B): the mean and standard error of the average
error per edge after each action, and paired two-tailed t-tests between the policies,
which saw the same scenes and noise.
"""

from __future__ import annotations

import csv
import io
from pathlib import Path

import numpy as np
from scipy import stats

from miil_jax.planner import POLICIES
from studies.results import outputs

__all__ = [
    "EARLY_ACTIONS", "JUMP", "actions_to_match", "learning_report", "paired_ttest", "paper_observations",
    "plot_curves", "summarise", "write_study_outputs",
]  # fmt: skip

EARLY_ACTIONS = (1, 2, 3)  # "early" in the paper's first observation (docs/study.md)

# A jump of the estimate: a trial whose error rises by more than this after a single push (with
# K = 60 that is a sixth of the error's range moving the wrong way at once). docs/model.md, section 4.
JUMP = 0.15


def learning_report(errors: dict, converged: dict, em_steps: dict, ttest_actions=(8, 6)) -> dict:
    """How the refits went, per policy: the share that stopped at the iteration cap, EM steps
    (mean, max), the trials with a jump (``JUMP``), and the headline's per-trial differences
    (informed after ``ttest_actions[1]`` minus random after ``ttest_actions[0]``: median and tails,
    which the mean and the t-test hide).

    Args:
      errors: ``{policy: (trials, A + 1)}``.
      converged, em_steps: ``{policy: (trials, A)}`` per refit.
    """
    out = {}
    for p in POLICIES:
        c, steps, e = np.asarray(converged[p], bool), np.asarray(em_steps[p]), np.asarray(errors[p], float)
        rise = np.diff(e, axis=1).max(axis=1) if e.shape[1] > 1 else np.zeros(e.shape[0])
        out[p] = {
            "refits": int(c.size),
            "share_at_cap": outputs.finite_or_null(1 - c.mean()) if c.size else None,
            "em_steps_mean": outputs.finite_or_null(steps.mean()) if steps.size else None,
            "em_steps_max": int(steps.max()) if steps.size else None,
            "jump_trials": int((rise > JUMP).sum()),
        }
    random_n, informed_n = ttest_actions
    if max(random_n, informed_n) < errors["informed"].shape[1]:
        d = np.asarray(errors["informed"])[:, informed_n] - np.asarray(errors["random"])[:, random_n]
        out["headline_differences"] = {
            "median": outputs.finite_or_null(np.median(d)),
            "min": outputs.finite_or_null(d.min()),
            "max": outputs.finite_or_null(d.max()),
            "share_informed_lower": outputs.finite_or_null((d < 0).mean()),
        }
    out["jump"] = JUMP
    return out


def paired_ttest(informed: np.ndarray, random: np.ndarray) -> dict:
    """Paired two-tailed t-test of ``informed - random`` over trials.

    Returns ``t``, ``p``, ``df``, ``mean_difference`` (negative: informed lower) and
    ``n``. ``t`` and ``p`` are None, with the reason in ``why``, when there are fewer than two
    trials or every difference is the same (no variance).
    """
    diff = np.asarray(informed, float) - np.asarray(random, float)
    n = diff.size
    out = {"t": None, "p": None, "df": n - 1, "mean_difference": outputs.finite_or_null(diff.mean()), "n": n}
    if n < 2:
        out["why"] = "fewer than 2 trials"
    elif np.allclose(diff, diff[0]):
        out["why"] = "every paired difference is the same: no variance"
    else:
        res = stats.ttest_rel(informed, random)
        out.update(t=outputs.finite_or_null(res.statistic), p=outputs.finite_or_null(res.pvalue))
        if out["t"] is None or out["p"] is None:
            out["why"] = "the t statistic is not finite"
    if out["mean_difference"] is None:
        out["mean_difference_why"] = "a non-finite error in some trial"
    return out


def actions_to_match(informed_mean: np.ndarray, random_mean: np.ndarray) -> list:
    """For each ``n``, the fewest random actions whose mean error is at most the mean
    error after ``n`` informed actions (None if random never gets there)."""
    out = []
    for target in informed_mean:
        hits = np.nonzero(random_mean <= target)[0]
        out.append(int(hits[0]) if hits.size else None)
    return out


def summarise(errors: dict, config: dict, ttest_actions: tuple[int, int] = (8, 6)) -> dict:
    """The summary dict written to ``summary.json``.

    Args:
      errors: ``{"informed": (trials, A + 1), "random": (trials, A + 1)}``.
      config: the study's settings, copied into the summary.
      ttest_actions: ``(random_n, informed_n)`` of the headline test (the paper's 8 vs 6).
    """
    num_actions = errors["informed"].shape[1] - 1
    trials = errors["informed"].shape[0]
    mean = {p: errors[p].mean(0) for p in POLICIES}
    se = {
        p: errors[p].std(0, ddof=1) / np.sqrt(trials) if trials > 1 else np.zeros_like(mean[p])
        for p in POLICIES
    }
    random_n, informed_n = ttest_actions
    if max(random_n, informed_n) <= num_actions:
        headline = paired_ttest(errors["informed"][:, informed_n], errors["random"][:, random_n])
    else:
        headline = {
            "t": None,
            "p": None,
            "df": trials - 1,
            "mean_difference": None,
            "n": trials,
            "note": f"needs at least {max(random_n, informed_n)} actions",
        }
    headline.update(random_actions=random_n, informed_actions=informed_n)
    equal = [
        dict(action=a, **paired_ttest(errors["informed"][:, a], errors["random"][:, a]))
        for a in range(1, num_actions + 1)
    ]
    lower = [a for a in range(1, num_actions + 1) if mean["informed"][a] < mean["random"][a]]
    summary = {
        "config": config,
        "trials": trials,
        "actions": num_actions,
        "mean_error": {p: [outputs.finite_or_null(x) for x in mean[p]] for p in POLICIES},
        "standard_error": {p: [outputs.finite_or_null(x) for x in se[p]] for p in POLICIES},
        "paired_ttest": headline,
        "paired_ttest_equal_actions": equal,
        "random_actions_to_match_informed": actions_to_match(mean["informed"], mean["random"]),
        "informed_lower_at_actions": lower,
        "final_error": {p: outputs.finite_or_null(mean[p][-1]) for p in POLICIES},
    }
    summary["paper_observations"] = paper_observations(headline, equal)
    for key in ("mean_error", "standard_error", "final_error"):
        values = summary[key].values()
        if any(v is None or (isinstance(v, list) and None in v) for v in values):
            summary[f"{key}_why"] = "null: a non-finite error (NaN or infinite) in some trial"
    return summary


def paper_observations(headline: dict, equal: list[dict], alpha: float = 0.05) -> dict:
    """Whether the paper's two observations of its simulated study hold here (docs/study.md).

    ``random_ahead_early``: random's small early advantage. Holds when the informed-minus-random
    error, averaged over ``EARLY_ACTIONS``, is positive and random is lower with ``p < alpha`` at one
    of them at least. ``informed_beats_more_random``: the headline test (``headline``: fewer informed
    against more random actions, the paper's 6 vs 8) has ``t < 0`` and ``p < alpha``. Each is
    ``{"holds": bool or None (not testable), ...the numbers it rests on}``."""
    early = [e for e in equal if e["action"] in EARLY_ACTIONS and e["mean_difference"] is not None]
    if early:
        mean = float(np.mean([e["mean_difference"] for e in early]))
        significant = [e["action"] for e in early if e["t"] is not None and e["t"] > 0 and e["p"] < alpha]
        first = {
            "holds": bool(mean > 0 and significant), "mean_difference": mean,
            "actions": [e["action"] for e in early], "random_lower_p_below_alpha": significant,
        }  # fmt: skip
    else:
        first = {"holds": None, "why": f"needs actions {EARLY_ACTIONS}"}
    t, p = headline.get("t"), headline.get("p")
    second = {"holds": None if t is None else bool(t < 0 and p < alpha), "t": t, "p": p,
              "random_actions": headline.get("random_actions"),
              "informed_actions": headline.get("informed_actions")}  # fmt: skip
    return {"alpha": alpha, "random_ahead_early": first, "informed_beats_more_random": second}


def plot_curves(errors: dict, path: Path, title: str) -> None:
    """Mean and standard error of the average error per edge against actions, log scale."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 4.0), dpi=120)
    styles = {"informed": ("tab:blue", "maximally informative"), "random": ("tab:red", "random")}
    trials = errors["informed"].shape[0]
    for p in POLICIES:
        e = errors[p]
        mean = e.mean(0)
        se = e.std(0, ddof=1) / np.sqrt(trials) if trials > 1 else np.zeros_like(mean)
        x = np.arange(e.shape[1])
        color, label = styles[p]
        ax.plot(x, mean, color=color, label=label)
        ax.fill_between(x, np.maximum(mean - se, 1e-12), mean + se, color=color, alpha=0.25, lw=0)
    ax.set_yscale("log")
    ax.set_xlabel("number of actions")
    ax.set_ylabel("average error per edge")
    ax.set_title(f"{title}\nmean ± standard error over {trials} trials", fontsize=9)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def write_study_outputs(
    out_dir,
    errors: dict,
    config: dict,
    *,
    title: str = "study",
    ttest_actions: tuple[int, int] = (8, 6),
    extra_arrays: dict | None = None,
    extra_summary: dict | None = None,
) -> dict:
    """Writes ``curves.csv``, ``curves.npz``, ``summary.json`` and ``errors.png`` to ``out_dir``
    (each atomically; ``out_dir`` is a command's work folder, ``studies.results.outputs``);
    ``extra_summary``'s keys are added to the summary.

    Returns the summary dict.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    summary = {**summarise(errors, config, ttest_actions), **(extra_summary or {})}
    text = io.StringIO(newline="")
    writer = csv.writer(text)
    writer.writerow(["actions"] + [f"{p}_{s}" for p in POLICIES for s in ("mean", "se")])
    for a in range(errors["informed"].shape[1]):
        row = [a]
        for p in POLICIES:
            row += [_csv_float(summary["mean_error"][p][a]), _csv_float(summary["standard_error"][p][a])]
        writer.writerow(row)
    outputs.write_text(out / "curves.csv", text.getvalue())
    arrays = {p: np.asarray(errors[p]) for p in POLICIES}
    arrays.update(extra_arrays or {})
    with outputs.atomic_path(out / "curves.npz") as tmp:
        np.savez_compressed(tmp, **arrays)
    outputs.phase("write")  # test hook: between files, the work folder half-written
    summary["files"] = ["curves.csv", "curves.npz", "summary.json", "errors.png"]
    outputs.write_json(out / "summary.json", summary)
    with outputs.atomic_path(out / "errors.png") as tmp:
        plot_curves(errors, tmp, title)
    return summary


def _csv_float(x) -> str:
    return "nan" if x is None else f"{x:.8g}"
