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
The gain alone at ``--gain-K`` segments: the reference and the fused form. Ratios are new over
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

from miil_jax import em, infogain, model, planner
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


# The planner step's versions: (em.fit method, gain function).
STEP_VERSIONS = {
    "baseline": ("plain", "expected_info_gain_reference_traced"),
    "fused_gain": ("plain", "expected_info_gain_traced"),
    "squarem": ("squarem", "expected_info_gain_traced"),
}


def study_states(K: int, trials: int, actions: int, seed: int = 0):
    """The states of a short informed study (abstract scenes of K // 8 objects, flips 0.1, the default
    planner): per action the batched ``PlannerState`` before it and the push and outcome that followed.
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


def _planner_step(em_method: str, gain: str):
    def step(state, pushed, moved, key):
        state = planner.update_traced(state, pushed, moved, em_method=em_method)
        score = getattr(infogain, gain)(state.counts, state.params, "highest")
        return state, planner.choose(score, key)

    return jax.jit(jax.vmap(step))


def bench_planner_step(K: int, trials: int, actions: int, repeats: int) -> dict:
    """Seconds per trial of one planner step, averaged over the actions of a short study, per version,
    with the EM iterations it took (the batch's loop runs for its slowest trial)."""
    states = study_states(K, trials, actions)
    keys = jax.random.split(jax.random.PRNGKey(1), trials)
    out = {"K": K, "trials": trials, "actions": actions, "versions": {}}
    for name, (em_method, gain) in STEP_VERSIONS.items():
        step = _planner_step(em_method, gain)
        seconds = [timed(step, s, v, o, keys, repeats=repeats) / trials for s, v, o in states]
        info = jax.jit(
            jax.vmap(
                lambda s, v, o, m=em_method: em.fit_info_traced(
                    model.update_counts_traced(s.counts, v, o), s.em_start, None, 100, 1e-6, m
                )[1]
            )
        )
        infos = [info(s, v, o) for s, v, o in states]
        out["versions"][name] = {
            "em_method": em_method,
            "gain": f"infogain.{gain}",
            "seconds_per_trial": float(np.mean(seconds)),
            "seconds_per_trial_by_action": [float(x) for x in seconds],
            "em_steps_mean": float(np.mean([np.mean(i.em_steps) for i in infos])),
            "em_steps_batch_max_mean": float(np.mean([np.max(i.em_steps) for i in infos])),
            "em_loop_iterations_batch_max_mean": float(np.mean([np.max(i.iterations) for i in infos])),
            "em_converged_fraction": float(np.mean([np.mean(i.converged) for i in infos])),
        }
    base = out["versions"]["baseline"]["seconds_per_trial"]
    out["ratio_to_baseline"] = {n: v["seconds_per_trial"] / base for n, v in out["versions"].items()}
    return out


def bench_gain(K: int, repeats: int) -> dict:
    """The gain at K segments (precision highest): the reference form against the fused one, and the
    share of the matrix product ``R @ [A | B]`` in each."""
    counts, params = scene_counts(K, actions=10)
    r, _, _, a, b = jax.jit(infogain.info_gain_terms)(counts, params)
    rhs = jnp.concatenate([a, b], axis=1)
    matmul = jax.jit(lambda x, y: jnp.matmul(x, y, precision="highest"))
    t_mm = timed(matmul, r, rhs, repeats=repeats)
    out = {"K": K, "matmul_seconds": t_mm}
    values = {}
    for name in ("expected_info_gain_reference_traced", "expected_info_gain_traced"):
        gain = jax.jit(getattr(infogain, name), static_argnums=2)
        key = "reference" if "reference" in name else "fused"
        out[f"{key}_seconds"] = timed(gain, counts, params, "highest", repeats=repeats)
        out[f"{key}_matmul_share"] = t_mm / out[f"{key}_seconds"]
        values[key] = np.asarray(gain(counts, params, "highest"))
    out["ratio_fused_to_reference"] = out["fused_seconds"] / out["reference_seconds"]
    ref = values["reference"]
    out["max_relative_difference"] = float(np.max(np.abs(values["fused"] - ref) / np.abs(ref)))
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
    parser.add_argument("--step-K", type=int, default=60, help="segments of the planner-step rows")
    parser.add_argument("--step-trials", type=int, default=100, help="trials batched in the planner step")
    parser.add_argument(
        "--step-actions", type=int, default=30, help="actions of the study its states are from"
    )
    parser.add_argument("--step-repeats", type=int, default=5, help="timed repeats of each planner step")
    parser.add_argument("--gain-K", type=int, default=1024, help="segments of the gain rows (0: none)")
    parser.add_argument("--skip-study", action="store_true", help="do not time the default study")
    parser.add_argument(
        "--quick", action="store_true", help="tiny sizes and repeats, no study: checks that it runs"
    )
    parser.add_argument("--out", help="also write the JSON here")
    args = parser.parse_args(argv)
    if args.quick:
        args.K, args.samples, args.repeats, args.skip_study = 8, 4, 2, True
        args.step_K, args.step_trials, args.step_actions, args.step_repeats, args.gain_K = 12, 3, 3, 1, 32
        args.sizes = [min(k, 64) for k in args.sizes]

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
    result["planner_step"] = bench_planner_step(
        args.step_K, args.step_trials, args.step_actions, args.step_repeats
    )
    print(json.dumps({k: v for k, v in result["planner_step"].items() if k != "versions"}), flush=True)
    for name, row in result["planner_step"]["versions"].items():
        shown = {k: v for k, v in row.items() if k != "seconds_per_trial_by_action"}
        print(f"planner step {name}: {json.dumps(shown)}", flush=True)
    if args.gain_K:
        result["gain"] = bench_gain(args.gain_K, max(3, args.repeats // 20))
        print(json.dumps(result["gain"]), flush=True)
    result["large"] = []
    for K in args.sizes:
        result["large"].append(bench_large(K, max(5, args.repeats // 20)))
        print(json.dumps(result["large"][-1]), flush=True)
    if device.platform == "gpu" and args.sizes:
        result["reference_peak_flop_per_s"] = PEAK_FLOPS
    if not args.skip_study:
        result["study"] = bench_study(100, 30)
        print(json.dumps(result["study"]), flush=True)
    text = json.dumps(result, indent=2)
    print(text)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
