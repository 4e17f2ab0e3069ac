"""Is a study's learning the data or the estimator? Each refit of an abstract study against the
refit's own exact answer (docs/model.md, section 4, "What the refits do").

For ``--trials`` paired trials of the paper's simulation (``sims.abstract``, one seed per
``--seeds`` entry) run with a learning configuration, every refit after every push is re-run in
float64 from the same start until it truly converges (``--long`` EM steps, tolerance 1e-12), and
from ``--restarts`` random starts. Per policy it reports:

- ``capped``: the share of the study's refits that stopped at the iteration cap;
- ``distance``: how far the study's estimate is from the fixed point its own start leads to
  (max |change| of theta and pi), median and 95th percentile over the capped refits;
- ``rate``: EM's linear convergence rate near that fixed point (the ratio of successive steps'
  changes), median: the closer to 1, the more steps a tolerance needs;
- ``trapped``: the share of refits whose fixed point's log posterior is below the best of the random
  restarts by more than 0.5 nats (EM stuck in a worse mode than the data allow), and the error per
  edge at that fixed point against the best restart's;
- ``jumps``: trials whose error rose by more than ``studies.results.report.JUMP`` after one push,
  and what moved at that push (pi, theta's rows);
- the error split by edges with data (``N + M > 0``) and without (whose posterior is ``pi``):
  ``error_observed_by_action``, ``error_unobserved_by_action`` and ``unobserved_share_by_action``,
  and the estimate's ``pi`` by action (``params_median_by_action``: every parameter's median);
- ``error_oracle_by_action``: the error of the posterior on the same counts under the oracle's
  parameters, the M-step with the true labels for ``q`` (the complete-data estimate: what the
  estimator would reach if it knew which pairs are one object), on every edge and on the edges with
  data (``error_oracle_observed_by_action``), and those parameters' medians: a
  curve that stalls under the oracle too is the data's (and the edge-independent posterior's), one
  that stalls only under the estimate is the estimator's.

    python benchmarks/em_diagnosis.py --seeds 0 1 --trials 20 --out results/em-diagnosis.json
    python benchmarks/em_diagnosis.py --prior ml --em-start restart --pi-update all \\
        --init-theta 0.25,0.25,0.75,0.75 --init-pi 0.5      # the learning of the studies before

Prints one JSON object (and writes it to ``--out``). CPU minutes: ``--trials 20`` at K = 60 and
30 actions is about 1,200 refits per policy and seed.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)  # a script of its own: the long refits run in float64

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from miil_jax import em, model, planner  # noqa: E402
from sims import abstract  # noqa: E402
from studies import options  # noqa: E402
from studies.results import report  # noqa: E402

TRAPPED_NATS = 0.5


def _study_states(cfg: abstract.StudyConfig):
    """Every trial's counts, estimate, start and fit after every action of both policies, in the
    study's float32 arithmetic: ``{policy: dict of (trials, actions, ...) arrays}`` and the labels."""
    learning = cfg.learning
    key = jax.random.PRNGKey(cfg.seed)
    key_scenes, key_actions = jax.random.split(key)
    labels = jax.vmap(lambda k: abstract.sample_scene(k, cfg.objects, cfg.segments))(
        jax.random.split(key_scenes, cfg.trials)
    )
    start = learning.start(jnp.float32)
    out = {}
    for policy in planner.POLICIES:

        def step(state, lab, k, policy=policy):
            k_select, k_noise = jax.random.split(k)
            v = planner.select_traced(state, k_select, None, policy, warmup=cfg.warmup)
            moved = abstract.simulate_push(k_noise, lab, v, cfg.flip)
            new = planner.update_traced(state, v, moved, learning=learning)
            return new, (
                new.counts,
                new.params,
                state.params if learning.warm_start else state.em_start,
                new.fit,
            )

        step = jax.jit(jax.vmap(step))
        states = jax.vmap(lambda _: planner.init(cfg.segments, start))(jnp.arange(cfg.trials))
        rows = []
        for t in range(cfg.actions):
            keys = jax.random.split(jax.random.fold_in(key_actions, t), cfg.trials)
            states, row = step(states, labels, keys)
            rows.append(jax.device_get(row))
        out[policy] = rows
    return out, np.asarray(labels)


def _objective(counts, params, prior):
    return em.log_likelihood(counts, params) + em.log_prior(params, prior)


