"""Benchmark of exact inference over set partitions (miil_jax.exact).

Default (CPU): exact gain of all k candidates at k = 8 (target < 1 s on a 2-core CPU),
plus marginals at k = 10.
``--gpu``: exact marginals at k = 12 and exact gain of all candidates at k = 10 (target
< 10 s each on one H100/H200), with a breakdown: enumeration on the host, host-to-device
copy of the labels, compilation, the steady-state run, and inside the gain the share of
its posterior/MAP pre-pass; the gain's matrix-product rate is reported in TFLOP/s.

    python benchmarks/bench_exact.py                   # CPU sizes
    python benchmarks/bench_exact.py --gpu --out bench_gpu.json

Prints one JSON object and writes it to ``--out`` if given.
"""

from __future__ import annotations

import argparse
import json
import platform
import time

import jax
import jax.numpy as jnp
import numpy as np


def _counts(k, actions, seed):
    from miil_jax import model

    rng = np.random.default_rng(seed)
    labels = rng.integers(0, max(2, k // 2), k)
    counts = model.empty_counts(k)
    for _ in range(actions):
        v = int(rng.integers(k))
        moved = (labels == labels[v]) ^ (rng.random(k) < 0.1)
        counts = model.update_counts(counts, v, jnp.asarray(moved))
    return counts


def _timed(fn, repeats):
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t)
    return min(times), float(np.median(times))


def bench(kind, k, repeats, chunk_size, actions, seed):
    from miil_jax import exact, model

    params = model.Params(jnp.asarray([[0.1, 0.3], [0.9, 0.7]]), jnp.asarray(0.3))
    counts = _counts(k, actions, seed)
    out = {"kind": kind, "k": k, "partitions": exact.bell_number(k)}
    exact.clear_caches()
    t = time.perf_counter()
    exact.set_partitions(k)
    out["enumerate_host_s"] = time.perf_counter() - t
    chunk = int(chunk_size or (exact.marginal_chunk(k) if kind == "marginals" else exact.gain_chunk(k)))
    out["chunk_size"] = chunk
    t = time.perf_counter()
    jax.block_until_ready(exact.partition_chunks(k, chunk))
    out["labels_to_device_s"] = time.perf_counter() - t
    fn = {"marginals": exact.edge_marginals, "gain": exact.expected_info_gain}[kind]

    def call():
        return fn(counts, params, chunk_size=chunk)

    t = time.perf_counter()
    jax.block_until_ready(call())
    out["first_call_s"] = time.perf_counter() - t
    out["run_min_s"], out["run_median_s"] = _timed(call, repeats)
    out["compile_approx_s"] = max(0.0, out["first_call_s"] - out["run_median_s"])
    out["cold_total_s"] = out["enumerate_host_s"] + out["labels_to_device_s"] + out["first_call_s"]
    e = k * (k - 1) // 2
    if kind == "gain":
        # The gain pass starts with a posterior/MAP pass over the same chunks; time it alone.
        chunks, valid = exact.partition_chunks(k, chunk)
        p = model.as_params(params)
        alpha = jnp.asarray(1.0)
        summary_jit = jax.jit(exact.posterior_summary_traced, static_argnames=("prior",))

        def pre():
            return summary_jit(chunks, valid, counts, p, alpha, "edge")

        jax.block_until_ready(pre())
        out["prepass_median_s"] = _timed(pre, repeats)[1]
        flops = 2.0 * out["partitions"] * (2 * e) * (2 * k * 2 ** (k - 1))
        out["outcome_matmul_gflop"] = flops / 1e9
        out["outcome_matmul_tflops_per_s"] = flops / out["run_median_s"] / 1e12
        out["elementwise_exp_count"] = 2 * out["partitions"] * k * 2 ** (k - 1)
    else:
        out["edge_matmul_gflop"] = 2.0 * out["partitions"] * 2 * e * (e + 1) / 1e9
    return out


def main(argv=None):
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--gpu", action="store_true", help="GPU sizes: marginals at k=12, gain at k=10")
    parser.add_argument("--gain-k", type=int, default=None, help="k of the gain benchmark (8 CPU, 10 GPU)")
    parser.add_argument(
        "--marginals-k", type=int, default=None, help="k of the marginals benchmark (10 / 12)"
    )
    parser.add_argument("--repeats", type=int, default=5, help="timed repeats after the first call")
    parser.add_argument("--gain-chunk", type=int, default=None, help="partitions per chunk of the gain pass")
    parser.add_argument("--marginals-chunk", type=int, default=None, help="partitions per chunk, marginals")
    parser.add_argument("--actions", type=int, default=20, help="random noisy pushes behind the counts")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=None, help="write the JSON here too")
    args = parser.parse_args(argv)
    gain_k = args.gain_k or (10 if args.gpu else 8)
    marg_k = args.marginals_k or (12 if args.gpu else 10)
    result = {
        "device": str(jax.devices()[0]),
        "backend": jax.default_backend(),
        "jax": jax.__version__,
        "host": platform.processor() or platform.machine(),
        "runs": [
            bench("gain", gain_k, args.repeats, args.gain_chunk, args.actions, args.seed),
            bench("marginals", marg_k, args.repeats, args.marginals_chunk, args.actions, args.seed),
        ],
    }
    text = json.dumps(result, indent=2)
    print(text)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text + "\n")
    return result


if __name__ == "__main__":
    main()
