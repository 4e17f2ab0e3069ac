"""Validation study: the edge-independence approximation against exact inference (docs/model.md, section 6).

For each ``k`` from ``--min-k`` to ``--max-k`` and each trial, one scene
(``sims.abstract.sample_scene``, ``--objects`` objects, default ``max(2, k // 2)``) is
explored by two planners with paired seeds (same scene, same tie-breaking key and same
flip noise at every action index): one pushes the arg-max of the approximate score
(``infogain.expected_info_gain``), the other the arg-max of the exact score
(``exact.expected_info_gain``). Parameters are the same for both: fixed at the
simulator's noise level (``theta = [[f, f], [1 - f, 1 - f]]``, ``pi = 1 / objects``), or,
with ``--fit em``, re-estimated after every action by approximate MAP-EM; either way the
planners differ only in the score.

Before every action (step 0 = no data) and on the states of both planners it records:
the error of the approximate marginals against the exact ones (mean and max |diff|
over edges); for each score (``approx``, and the cheap alternatives ``mi_pushed``, the
mutual information between the pushed edges and the outcome under edge independence,
``O(K^2)``, ``entropy_pushed``, the summed entropy of the pushed edges, and ``random``)
whether its choice is an exact arg-max (top-1), the Spearman correlation of its scores
with the exact ones, and the regret ``max IG* - IG*[choice]``; the average error per edge
against the ground truth of the approximate and of the exact marginals; the exact
probability of the true partition and whether it is the MAP.

Outputs in ``--out`` (all or nothing, ``studies.results.outputs``): ``validate.csv`` (one row per k,
trial, planner, step), ``summary.json`` (also returned; strict JSON: a mean that is undefined in
every state, such as the Spearman correlation of the random score, is null with a ``NAME_why``
beside it), ``marginal_error.png``, ``regret.png``, ``error_curves.png``.
"""

from __future__ import annotations

import argparse
import csv
import io
import os
import sys
import time
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from scipy import stats
from tqdm import tqdm

from miil_jax import em, exact, infogain, model, planner
from sims.abstract import sample_scene, simulate_push
from studies import options, seeds
from studies.results import outputs

__all__ = ["SCORES", "add_arguments", "cheap_scores", "run", "summarise"]

SCORES = ("approx", "mi_pushed", "entropy_pushed", "random")
PLANNERS = ("approx", "exact")  # planner 0 pushes by the approximate score, planner 1 by the exact one


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Adds the study's options to ``parser`` (``miil validate``)."""
    parser.add_argument("--min-k", type=int, default=4, help="smallest number of segments")
    parser.add_argument("--max-k", type=int, default=8, help=f"largest number of segments (<= {exact.MAX_K})")
    parser.add_argument("--trials", type=int, default=20, help="scenes per k (paired across planners)")
    parser.add_argument("--actions", type=int, default=12, help="pushes per trial")
    parser.add_argument("--objects", type=int, default=0, help="objects per scene (0: max(2, k // 2))")
    options.add_flip(parser)
    parser.add_argument("--fit", choices=("fixed", "em"), default="fixed", help="parameters: fixed or EM")
    parser.add_argument(
        "--seed", type=seeds.seed, default=0, help=f"base PRNG seed, an integer in [0, {seeds.SEED_MAX}]"
    )
    options.add_out(parser, "results/validate")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--no-figures", action="store_true", help="skip the PNG figures")


def _check_args(args) -> None:
    if not 2 <= args.min_k <= args.max_k:
        raise ValueError(f"need 2 <= --min-k <= --max-k; got {args.min_k}, {args.max_k}")
    if args.max_k > exact.MAX_K:
        exact.set_partitions(args.max_k)  # raises, naming the memory
    for name in ("trials", "actions"):
        if getattr(args, name) < 1:
            raise ValueError(f"--{name} must be >= 1; got {getattr(args, name)}")
    if not 0 <= args.flip <= options.FLIP_MAX:
        raise ValueError(f"--flip must lie in [0, {options.FLIP_MAX}]; got {args.flip}")
    if args.objects < 0 or args.objects > args.min_k:
        raise ValueError(f"--objects must be in [0, --min-k]; got {args.objects}")


def _binary_entropy(p):
    return -(jax.scipy.special.xlogy(p, p) + jax.scipy.special.xlogy(1 - p, 1 - p))