def _long_fit(learning, long_steps):
    prior = learning.beta_prior(jnp.float64)

    def fit(counts, start):
        p, info = em.fit_info_traced(
            counts, start, prior, long_steps, jnp.asarray(1e-12), "plain", learning.pi_update, learning.labels
        )
        near = em.em_step(counts, p, prior, learning.pi_update, learning.labels)
        nearer = em.em_step(counts, near, prior, learning.pi_update, learning.labels)
        d1 = jnp.maximum(jnp.max(jnp.abs(near.theta - p.theta)), jnp.abs(near.pi - p.pi))
        d2 = jnp.maximum(jnp.max(jnp.abs(nearer.theta - near.theta)), jnp.abs(nearer.pi - near.pi))
        return p, info, _objective(counts, p, prior), d2 / jnp.maximum(d1, 1e-300)

    return jax.jit(jax.vmap(fit))


def _random_starts(key, n):
    k1, k2, k3 = jax.random.split(key, 3)
    low = jax.random.uniform(k1, (n, 2), minval=0.01, maxval=0.5)
    high = jax.random.uniform(k2, (n, 2), minval=0.5, maxval=0.99)
    pi = jax.random.uniform(k3, (n,), minval=0.02, maxval=0.6)
    return model.Params(jnp.stack([low, high], 1), pi)


