"""Experiment behind docs/study.md ("--stuck-by object"): per-segment vs object-pooled success weighting.

    PYTHONPATH=. python benchmarks/try_pooled_success.py {plain,segment,pooled}

The abstract study with 30 % of objects stuck (defaults otherwise, seed 0). `pooled` replaces
`planner.success_probability` for this run only: each segment's push record is pooled with those
of the segments it probably shares an object with (weights q, the edge posterior). Not kept in
the library: it gained little over `segment` (the `--success-weighted` estimate).
"""

import sys

import jax.numpy as jnp
from scipy import stats

from miil_jax import planner
from sims import abstract


def pooled_success_probability(state, strength=2.0):
    q = planner.posterior(state)
    weights = jnp.where(jnp.eye(q.shape[0], dtype=bool), 1.0, q)
    record = weights @ state.pushes
    total = state.pushes.sum(0)
    rate = (total[1] + 1.0) / (total[0] + 2.0)
    return (record[:, 1] + strength * rate) / (record[:, 0] + strength)


def main(mode: str) -> None:
    if mode not in ("plain", "segment", "pooled"):
        raise SystemExit("usage: try_pooled_success.py {plain,segment,pooled}")
    if mode == "pooled":
        planner.success_probability = pooled_success_probability
    cfg = abstract.StudyConfig(stuck=0.3, stuck_by="object", success_weighted=mode != "plain")
    out = abstract.run_study(cfg, progress=False)
    inf, rnd = out["informed"], out["random"]
    for a in (10, 20, 30):
        t = stats.ttest_rel(inf[:, a], rnd[:, a]).statistic
        means = f"informed {inf[:, a].mean():.3f}, random {rnd[:, a].mean():.3f}"
        print(f"{mode}: after {a} actions {means} (t {t:+.1f})")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "")