def cheap_scores(counts, params):
    """``(2, K)`` alternative scores: pushed-edge mutual information and pushed-edge entropy.

    ``mi_pushed[v] = sum_j H(r_vj) - q_vj H(theta_10) - (1 - q_vj) H(theta_00)``, the exact
    mutual information between ``o`` and the edges at ``v`` under edge independence.
    """
    q = jax.nn.sigmoid(model.log_odds(counts, params))
    off = ~jnp.eye(counts.shape[0], dtype=bool)
    r = infogain.move_probabilities(q, params.theta)
    t = params.theta[:, 0]
    mi = _binary_entropy(r) - q * _binary_entropy(t[1]) - (1 - q) * _binary_entropy(t[0])
    ent = _binary_entropy(q)
    return jnp.stack([jnp.sum(jnp.where(off, mi, 0.0), 1), jnp.sum(jnp.where(off, ent, 0.0), 1)])


def _measure_one(chunks, valid, counts, params, labels):
    k = counts.shape[0]
    i, j = exact.edge_index(k)
    alpha = jnp.ones((), counts.dtype)
    q_exact, log_norm, best, map_labels = exact.posterior_summary_traced(
        chunks, valid, counts, params, alpha, "edge"
    )
    q_approx = jax.nn.sigmoid(model.log_odds(counts, params))[i, j]
    ig_exact = exact.expected_info_gain_traced(chunks, valid, counts, params, alpha, "edge")
    ig_approx = infogain.expected_info_gain_traced(counts, params, "highest")
    truth = (labels[i] == labels[j]).astype(counts.dtype)
    a, b, shift = exact.edge_weights(counts, params, "edge")
    log_p_true = truth @ a + (1 - truth) @ b + shift - log_norm
    map_is_true = jnp.all(exact.canonical_labels(labels) == map_labels)
    scores = jnp.concatenate([ig_approx[None], cheap_scores(counts, params)])
    return dict(
        q_exact=q_exact,
        q_approx=q_approx,
        truth=truth,
        ig_exact=ig_exact,
        scores=scores,
        log_p_true=log_p_true,
        map_is_true=map_is_true,
    )


@jax.jit
def _measure(chunks, valid, counts, params, labels):
    """Measurements of a batch ``(B, k, k, 4)`` of states, one at a time (bounded memory)."""
    return jax.lax.map(lambda x: _measure_one(chunks, valid, *x), (counts, params, labels))


@partial(jax.jit, static_argnames=("fit",))
def _advance(counts, params, labels, pushed, key, flip, fit):
    """Simulates the pushes and updates counts (and params with ``fit == "em"``) of a batch."""
    moved = jax.vmap(simulate_push, in_axes=(0, 0, 0, None))(key, labels, pushed, flip)
    counts = jax.vmap(model.update_counts_traced)(counts, pushed, moved)
    if fit == "em":
        params = jax.vmap(lambda c, p: em.fit_traced(c, p, em.default_prior(), 100, jnp.asarray(1e-6)))(
            counts, params
        )
    return counts, params


def _spearman(x, y):
    if np.ptp(x) <= 1e-9 * max(1e-30, np.abs(x).max()) or np.ptp(y) <= 1e-9 * max(1e-30, np.abs(y).max()):
        return float("nan")
    return float(stats.spearmanr(x, y).statistic)


