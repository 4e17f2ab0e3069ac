"""Lloyd steps of tracking: the nearest centre as today's fused walk over the centres
(``segment.lloyd``) against the two forms before it, the (P, F) x (F, K) product with an
``argmin`` (the morning of 2026-12-24) and the (P, K, F) difference (before), on a study-sized
batch (docs/perception.md, "Speed").

    python benchmarks/bench_lloyd.py [--scenes 200] [--points 4096] [--segments 30] [--iterations 10]

Prints the median time of each form after compilation, each one's ratio to today's (measured in
the same run), and how often each agrees with today's labels (they differ only where two centres
are equally near to rounding).
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

from miil_jax.perception import segment


def _assign_difference(features, valid, centers, active):
    """The form before 2026-12-24: |x - c|^2 from a (P, K, F) difference."""
    d2 = jnp.sum((features[:, None, :] - centers[None, :, :]) ** 2, -1)
    d2 = jnp.where(active[None, :], d2, jnp.inf)
    labels = jnp.argmin(d2, axis=1).astype(jnp.int32)
    return jnp.where(valid, labels, centers.shape[0])


def _assign_product(features, valid, centers, active):
    """The form of the morning of 2026-12-24: |x|^2 - 2 x.c + |c|^2 as one product, then argmin."""
    d2 = jnp.sum(features**2, -1)[:, None] - 2.0 * (features @ centers.T) + jnp.sum(centers**2, -1)[None, :]
    d2 = jnp.where(active[None, :], d2, jnp.inf)
    labels = jnp.argmin(d2, axis=1).astype(jnp.int32)
    return jnp.where(valid, labels, centers.shape[0])


def _lloyd(assign, features, valid, centers, active, iterations):
    k = centers.shape[0]

    def body(_, centers):
        labels = assign(features, valid, centers, active)
        sums = jax.ops.segment_sum(features, labels, k + 1)[:k]
        counts = jax.ops.segment_sum(jnp.ones_like(labels, features.dtype), labels, k + 1)[:k]
        return jnp.where(counts[:, None] > 0, sums / jnp.maximum(counts, 1.0)[:, None], centers)

    centers = jax.lax.fori_loop(0, iterations, body, centers)
    return centers, assign(features, valid, centers, active)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenes", type=int, default=200, help="scenes batched with vmap")
    parser.add_argument("--points", type=int, default=4096, help="points a scene")
    parser.add_argument("--segments", type=int, default=30, help="K")
    parser.add_argument("--iterations", type=int, default=10, help="Lloyd steps")
    parser.add_argument("--repeats", type=int, default=5, help="timed repeats")
    args = parser.parse_args(argv)
    if min(args.scenes, args.points, args.segments, args.iterations, args.repeats) < 1:
        parser.error("every size must be at least 1")
    if args.segments > args.points:
        parser.error("--segments must not exceed --points")
    rng = np.random.default_rng(0)
    feats = jnp.asarray(rng.normal(size=(args.scenes, args.points, 6)) * 10, jnp.float32)
    valid = jnp.asarray(rng.random((args.scenes, args.points)) < 0.8)
    centers = feats[:, : args.segments] + 0.1
    active = jnp.ones((args.scenes, args.segments), bool)
    forms = {
        "difference (before)": lambda f, v, c, a: _lloyd(_assign_difference, f, v, c, a, args.iterations),
        "product (morning)": lambda f, v, c, a: _lloyd(_assign_product, f, v, c, a, args.iterations),
        "fused walk (today)": lambda f, v, c, a: segment.lloyd(f, v, c, a, iterations=args.iterations),
    }
    times, labels = {}, {}
    for name, form in forms.items():
        run = jax.jit(jax.vmap(form))
        labels[name] = jax.block_until_ready(run(feats, valid, centers, active))[1]
        spent = []
        for _ in range(args.repeats):
            t = time.perf_counter()
            jax.block_until_ready(run(feats, valid, centers, active))
            spent.append(time.perf_counter() - t)
        times[name] = float(np.median(spent))
        print(f"{name:20s} {1e3 * times[name]:8.1f} ms")
    today = "fused walk (today)"
    for name in list(forms)[:-1]:
        agree = float(jnp.mean(labels[name] == labels[today]))
        print(
            f"today / {name}: {times[today] / times[name]:.2f}; labels equal on {100 * agree:.3f} % of points"
        )


if __name__ == "__main__":
    main()
