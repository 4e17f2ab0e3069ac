"""A tiny end-to-end run of the validation study (``miil validate``)."""

from __future__ import annotations

import argparse
import csv
import json

import jax.numpy as jnp
import numpy as np
import pytest

from miil_jax import model
from studies import validate


def _args(tmp_path, **over):
    parser = argparse.ArgumentParser()
    validate.add_arguments(parser)
    args = parser.parse_args(
        [
            "--min-k",
            "4",
            "--max-k",
            "5",
            "--trials",
            "2",
            "--actions",
            "2",
            "--out",
            str(tmp_path),
            "--no-progress",
        ]
    )
    for name, value in over.items():
        setattr(args, name, value)
    return args


def test_validate_end_to_end(tmp_path):
    summary = validate.run(_args(tmp_path))
    for name in ("validate.csv", "summary.json", "marginal_error.png", "regret.png", "error_curves.png"):
        assert (tmp_path / name).stat().st_size > 0, name
    with open(tmp_path / "validate.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 2 * 2 * 3 * 2  # k values x trials x (actions + 1) x planners
    # Strict JSON (no NaN): an undefined mean is null with the reason beside it.
    saved = json.loads((tmp_path / "summary.json").read_text(), parse_constant=_refuse)
    assert saved["per_k"].keys() == {"4", "5"}
    overall = saved["per_k"]["4"]["overall"]["random"]
    assert overall["spearman"] is None and "ranks nothing" in overall["spearman_why"]
    step0 = saved["per_k"]["4"]["per_action"][0]  # no data: every score is constant
    assert step0["spearman_approx"] is None and "constant" in step0["spearman_approx_why"]
    for d in summary["per_k"].values():
        steps = d["per_action"]
        assert len(steps) == 3
        # Step 0 has no data: both planners' states coincide and every regret is finite and >= 0.
        assert steps[0]["error_approx_planner_exact_marginals"] == pytest.approx(
            steps[0]["error_exact_planner"], abs=1e-6
        )
        for e in steps:
            assert 0 <= e["marg_mean_abs"] <= e["marg_max_abs"] <= 1
            assert e["regret_approx"] >= 0 and 0 <= e["top1_approx"] <= 1
        assert d["lowest_regret_cheap_score"] in ("approx", "mi_pushed", "entropy_pushed")
    # With no data every push is equally informative (symmetry), so every choice is an exact arg-max.
    assert all(int(r["top1_random"]) == 1 for r in rows if r["step"] == "0")


def _refuse(name):
    raise AssertionError(f"summary.json holds {name}, which is not JSON")


def test_flip_one_half_is_accepted(tmp_path):
    """--flip is one rule for every command, [0, 0.5] (studies.options): 0.5 is pure noise, not an
    error (it was refused here, accepted by the abstract study)."""
    validate._check_args(_args(tmp_path, flip=0.5))
    with pytest.raises(ValueError, match="flip"):
        validate._check_args(_args(tmp_path, flip=0.6))


def test_cheap_scores_pushed_mutual_information():
    """``mi_pushed`` against a loop over the pushed edges (H(r) - E_g H(o | g))."""
    counts = model.empty_counts(4)
    counts = model.update_counts(counts, 0, jnp.asarray([1, 1, 0, 0], bool))
    params = model.Params(jnp.asarray([[0.2, 0.3], [0.8, 0.7]]), jnp.asarray(0.4))
    mi, ent = np.asarray(validate.cheap_scores(counts, params))
    q = np.asarray(model.edge_posterior(counts, params), np.float64)

    def h(p):
        return -sum(x * np.log(x) for x in (p, 1 - p) if x > 0)

    for v in range(4):
        want_mi = sum(
            h(q[v, j] * 0.8 + (1 - q[v, j]) * 0.2) - q[v, j] * h(0.8) - (1 - q[v, j]) * h(0.2)
            for j in range(4)
            if j != v
        )
        want_ent = sum(h(q[v, j]) for j in range(4) if j != v)
        assert mi[v] == pytest.approx(want_mi, rel=1e-4)
        assert ent[v] == pytest.approx(want_ent, rel=1e-4)


def test_bad_arguments(tmp_path):
    with pytest.raises(ValueError, match="GiB"):
        validate.run(_args(tmp_path, max_k=13))
    with pytest.raises(ValueError, match="min-k"):
        validate.run(_args(tmp_path, min_k=6, max_k=5))
