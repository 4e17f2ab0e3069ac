"""Benchmark of the core engine: closed-form gain vs the sampled baseline, the planner step and the
gain before and after issue 24, large K, the study.

    python benchmarks/bench_core.py                      # CPU: K = 60 gain vs MC, the planner step,
                                                         # the gain at K = 1024, default study
    python benchmarks/bench_core.py --sizes 1024 4096    # GPU: large K, achieved FLOP/s
    python benchmarks/bench_core.py --skip-study --out results/bench-core.json
    python benchmarks/bench_core.py --quick              # tiny sizes: checks that it runs, times nothing

The planner step (``--step-K`` segments, ``--step-trials`` trials batched under ``vmap``): the
refit after a push and the choice of the next one (count update, ``em.fit``, the gain of every
candidate, the arg-max) on the states of a short informed study, once per action, in three
versions: ``baseline`` (plain EM and the reference gain: the code before issue 24), ``fused_gain``
(plain EM and the fused gain: today's default) and ``squarem`` (SQUAREM and the fused gain).
The gain alone at ``--gain-sizes`` segments: the reference and the fused form. Ratios are new over
baseline (below 1 is faster).

Times are medians over repeats after compilation, each call ended by
``block_until_ready``. Ratios compare timings from the same run on the same machine.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from miil_jax import infogain, model, planner
from miil_jax.model import Params

# Dense peak FLOP/s from NVIDIA's H100 SXM5 / H200 datasheets (same compute on both).
PEAK_FLOPS = {"fp32 (precision=highest)": 67e12, "tf32 (precision=default)": 494.7e12}


def timed(fn, *args, repeats: int):
    jax.block_until_ready(fn(*args))  # compile
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - start)
    return float(np.median(times))


def scene_counts(K: int, seed: int = 0, actions: int = 20):
    """Counts after ``actions`` random pushes in an abstract scene of K // 8 objects."""
    from sims import abstract

    key = jax.random.PRNGKey(seed)
    labels = abstract.sample_scene(key, max(2, K // 8), K)
    counts = model.empty_counts(K)
    update = jax.jit(model.update_counts_traced)
    for t in range(actions):
        k1, k2 = jax.random.split(jax.random.fold_in(key, t))
        v = jax.random.randint(k1, (), 0, K)
        counts = update(counts, v, abstract.simulate_push(k2, labels, v, 0.1))
    params = Params(jnp.array([[0.1, 0.1], [0.85, 0.7]]), jnp.asarray(1.0 / max(2, K // 8)))
    return counts, params


def bench_small(K: int, samples: int, repeats: int) -> dict:
    counts, params = scene_counts(K)
    exact = jax.jit(infogain.expected_info_gain_traced, static_argnums=2)
    t_exact = timed(exact, counts, params, "highest", repeats=repeats)
    mc = jax.jit(infogain.expected_info_gain_mc_traced, static_argnums=3)
    t_mc = timed(mc, counts, params, jax.random.PRNGKey(0), samples, repeats=3)
    return {
        "K": K,
        "exact_seconds": t_exact,
        "mc_seconds": t_mc,
        "mc_samples_per_candidate": samples,
        "speedup_exact_over_mc": t_mc / t_exact,
    }


def bench_large(K: int, repeats: int) -> dict:
    counts, params = scene_counts(K, actions=10)
    out = {"K": K, "gain": "infogain.expected_info_gain_traced (the fused form)"}
    for precision in ("highest", "default"):
        gain = jax.jit(infogain.expected_info_gain_traced, static_argnums=2)
        t = timed(gain, counts, params, precision, repeats=repeats)
        r, _, _, a, b = jax.jit(infogain.info_gain_terms)(counts, params)
        rhs = jnp.concatenate([a, b], axis=1)
        matmul = jax.jit(lambda x, y, p=precision: jnp.matmul(x, y, precision=p))
        t_mm = timed(matmul, r, rhs, repeats=repeats)
        flops = 2.0 * K * K * (2 * K)
        out[precision] = {
            "gain_seconds": t,
            "matmul_seconds": t_mm,
            "matmul_flops": flops,
            "matmul_flop_per_s": flops / t_mm,
            "matmul_share_of_gain_time": t_mm / t,
        }
        ref = np.asarray(
            jax.jit(infogain.expected_info_gain_traced, static_argnums=2)(counts, params, "highest")
        )
        got = np.asarray(gain(counts, params, precision))
        out[precision]["max_relative_difference_to_highest"] = float(np.max(np.abs(got - ref) / np.abs(ref)))
    return out


# The planner step's versions: (em.fit_info_traced implementation, gain function). "before" is the
# code before issue 36 (the dense refit, plainly batched, and the fused gain), the same-run baseline.
STEP_VERSIONS = {
    "before": ("dense", "expected_info_gain_traced"),
    "edges": ("edges", "expected_info_gain_traced"),
    "compact": ("compact", "expected_info_gain_traced"),
}


def study_states(K: int, trials: int, actions: int, seed: int = 0):
    """The states of a short informed study (abstract scenes of K // 8 objects, flips 0.1, the default
    planner and learning): per action the batched ``PlannerState`` before it and the push and outcome
    that followed.
    """
    from sims import abstract

    key_scenes, key_actions = jax.random.split(jax.random.PRNGKey(seed))
    objects = max(2, K // 8)
    labels = jax.vmap(lambda k: abstract.sample_scene(k, objects, K))(jax.random.split(key_scenes, trials))

    def act(state, labels, key):
        k_select, k_noise = jax.random.split(key)
        v = planner.select_traced(state, k_select, None)
        moved = abstract.simulate_push(k_noise, labels, v, 0.1)
        return planner.update_traced(state, v, moved), v, moved

    act = jax.jit(jax.vmap(act))
    state = jax.vmap(lambda _: planner.init(K))(jnp.arange(trials))
    out = []
    for t in range(actions):
        new, v, moved = act(state, labels, jax.random.split(jax.random.fold_in(key_actions, t), trials))
        out.append((state, v, moved))
        state = new
    return out


def _step_parts(implementation: str, gain: str):
    """The planner step (refit after a push, the gain of every candidate, the arg-max) and its two
    parts alone, each for one trial."""
    gain_fn = getattr(infogain, gain)

    def refit(state, pushed, moved):
        return planner.update_traced(state, pushed, moved, em_implementation=implementation)

    def score(state):
        return gain_fn(state.counts, state.params, "highest")

    def step(state, pushed, moved, key):
        state = refit(state, pushed, moved)
        return state, planner.choose(score(state), key)

    return step, refit, score


def _one(tree, b: int):
    return jax.tree_util.tree_map(lambda x: x[b], tree)


def bench_planner_step(
    K: int, trials: int, actions: int, repeats: int, single: int, timed_actions: int
) -> dict:
    """Seconds per trial of one planner step, averaged over the actions of a short study, per version:
    ``batched`` (``trials`` under ``vmap``, the study's way) and ``single`` (one trial, no ``vmap``,
    the live planner's way, over the first ``single`` trials); the refit and the gain timed alone
    beside the step give EM's share. EM steps per refit from the states' fits. At most
    ``timed_actions`` actions, evenly spaced, are timed (all of them for EM's steps); at K >= 1024 the
    ``edges`` version is left out (its time is the ``before`` version's order, minutes on a CPU)."""
    states = study_states(K, trials, actions)
    every = states
    picked = np.unique(np.linspace(0, actions - 1, min(actions, timed_actions)).round().astype(int))
    states = [states[i] for i in picked]
    keys = jax.random.split(jax.random.PRNGKey(1), trials)
    out = {
        "K": K,
        "trials": trials,
        "actions": actions,
        "timed_actions": picked.tolist(),
        "single_trials": single,
    }
    out["versions"] = {}
    for name, (implementation, gain) in STEP_VERSIONS.items():
        if K >= 1024 and name == "edges":
            continue
        step, refit, score = _step_parts(implementation, gain)
        row = {"em_implementation": implementation, "gain": f"infogain.{gain}"}
        batched = {
            "step": jax.jit(jax.vmap(step)),
            "refit": jax.jit(jax.vmap(refit)),
            "gain": jax.jit(jax.vmap(score)),
        }
        args = {
            "step": lambda s, v, o: (s, v, o, keys),
            "refit": lambda s, v, o: (s, v, o),
            "gain": lambda s, v, o: (s,),
        }
        for part, fn in batched.items():
            seconds = [timed(fn, *args[part](s, v, o), repeats=repeats) / trials for s, v, o in states]
            row[f"batched_{part}_seconds_per_trial"] = float(np.mean(seconds))
            if part == "step":
                row["batched_step_seconds_per_trial_by_action"] = [float(x) for x in seconds]
        one = {"step": jax.jit(step), "refit": jax.jit(refit), "gain": jax.jit(score)}
        for part, fn in one.items():
            seconds = []
            for b in range(single):
                for s, v, o in states:
                    s1, v1, o1 = _one(s, b), v[b], o[b]
                    a = {"step": (s1, v1, o1, keys[b]), "refit": (s1, v1, o1), "gain": (s1,)}[part]
                    seconds.append(timed(fn, *a, repeats=repeats))
            row[f"single_{part}_seconds"] = float(np.mean(seconds))
        for mode in ("batched", "single"):
            unit = "seconds_per_trial" if mode == "batched" else "seconds"
            row[f"{mode}_em_share_of_step"] = row[f"{mode}_refit_{unit}"] / row[f"{mode}_step_{unit}"]
            row[f"{mode}_em_over_gain"] = row[f"{mode}_refit_{unit}"] / row[f"{mode}_gain_{unit}"]
        fits = [jax.jit(jax.vmap(refit))(s, v, o).fit for s, v, o in every]
        row["em_steps_mean"] = float(np.mean([np.mean(f.em_steps) for f in fits]))
        row["em_steps_batch_max_mean"] = float(np.mean([np.max(f.em_steps) for f in fits]))
        row["em_converged_fraction"] = float(np.mean([np.mean(f.converged) for f in fits]))
        out["versions"][name] = row
    base = out["versions"]["before"]
    out["ratio_to_before"] = {
        n: {
            "batched_step": v["batched_step_seconds_per_trial"] / base["batched_step_seconds_per_trial"],
            "batched_refit": v["batched_refit_seconds_per_trial"] / base["batched_refit_seconds_per_trial"],
            "single_step": v["single_step_seconds"] / base["single_step_seconds"],
            "single_refit": v["single_refit_seconds"] / base["single_refit_seconds"],
        }
        for n, v in out["versions"].items()
    }
    return out


def _highest(gain):
    return lambda counts, params: gain(counts, params, "highest")


def bench_gain(K: int, repeats: int, trials: int = 1) -> dict:
    """The gain at K segments (precision highest): the reference form against the fused one, and the
    share of the matrix product ``R @ [A | B]`` in each; with ``trials`` > 1, batched by ``vmap`` and
    timed per trial."""
    counts, params = scene_counts(K, actions=10)
    r, _, _, a, b = jax.jit(infogain.info_gain_terms)(counts, params)
    rhs = jnp.concatenate([a, b], axis=1)
    spread = lambda x: jnp.broadcast_to(x, (trials, *x.shape))  # noqa: E731
    if trials > 1:
        counts, params, r, rhs = (
            spread(counts),
            jax.tree_util.tree_map(spread, params),
            spread(r),
            spread(rhs),
        )
    batch = (lambda f: jax.vmap(f)) if trials > 1 else (lambda f: f)
    matmul = jax.jit(batch(lambda x, y: jnp.matmul(x, y, precision="highest")))
    t_mm = timed(matmul, r, rhs, repeats=repeats) / trials
    out = {"K": K, "trials": trials, "matmul_seconds_per_trial": t_mm}
    values = {}
    for name in ("expected_info_gain_reference_traced", "expected_info_gain_traced"):
        gain = jax.jit(batch(_highest(getattr(infogain, name))))
        key = "reference" if "reference" in name else "fused"
        out[f"{key}_seconds_per_trial"] = timed(gain, counts, params, repeats=repeats) / trials
        out[f"{key}_matmul_share"] = t_mm / out[f"{key}_seconds_per_trial"]
        values[key] = np.asarray(gain(counts, params))
    out["ratio_fused_to_reference"] = out["fused_seconds_per_trial"] / out["reference_seconds_per_trial"]
    out["elementwise_costs_per_trial"] = elementwise_costs(counts, params, repeats, trials)
    ref = values["reference"]
    out["max_relative_difference"] = float(np.max(np.abs(values["fused"] - ref) / np.abs(ref)))
    return out


def elementwise_costs(counts, params, repeats: int, trials: int = 1) -> dict:
    """Seconds (per trial) of what any form of the gain does besides its product, on ``(K, K)``
    arrays of this size: ``floor``, a pass that reads the counts and writes the product's operands
    ``R`` ``(K, K)`` and ``[A | B]`` ``(K, 2K)`` with no other work (memory traffic alone), and one
    exponential, one ``log1p``, one ``log`` and one division per pair. The product's share of the
    gain is at most ``matmul / (matmul + floor + the elementwise work)`` whatever the form: the fused
    form does 5 exponentials, 5 ``log1p`` and 5 divisions per pair (docs/benchmarks.md)."""
    batch = (lambda f: jax.vmap(f)) if trials > 1 else (lambda f: f)

    def floor(counts, params):
        w, b = model.log_odds_weights(params)
        logit = counts @ w + b
        return logit * 0.5, jnp.concatenate([logit, logit * 2.0], axis=-1)

    w, b = model.log_odds_weights(jax.tree_util.tree_map(lambda x: x[0] if trials > 1 else x, params))
    x = jnp.abs((counts[0] if trials > 1 else counts) @ w + b) + 0.5  # a (K, K) array of the gain's size
    x = jnp.broadcast_to(x, (trials, *x.shape)) if trials > 1 else x
    ops = {
        "floor": (jax.jit(batch(floor)), (counts, params)),
        "exp": (jax.jit(jnp.exp), (-x,)),
        "log1p": (jax.jit(jnp.log1p), (x,)),
        "log": (jax.jit(jnp.log), (x,)),
        "division": (jax.jit(lambda y: 1 / (1 + y)), (x,)),
    }
    return {name: timed(fn, *args, repeats=repeats) / trials for name, (fn, args) in ops.items()}


def bench_study_compute(trials: int, actions: int, K: int = 60) -> dict:
    """The default study's computation (both policies, paired keys, ``trials`` x ``actions``, K
    segments, 8 objects, flips 0.1, the default learning), wall time including compilation, with the
    refit ``before`` issue 36 (``"dense"``) and today's (``"compact"``) in the same run: the study's
    step without ``sims.abstract``'s bookkeeping (errors, records), so that both refits run in one
    process."""
    from sims import abstract

    key_scenes, key_actions = jax.random.split(jax.random.PRNGKey(0))
    labels = jax.vmap(lambda k: abstract.sample_scene(k, 8, K))(jax.random.split(key_scenes, trials))
    out = {"trials": trials, "actions": actions, "K": K}
    for implementation in ("dense", "compact"):

        def act(states, labels, key, implementation=implementation):
            new = {}
            for policy in planner.POLICIES:
                k_select, k_noise = jax.random.split(key)
                v = planner.select_traced(states[policy], k_select, None, policy)
                moved = abstract.simulate_push(k_noise, labels, v, 0.1)
                new[policy] = planner.update_traced(
                    states[policy], v, moved, em_implementation=implementation
                )
            return new

        start = time.perf_counter()
        act = jax.jit(jax.vmap(act))
        state = jax.vmap(lambda _: planner.init(K))(jnp.arange(trials))
        states = {p: state for p in planner.POLICIES}
        for t in range(actions):
            states = act(states, labels, jax.random.split(jax.random.fold_in(key_actions, t), trials))
        jax.block_until_ready(states)
        out[f"{implementation}_seconds_including_compile"] = time.perf_counter() - start
    out["ratio_compact_to_dense"] = (
        out["compact_seconds_including_compile"] / out["dense_seconds_including_compile"]
    )
    return out


def bench_study(trials: int, actions: int) -> dict:
    from sims import abstract

    cfg = abstract.StudyConfig(trials=trials, actions=actions)
    start = time.perf_counter()
    abstract.run_study(cfg, progress=False)
    return {
        "trials": trials,
        "actions": actions,
        "objects": cfg.objects,
        "segments": cfg.segments,
        "seconds_including_compile": time.perf_counter() - start,
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    parser.add_argument("--K", type=int, default=60, help="segments for the exact-vs-MC comparison")
    parser.add_argument("--samples", type=int, default=1000, help="MC samples per candidate")
    parser.add_argument("--repeats", type=int, default=200, help="timed repeats of the closed form")
    parser.add_argument("--sizes", type=int, nargs="*", default=[], help="large K to time (GPU)")
    parser.add_argument(
        "--step-sizes", type=int, nargs="*", default=[60, 240, 1024], help="segments of the planner-step rows"
    )
    parser.add_argument(
        "--step-trials", type=int, nargs="*", default=[100, 20, 4], help="trials batched, per step size"
    )
    parser.add_argument(
        "--step-actions",
        type=int,
        nargs="*",
        default=[30, 15, 6],
        help="actions of the study its states are from",
    )
    parser.add_argument(
        "--step-single", type=int, nargs="*", default=[2, 1, 1], help="trials timed one by one, per step size"
    )
    parser.add_argument(
        "--step-timed", type=int, default=8, help="actions timed (evenly spaced) per step size"
    )
    parser.add_argument("--step-repeats", type=int, default=2, help="timed repeats of each planner step")
    parser.add_argument(
        "--gain-sizes",
        type=int,
        nargs="*",
        default=[60, 240, 1024],
        help="segments of the gain rows (single trial)",
    )
    parser.add_argument(
        "--gain-trials", type=int, default=100, help="trials of the batched gain row at the first size"
    )
    parser.add_argument("--skip-study", action="store_true", help="do not time the default study")
    parser.add_argument(
        "--quick", action="store_true", help="tiny sizes and repeats, no study: checks that it runs"
    )
    parser.add_argument("--out", help="also write the JSON here")
    args = parser.parse_args(argv)
    if args.quick:
        args.K, args.samples, args.repeats, args.skip_study = 8, 4, 2, True
        args.step_sizes, args.step_trials, args.step_actions, args.step_single = [12], [3], [3], [1]
        args.step_repeats, args.gain_sizes, args.gain_trials = 1, [16, 32], 3
        args.sizes = [min(k, 64) for k in args.sizes]
    per_size = (args.step_trials, args.step_actions, args.step_single)
    if any(len(x) != len(args.step_sizes) for x in per_size):
        parser.error("--step-trials, --step-actions and --step-single need one value per --step-sizes")

    device = jax.devices()[0]
    result = {
        "device": f"{device.platform}:{device.device_kind}",
        "jax": jax.__version__,
        "machine": platform.machine(),
        "cpu_count": __import__("os").cpu_count(),
    }
    if args.quick:
        result["quick"] = "tiny sizes: these numbers time nothing"
    result["small"] = bench_small(args.K, args.samples, args.repeats)
    print(json.dumps(result["small"]), flush=True)
    result["planner_step"] = []
    for K, trials, actions, single in zip(args.step_sizes, *per_size, strict=True):
        row = bench_planner_step(K, trials, actions, args.step_repeats, single, args.step_timed)
        result["planner_step"].append(row)
        print(json.dumps({k: v for k, v in row.items() if k != "versions"}), flush=True)
        for name, version in row["versions"].items():
            shown = {k: v for k, v in version.items() if not k.endswith("_by_action")}
            print(f"planner step K={K} {name}: {json.dumps(shown)}", flush=True)
    result["gain"] = []
    for i, K in enumerate(args.gain_sizes):
        for trials in (args.gain_trials, 1) if i == 0 else (1,):
            result["gain"].append(bench_gain(K, max(3, args.repeats // 20), trials))
            print(json.dumps(result["gain"][-1]), flush=True)
    result["large"] = []
    for K in args.sizes:
        result["large"].append(bench_large(K, max(5, args.repeats // 20)))
        print(json.dumps(result["large"][-1]), flush=True)
    if device.platform == "gpu" and args.sizes:
        result["reference_peak_flop_per_s"] = PEAK_FLOPS
    if not args.skip_study:
        result["study"] = bench_study(100, 30)
        print(json.dumps(result["study"]), flush=True)
        result["study_compute"] = bench_study_compute(100, 30)
        print(json.dumps(result["study_compute"]), flush=True)
    text = json.dumps(result, indent=2)
    print(text)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