def _run_k(k, args, bar):
    objects = args.objects or max(2, k // 2)
    trials = args.trials
    key = jax.random.fold_in(jax.random.PRNGKey(args.seed), k)
    scene_keys = jax.random.split(jax.random.fold_in(key, 0), trials)
    labels = jax.vmap(lambda kk: sample_scene(kk, objects, k))(scene_keys)  # (T, k)
    f = args.flip
    p0 = model.Params(
        jnp.asarray([[f, f], [1 - f, 1 - f]], jnp.float32), jnp.asarray(1.0 / objects, jnp.float32)
    )
    batch = 2 * trials  # [trial, planner] flattened
    labels_b = jnp.repeat(labels, 2, axis=0)
    counts = jnp.zeros((batch, k, k, 4), jnp.float32)
    params = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (batch,) + x.shape), p0)
    chunks, valid = exact.partition_chunks(k, exact.gain_chunk(k))
    rows = []
    for step in range(args.actions + 1):
        m = jax.device_get(_measure(chunks, valid, counts, params, labels_b))
        step_key = jax.random.fold_in(jax.random.fold_in(key, 1), step)
        choose_keys = jax.random.split(jax.random.fold_in(step_key, 0), trials)
        all_scores = np.concatenate([m["scores"], np.zeros((batch, 1, k), np.float32)], axis=1)  # + random
        pushes = np.zeros(batch, np.int32)
        for b in range(batch):
            t, pl = divmod(b, 2)
            ig = m["ig_exact"][b]
            best = ig.max()
            row = dict(k=k, trial=t, planner=PLANNERS[pl], step=step, objects=objects)
            diff = np.abs(m["q_approx"][b] - m["q_exact"][b])
            row.update(marg_mean_abs=float(diff.mean()), marg_max_abs=float(diff.max()))
            row["err_approx_q"] = float(np.abs(m["q_approx"][b] - m["truth"][b]).mean())
            row["err_exact_q"] = float(np.abs(m["q_exact"][b] - m["truth"][b]).mean())
            row["log_p_true"] = float(m["log_p_true"][b])
            row["map_is_true"] = int(m["map_is_true"][b])
            row["best_exact_gain"] = float(best)
            for s, name in enumerate(SCORES):
                choice = int(planner.choose(jnp.asarray(all_scores[b, s]), choose_keys[t]))
                row[f"regret_{name}"] = float(max(0.0, best - ig[choice]))
                row[f"top1_{name}"] = int(ig[choice] >= best - 1e-5 * abs(best))
                row[f"spearman_{name}"] = (
                    _spearman(all_scores[b, s], ig) if name != "random" else float("nan")
                )
            own = ig if pl == 1 else all_scores[b, 0]
            pushes[b] = int(planner.choose(jnp.asarray(own), choose_keys[t]))
            row["pushed"] = int(pushes[b])
            rows.append(row)
        bar.update(1)
        if step == args.actions:
            break
        noise_keys = jnp.repeat(jax.random.split(jax.random.fold_in(step_key, 1), trials), 2, axis=0)
        counts, params = _advance(counts, params, labels_b, jnp.asarray(pushes), noise_keys, f, args.fit)
    return rows


def _mean(rows, key):
    v = np.array([r[key] for r in rows], float)
    v = v[np.isfinite(v)]
    return float(v.mean()) if v.size else float("nan")


_UNDEFINED = "undefined in every state averaged"
_WHY = {  # why a mean over states can be undefined (null in summary.json)
    "spearman_random": "the random score ranks nothing: no rank correlation",
    "spearman": "constant scores (or constant exact gains) in every state: rank correlation undefined",
}


def _put(entry: dict, name: str, value, why: str = _UNDEFINED) -> None:
    """``entry[name] = value``, or null with the reason in ``entry[name + "_why"]`` when it is not
    finite (strict JSON, ``studies.results.outputs``)."""
    entry[name] = outputs.finite_or_null(value)
    if entry[name] is None:
        entry[f"{name}_why"] = why


def _why(stat: str, score: str) -> str:
    return _WHY.get(f"{stat}_{score}", _WHY.get(stat, _UNDEFINED))


