"""Are two versions' studies the same in distribution? ``miil study`` outputs of the same seeds, old
against new: the headline paired t-test, every action's mean error, the pushes, EM's steps.

    python benchmarks/compare_studies.py --old results/old-{seed} --new results/new-{seed} \\
        --seeds 0 1 2 3 4 --out benchmarks/results/compare.json

``{seed}`` in ``--old`` and ``--new`` is replaced by each seed; each folder holds a study's
``curves.npz``. Per seed: the headline t (informed after 6 pushes against random after 8, the
paper's test) of both, their difference in units of the old t's bootstrap standard error (the sd of
t over resamples of the old study's trials, ``--resamples`` of them, a fixed key), the largest
difference of an action's mean error in units of its standard error (per policy), the share of the
pushes that are the same, and EM's mean steps. A change that moves only rounding keeps every
difference well under one standard error.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from studies.results import report

POLICIES = ("informed", "random")


def _load(template: str, seed: int) -> dict:
    path = Path(template.format(seed=seed)) / "curves.npz"
    if not path.is_file():
        raise SystemExit(f"compare_studies: no study at {path} (run miil study --seed {seed} --out ...)")
    with np.load(path) as f:
        return {k: f[k] for k in f.files}


def _t(informed: np.ndarray, random: np.ndarray) -> float:
    return float(report.paired_ttest(informed, random)["t"])


def compare(old: dict, new: dict, resamples: int, ttest_actions=(8, 6)) -> dict:
    """The comparison of one seed's two studies (``curves.npz`` contents)."""
    random_n, informed_n = ttest_actions
    t_old = _t(old["informed"][:, informed_n], old["random"][:, random_n])
    t_new = _t(new["informed"][:, informed_n], new["random"][:, random_n])
    rng = np.random.default_rng(0)
    trials = old["informed"].shape[0]
    boot = []
    for _ in range(resamples):
        rows = rng.integers(0, trials, trials)
        boot.append(_t(old["informed"][rows, informed_n], old["random"][rows, random_n]))
    t_se = float(np.std(boot, ddof=1))
    out = {
        "t_old": t_old,
        "t_new": t_new,
        "t_bootstrap_se_old": t_se,
        "t_difference_in_se": (t_new - t_old) / t_se,
    }
    for p in POLICIES:
        se = old[p].std(axis=0, ddof=1) / np.sqrt(trials)
        diff = np.abs(new[p].mean(axis=0) - old[p].mean(axis=0))
        ratio = np.where(se > 0, diff / np.where(se > 0, se, 1.0), np.where(diff > 0, np.inf, 0.0))
        out[f"{p}_largest_mean_difference_in_se"] = float(np.max(ratio))
        out[f"{p}_pushes_same"] = float(np.mean(old[f"pushed_{p}"] == new[f"pushed_{p}"]))
        out[f"{p}_em_steps_mean_old_new"] = [
            float(np.mean(old[f"em_steps_{p}"])),
            float(np.mean(new[f"em_steps_{p}"])),
        ]
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    parser.add_argument("--old", required=True, help="the old version's study folder, with {seed}")
    parser.add_argument("--new", required=True, help="the new version's study folder, with {seed}")
    parser.add_argument("--seeds", type=int, nargs="+", required=True, help="the seeds both ran")
    parser.add_argument("--resamples", type=int, default=1000, help="bootstrap resamples of t")
    parser.add_argument("--out", help="also write the JSON here")
    args = parser.parse_args(argv)
    for name in ("old", "new"):
        if "{seed}" not in getattr(args, name) and len(args.seeds) > 1:
            parser.error(f"--{name} must contain {{seed}} when several seeds are given")
    if args.resamples < 2:
        parser.error("--resamples must be at least 2")
    rows = []
    for seed in args.seeds:
        row = {"seed": seed, **compare(_load(args.old, seed), _load(args.new, seed), args.resamples)}
        rows.append(row)
        print(
            f"seed {seed}: t {row['t_old']:.2f} -> {row['t_new']:.2f} "
            f"({row['t_difference_in_se']:+.2f} se); largest mean difference "
            + ", ".join(f"{p} {row[f'{p}_largest_mean_difference_in_se']:.2f} se" for p in POLICIES)
            + "; pushes the same "
            + ", ".join(f"{p} {100 * row[f'{p}_pushes_same']:.1f} %" for p in POLICIES)
            + "; EM steps "
            + ", ".join(
                "{} {:.1f} -> {:.1f}".format(p, *row[f"{p}_em_steps_mean_old_new"]) for p in POLICIES
            ),
            flush=True,
        )
    result = {"old": args.old, "new": args.new, "resamples": args.resamples, "seeds": rows}
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
