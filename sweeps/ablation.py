"""The learning ablation's table and figure from its DB (docs/model.md, section 4, "Ablation").

    miil sweep sweeps/learning-ablation.toml --out results/sweep-learning-ablation
    python sweeps/ablation.py results/sweep-learning-ablation/sweep.duckdb \
        --out docs/results/learning-ablation

Per setting (a [[cells]] entry of the sweep, on every seed of [sweep] seeds), pooled over seeds as
mean ± sd between seeds, with "k/n" the seeds on which a claim holds:

- t_8v6: the paper's paired t-test of 6 informed against 8 random actions (holds: t < 0, p < 0.05);
- early: informed minus random mean error over actions 1-3 (> 0: random ahead, the paper's first
  observation; holds: > 0);
- lower_from_6: informed's mean error below random's at every count from the 6th on;
- r_match_13: random actions whose mean error reaches that of 13 informed ones (the paper: 16);
- e6, e15, e30: each policy's mean error after 6, 15 and 30 actions;
- capped: the share of refits that stopped at the iteration cap (else they met their tolerance);
- jumps: trials per seed whose error rose by more than 0.15 after a single push;
- t_sd_trials: the spread of the t-test that 100 trials alone give, the standard deviation of t over
  bootstrap resamples of a seed's trials (averaged over seeds), beside the spread between seeds: if
  the two agree, the seeds differ by no more than the luck of drawing 100 trials.

Writes ``ablation.md`` (the table), ``ablation.json`` (every number, per seed too) and
``ablation.png`` (each setting's two mean curves, every seed's trials pooled, and the spread of the
seeds' means) to ``--out``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from pathlib import Path

import duckdb
import numpy as np
from scipy import stats

from studies.results.report import JUMP

BOOTSTRAP = 400  # resamples per seed for t_sd_trials (fixed generator: the table is reproducible)


def _paired_t(d: np.ndarray) -> np.ndarray:
    """The paired t statistic of the differences along the last axis."""
    n = d.shape[-1]
    return d.mean(-1) / (d.std(-1, ddof=1) / np.sqrt(n))


def _finite(x) -> float | None:
    return float(x) if np.isfinite(x) else None


def bootstrap_t_sd(d: np.ndarray, resamples: int = BOOTSTRAP) -> float:
    """The standard deviation of the paired t over resamples of the trials (with replacement)."""
    rng = np.random.default_rng(0)
    idx = rng.integers(0, d.size, size=(resamples, d.size))
    t = _paired_t(d[idx])
    t = t[np.isfinite(t)]  # a resample of equal differences has no t
    return float(np.std(t, ddof=1)) if t.size > 1 else float("nan")


def _label(options: dict) -> str:
    return ", ".join(f"{k}={v}" for k, v in options.items() if k != "seed" and v is not None) or "base"


def load(db: Path) -> dict:
    """``{setting_id: {"label", "seeds": {seed: {"informed": (T, A+1), "random": ..., "converged_*"}}}}``."""
    con = duckdb.connect(str(db), read_only=True)
    try:
        axes = json.loads(con.execute("SELECT axes FROM sweep").fetchone()[0])
        cols = ", ".join(f'"{a}"' for a in axes)
        cells = con.execute(f"SELECT cell_id, setting_id, {cols} FROM cells ORDER BY cell_id").fetchall()
        rows = con.execute(
            "SELECT cell_id, policy, trial, action, error, converged FROM trials "
            "ORDER BY cell_id, policy, trial, action"
        ).fetchnumpy()
    finally:
        con.close()
    settings: dict = {}
    for cell_id, setting_id, *values in cells:
        options = dict(zip(axes, values, strict=True))
        s = settings.setdefault(setting_id, {"label": _label(options), "seeds": {}})
        s["seeds"][options.get("seed")] = {"cell_id": cell_id}
    by_cell = {cell["cell_id"]: cell for s in settings.values() for cell in s["seeds"].values()}
    for cell_id in np.unique(rows["cell_id"]):
        pick = rows["cell_id"] == cell_id
        for policy in ("informed", "random"):
            m = pick & (rows["policy"] == policy)
            trials, actions = rows["trial"][m], rows["action"][m]
            shape = (trials.max() + 1, actions.max() + 1)
            err = np.zeros(shape)
            err[trials, actions] = rows["error"][m]
            conv = np.ma.getdata(rows["converged"][m]).astype(float)
            mask = np.ma.getmaskarray(rows["converged"][m])
            c = np.full(shape, np.nan)
            c[trials, actions] = np.where(mask, np.nan, conv)
            by_cell[int(cell_id)][policy] = err
            by_cell[int(cell_id)][f"converged_{policy}"] = c[:, 1:]
    return settings


def cell_metrics(cell: dict) -> dict:
    i, r = cell["informed"], cell["random"]
    mi, mr = i.mean(0), r.mean(0)
    actions = len(mi) - 1
    if actions < 8:
        raise SystemExit(f"the ablation needs 8 actions a trial or more (the 6-vs-8 test), not {actions}")
    with np.errstate(all="ignore"):  # equal differences: no variance, t undefined (None below)
        t, p = stats.ttest_rel(i[:, 6], r[:, 8])
        t_sd = bootstrap_t_sd(i[:, 6] - r[:, 8])
    hits = np.nonzero(mr <= mi[13])[0] if actions >= 13 else np.array([])
    out = {
        "t_8v6": _finite(t),
        "p_8v6": _finite(p),
        "t_sd_trials": _finite(t_sd),
        "early": float((mi[1:4] - mr[1:4]).mean()),
        "lower_from_6": bool(np.all(mi[6:] < mr[6:])),
        "r_match_13": int(hits[0]) if hits.size else None,
    }
    for a in (6, 15, 30):
        if a < len(mi):
            out[f"e{a}_informed"], out[f"e{a}_random"] = float(mi[a]), float(mr[a])
    for policy, e in (("informed", i), ("random", r)):
        conv = cell[f"converged_{policy}"]
        out[f"capped_{policy}"] = None if np.isnan(conv).all() else float(1 - np.nanmean(conv))
        out[f"jumps_{policy}"] = int((np.diff(e, axis=1).max(axis=1) > JUMP).sum())
    return out


def _mean_sd(xs):
    xs = [x for x in xs if x is not None]
    if not xs:
        return None, None
    return float(np.mean(xs)), (float(np.std(xs, ddof=1)) if len(xs) > 1 else None)


def pooled(setting: dict) -> dict:
    per_seed = {seed: cell_metrics(cell) for seed, cell in sorted(setting["seeds"].items())}
    ms = list(per_seed.values())
    out = {"label": setting["label"], "seeds": len(ms)}
    out["holds_8v6"] = sum(m["t_8v6"] is not None and m["t_8v6"] < 0 and m["p_8v6"] < 0.05 for m in ms)
    out["early_holds"] = sum(m["early"] > 0 for m in ms)
    out["lower_from_6"] = sum(m["lower_from_6"] for m in ms)
    for key in ms[0]:
        if key in ("p_8v6", "lower_from_6"):
            continue
        out[key] = _mean_sd([m[key] for m in ms])
    out["per_seed"] = per_seed
    return out


def _f(ms, digits=3):
    mean, sd = ms
    if mean is None:
        return "n/a"
    return f"{mean:.{digits}f}" + ("" if sd is None else f" ± {sd:.{digits}f}")


def table(rows: list[dict]) -> str:
    head = (
        "| setting | t(6 vs 8) | t's sd from 100 trials | holds | early (random ahead) | lower from 6th | "
        "r to match 13 | "
        "e6 i / r | e15 i / r | e30 i / r | capped i / r | jumps i / r |"
    )
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for r in rows:
        n = r["seeds"]
        lines.append(
            f"| {r['label']} | {_f(r['t_8v6'], 2)} | {_f(r['t_sd_trials'], 2)} | {r['holds_8v6']}/{n} | "
            f"{_f(r['early'], 4)} "
            f"({r['early_holds']}/{n}) | {r['lower_from_6']}/{n} | {_f(r['r_match_13'], 1)} | "
            f"{_f(r.get('e6_informed', (None, None)))} / {_f(r.get('e6_random', (None, None)))} | "
            f"{_f(r.get('e15_informed', (None, None)))} / {_f(r.get('e15_random', (None, None)))} | "
            f"{_f(r.get('e30_informed', (None, None)))} / {_f(r.get('e30_random', (None, None)))} | "
            f"{_f(r['capped_informed'], 4)} / {_f(r['capped_random'], 4)} | "
            f"{_f(r['jumps_informed'], 1)} / {_f(r['jumps_random'], 1)} |"
        )
    return "\n".join(lines)


def figure(settings: dict, rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(rows)
    cols = min(4, n)
    fig, axes = plt.subplots(math.ceil(n / cols), cols, figsize=(3.6 * cols, 2.9 * math.ceil(n / cols)),
                             dpi=110, squeeze=False, sharey=True)  # fmt: skip
    for ax, (setting_id, setting), row in zip(axes.flat, settings.items(), rows, strict=False):
        for policy, color in (("informed", "tab:blue"), ("random", "tab:red")):
            means = np.stack([c[policy].mean(0) for c in setting["seeds"].values()])
            pooled_mean = np.concatenate([c[policy] for c in setting["seeds"].values()]).mean(0)
            x = np.arange(means.shape[1])
            ax.plot(x, pooled_mean, color=color, label=policy)
            ax.fill_between(x, means.min(0), means.max(0), color=color, alpha=0.2, lw=0)
        ax.set_yscale("log")
        title = (
            f"{setting_id}: {row['label']}\nt {_f(row['t_8v6'], 1)}, holds {row['holds_8v6']}/{row['seeds']}"
        )
        ax.set_title(title, fontsize=7)
        ax.grid(True, which="both", alpha=0.3)
        ax.tick_params(labelsize=7)
    for ax in list(axes.flat)[n:]:
        ax.axis("off")
    axes.flat[0].legend(fontsize=7)
    fig.supxlabel("actions", fontsize=8)
    fig.supylabel(
        "average error per edge (mean over every seed's trials; band: the seeds' means)", fontsize=8
    )
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def _replace(path: Path, write) -> None:
    tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")
    write(tmp)
    os.replace(tmp, path)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("db", type=Path)
    parser.add_argument("--out", type=Path, required=True, help="folder for ablation.md, .json, .png")
    parser.add_argument(
        "--names", type=lambda s: s.split(";"), default=None, metavar="NAME;NAME;...",
        help="a short name per setting, in the sweep's order (default: the options it sets)",
    )  # fmt: skip
    args = parser.parse_args(argv)
    settings = load(args.db)
    if args.names is not None:
        if len(args.names) != len(settings):
            parser.error(f"--names gives {len(args.names)} names for {len(settings)} settings")
        for setting, name in zip(settings.values(), args.names, strict=True):
            setting["label"] = name
    rows = [pooled(s) for s in settings.values()]
    args.out.mkdir(parents=True, exist_ok=True)
    text = table(rows)
    # each file whole or not at all: written beside its name, then renamed over it
    _replace(args.out / "ablation.md", lambda p: p.write_text(text + "\n"))
    _replace(
        args.out / "ablation.json", lambda p: p.write_text(json.dumps(rows, indent=1, allow_nan=False) + "\n")
    )
    _replace(args.out / "ablation.png", lambda p: figure(settings, rows, p))
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