def summarise(rows, args) -> dict:
    """Per k and per action means (approximate planner's states unless named), plus overall verdicts."""
    out = {
        "config": {
            n: getattr(args, n) for n in ("min_k", "max_k", "trials", "actions", "flip", "fit", "seed")
        }
    }
    per_k = {}
    for k in sorted({r["k"] for r in rows}):
        rk = [r for r in rows if r["k"] == k]
        steps = []
        for step in range(args.actions + 1):
            ra = [r for r in rk if r["step"] == step and r["planner"] == "approx"]
            re_ = [r for r in rk if r["step"] == step and r["planner"] == "exact"]
            entry = {
                "step": step,
                "marg_mean_abs": _mean(ra, "marg_mean_abs"),
                "marg_max_abs": float(max(r["marg_max_abs"] for r in ra)),
                "error_approx_planner": _mean(ra, "err_approx_q"),
                "error_exact_planner": _mean(re_, "err_exact_q"),
                "error_approx_planner_exact_marginals": _mean(ra, "err_exact_q"),
                "p_true_approx_planner": float(np.mean([np.exp(r["log_p_true"]) for r in ra])),
                "p_true_exact_planner": float(np.mean([np.exp(r["log_p_true"]) for r in re_])),
                "best_exact_gain": _mean(ra, "best_exact_gain"),
            }
            for name in SCORES:
                for stat in ("regret", "top1", "spearman"):
                    _put(entry, f"{stat}_{name}", _mean(ra, f"{stat}_{name}"), _why(stat, name))
            steps.append(entry)
        acted = [r for r in rk if r["step"] >= 1]
        overall = {name: {} for name in SCORES}
        for name in SCORES:
            for stat in ("regret", "top1", "spearman"):
                _put(overall[name], stat, _mean(acted, f"{stat}_{name}"), _why(stat, name))
        cheap = [n for n in SCORES if n != "random"]
        final = args.actions
        ea = np.array([r["err_approx_q"] for r in rk if r["step"] == final and r["planner"] == "approx"])
        ee = np.array([r["err_exact_q"] for r in rk if r["step"] == final and r["planner"] == "exact"])
        test = stats.ttest_rel(ea, ee) if len(ea) > 1 and np.ptp(ea - ee) > 0 else None
        per_k[str(k)] = {
            "partitions": int(exact.bell_number(k)),
            "objects": rk[0]["objects"],
            "per_action": steps,
            "overall": overall,
            "lowest_regret_cheap_score": min(cheap, key=lambda n: _or_inf(overall[n]["regret"])),
            "mean_best_exact_gain": _mean(acted, "best_exact_gain"),
            "marg_mean_abs_all_states": _mean(rk, "marg_mean_abs"),
            "marg_max_abs_all_states": float(max(r["marg_max_abs"] for r in rk)),
            "map_is_true_final": {
                p: _mean([r for r in rk if r["step"] == final and r["planner"] == p], "map_is_true")
                for p in PLANNERS
            },
            "final_error": {"approx_planner": float(ea.mean()), "exact_planner": float(ee.mean())},
            "final_error_paired_t": None
            if test is None
            else {"t": float(test.statistic), "p": float(test.pvalue)},
        }
    out["per_k"] = per_k
    return out


def _or_inf(x):
    return float("inf") if x is None else x


def _figures(summary, out_dir):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    per_k = summary["per_k"]
    specs = [
        (
            "marginal_error.png",
            [("marg_mean_abs", "-", "mean"), ("marg_max_abs", ":", "max")],
            "|q approx - q exact|",
        ),
        (
            "regret.png",
            [(f"regret_{n}", ls, n) for n, ls in zip(SCORES, ("-", "--", ":", "-."), strict=True)],
            "regret (nats of exact gain)",
        ),
        (
            "error_curves.png",
            [("error_approx_planner", "-", "approx planner"), ("error_exact_planner", "--", "exact planner")],
            "average error per edge",
        ),
    ]
    for fname, series, ylabel in specs:
        fig, ax = plt.subplots(figsize=(6.4, 4.2))
        for c, (k, d) in enumerate(per_k.items()):
            steps = [e["step"] for e in d["per_action"]]
            for key, ls, label in series:
                ax.plot(steps, [e[key] for e in d["per_action"]], ls, color=f"C{c}", label=f"k={k} {label}")
        ax.set_xlabel("actions")
        ax.set_ylabel(ylabel)
        ax.legend(fontsize=6, ncol=2)
        fig.tight_layout()
        with outputs.atomic_path(os.path.join(out_dir, fname)) as tmp:
            fig.savefig(tmp, dpi=120)
        plt.close(fig)


def run(args: argparse.Namespace) -> dict:
    """Runs the study, writes CSV, ``summary.json`` and figures to ``args.out``; returns the summary."""
    _check_args(args)
    with outputs.output_dir(args.out, getattr(args, "overwrite", False)) as work:
        ks = list(range(args.min_k, args.max_k + 1))
        start = time.perf_counter()
        rows = []
        outputs.phase("run")
        with tqdm(
            total=len(ks) * (args.actions + 1), disable=args.no_progress, desc="validate", unit="step"
        ) as bar:
            for k in ks:
                bar.set_postfix(k=k)
                rows.extend(_run_k(k, args, bar))
        text = io.StringIO(newline="")
        writer = csv.DictWriter(text, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
        outputs.write_text(work / "validate.csv", text.getvalue())
        outputs.phase("write")
        summary = summarise(rows, args)
        summary["seconds"] = time.perf_counter() - start
        outputs.write_json(work / "summary.json", summary, indent=1)
        if not getattr(args, "no_figures", False):
            _figures(summary, work)
        return summary


def main(argv=None) -> dict:
    """``miil validate ARGV``: parse, run, and return the summary."""
    parser = argparse.ArgumentParser(prog="miil validate", description=__doc__.splitlines()[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    main(sys.argv[1:])