def diagnose(cfg: abstract.StudyConfig, restarts: int, long_steps: int) -> dict:
    rows, labels = _study_states(cfg)
    fit = _long_fit(cfg.learning, long_steps)
    g = jax.vmap(model.same_object)(jnp.asarray(labels))
    err = jax.jit(jax.vmap(lambda c, p, gg: model.average_edge_error(model.edge_posterior_traced(c, p), gg)))

    def split_one(c, p, gg):
        """(error on edges with data, error on edges without, share of edges without)."""
        q = model.edge_posterior_traced(c, p)
        upper = model.upper_triangle(c.shape[0])
        seen = upper & ((c[..., 1] + c[..., 3]) > 0)
        unseen = upper & ~seen
        e = jnp.abs(gg - q)
        return (
            jnp.sum(jnp.where(seen, e, 0)) / jnp.maximum(seen.sum(), 1),
            jnp.sum(jnp.where(unseen, e, 0)) / jnp.maximum(unseen.sum(), 1),
            unseen.sum() / upper.sum(),
        )

    split = jax.jit(jax.vmap(split_one))

    def oracle(c, p, gg):
        """The complete-data parameters (the M-step with q = the true labels), their error, and their
        error on the edges with data."""
        best = em.m_step(c, gg.astype(c.dtype), p, None, "all", "none")
        return (
            best,
            model.average_edge_error(model.edge_posterior_traced(c, best), gg),
            split_one(c, best, gg)[0],
        )

    oracle = jax.jit(jax.vmap(oracle))

    def medians(p):
        flat = np.concatenate([np.asarray(p.theta).reshape(-1, 4), np.asarray(p.pi).reshape(-1, 1)], 1)
        return np.median(flat, 0).round(4).tolist()

    out = {}
    for policy, per_action in rows.items():
        capped, distance, rate, trapped, err_fixed, err_best = [], [], [], [], [], []
        errors, parts, pis = [], [], []
        err_oracle, err_oracle_seen, params_median, oracle_median = [], [], [], []
        for t, (counts, params, start, info) in enumerate(per_action):
            c64 = jnp.asarray(counts, jnp.float64)
            s64 = jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float64), start)
            p, finfo, obj, r = fit(c64, s64)
            d = np.maximum(
                np.abs(np.asarray(p.theta) - np.asarray(params.theta)).max((1, 2)),
                np.abs(np.asarray(p.pi) - np.asarray(params.pi)),
            )
            cap = ~np.asarray(info.converged)
            capped.append(cap)
            distance.append(d[cap])
            rate.append(np.asarray(r)[np.asarray(finfo.converged)])
            best = np.full(cfg.trials, -np.inf)
            best_err = np.zeros(cfg.trials)
            for k in jax.random.split(jax.random.PRNGKey(1000 + t), restarts):
                starts = _random_starts(k, cfg.trials)
                pr, _, objr, _ = fit(c64, starts)
                er = np.asarray(err(c64, pr, g))
                objr = np.asarray(objr)
                better = objr > best
                best = np.where(better, objr, best)
                best_err = np.where(better, er, best_err)
            trapped.append(np.asarray(obj) < best - TRAPPED_NATS)
            err_fixed.append(np.asarray(err(c64, p, g)))
            err_best.append(best_err)
            errors.append(np.asarray(err(jnp.asarray(counts), params, g)))
            parts.append([np.asarray(x).mean() for x in split(jnp.asarray(counts), params, g)])
            pis.append(float(np.asarray(params.pi).mean()))
            best_params, e_oracle, e_oracle_seen = oracle(jnp.asarray(counts), params, g)
            err_oracle.append(float(np.asarray(e_oracle).mean()))
            err_oracle_seen.append(float(np.asarray(e_oracle_seen).mean()))
            params_median.append(medians(params))
            oracle_median.append(medians(best_params))
        capped, trapped = np.stack(capped, 1), np.stack(trapped, 1)
        distance, rate = np.concatenate(distance), np.concatenate(rate)
        errors = np.stack(errors, 1)
        rises = np.diff(errors, axis=1)
        jump_at = [
            (i, int(np.argmax(rises[i])) + 1) for i in range(cfg.trials) if rises[i].max() > report.JUMP
        ]
        jumps = []
        for i, a in jump_at:
            before, after = per_action[a - 1][1], per_action[a][1]
            jumps.append(
                {
                    "trial": i,
                    "action": a + 1,
                    "rise": float(rises[i, a - 1]),
                    "pi": [float(before.pi[i]), float(after.pi[i])],
                    "theta": [
                        np.asarray(before.theta[i]).round(3).tolist(),
                        np.asarray(after.theta[i]).round(3).tolist(),
                    ],
                }
            )
        q = lambda x, f: float(np.quantile(x, f)) if x.size else None  # noqa: E731
        out[policy] = {
            "refits": int(capped.size),
            "capped": float(capped.mean()),
            "distance_capped_median": q(distance, 0.5),
            "distance_capped_p95": q(distance, 0.95),
            "rate_median": q(rate, 0.5),
            "rate_p90": q(rate, 0.9),
            "trapped": float(trapped.mean()),
            "trapped_by_action": trapped.mean(0).round(3).tolist(),
            "error_fixed_point_by_action": np.mean(err_fixed, axis=1).round(4).tolist(),
            "error_best_restart_by_action": np.mean(err_best, axis=1).round(4).tolist(),
            "error_study_by_action": errors.mean(0).round(4).tolist(),
            "error_observed_by_action": [round(float(p[0]), 4) for p in parts],
            "error_unobserved_by_action": [round(float(p[1]), 4) for p in parts],
            "unobserved_share_by_action": [round(float(p[2]), 4) for p in parts],
            "pi_by_action": [round(x, 4) for x in pis],
            "params_median_by_action": params_median,  # theta00, theta01, theta10, theta11, pi
            "error_oracle_by_action": [round(x, 4) for x in err_oracle],
            "error_oracle_observed_by_action": [round(x, 4) for x in err_oracle_seen],
            "oracle_params_median_by_action": oracle_median,
            "jump_trials": len(jumps),
            "jumps": jumps[:10],
        }
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--trials", type=int, default=20)
    parser.add_argument("--actions", type=int, default=30)
    parser.add_argument("--objects", type=int, default=8)
    parser.add_argument("--segments", type=int, default=60)
    parser.add_argument("--flip", type=float, default=0.1)
    parser.add_argument("--restarts", type=int, default=8, help="random starts per refit")
    parser.add_argument("--long", type=int, default=20_000, help="EM steps of a refit run to convergence")
    parser.add_argument("--out", type=Path, default=None)
    options.add_learning(parser)
    args = parser.parse_args(argv)
    learning = options.learning_of(args)
    result = {"learning": learning.as_dict(), "seeds": {}}
    for seed in args.seeds:
        t0 = time.perf_counter()
        cfg = abstract.StudyConfig(
            trials=args.trials, actions=args.actions, objects=args.objects, segments=args.segments,
            flip=args.flip, seed=seed, warmup=args.warmup, learning=learning,
        )  # fmt: skip
        result["seeds"][seed] = diagnose(cfg, args.restarts, args.long)
        print(f"seed {seed}: {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    text = json.dumps(result, indent=1)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
