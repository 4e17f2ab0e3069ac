"""Benchmark of the core engine: closed-form gain vs the sampled baseline, large K, the study.

    python benchmarks/bench_core.py                      # CPU: K = 60 gain vs MC, default study
    python benchmarks/bench_core.py --sizes 1024 4096    # GPU: large K, achieved FLOP/s
    python benchmarks/bench_core.py --skip-study --out results/bench-core.json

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

from miil_jax import infogain, model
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
    out = {"K": K}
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
    parser.add_argument("--skip-study", action="store_true", help="do not time the default study")
    parser.add_argument("--out", help="also write the JSON here")
    args = parser.parse_args(argv)

    device = jax.devices()[0]
    result = {
        "device": f"{device.platform}:{device.device_kind}",
        "jax": jax.__version__,
        "machine": platform.machine(),
        "cpu_count": __import__("os").cpu_count(),
    }
    result["small"] = bench_small(args.K, args.samples, args.repeats)
    print(json.dumps(result["small"]), flush=True)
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
