"""Benchmark: one observation of P points to K tracked segments, after compile.

Per observation: merge/crop, table removal (RANSAC fit, or a known height with
``--table known``), voxel-grid downsampling to ``--max-points`` rows, k-means from the
previous centres (``track``) and movement detection. ``--batch B`` runs B scenes at once
with ``jax.vmap`` (for a GPU). Prints one JSON object; times are medians over
``--repeats`` runs, each ended with ``block_until_ready``.

Example::

    python benchmarks/bench_perception.py                 # CPU, one scene
    python benchmarks/bench_perception.py --batch 100     # GPU, 100 scenes batched
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import jax
import jax.numpy as jnp
import numpy as np

import miil_jax.perception as perception
from miil_jax.perception.synthetic import DEFAULT_BOXES, tabletop_scene

LOWER = np.array([0.2, -0.45, -0.05], np.float32)
UPPER = np.array([0.9, 0.45, 0.40], np.float32)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--points", type=int, default=100_000, help="points per observation (P)")
    parser.add_argument("--segments", type=int, default=30, help="segments (K)")
    parser.add_argument("--max-points", type=int, default=4096, help="rows after voxel downsampling")
    parser.add_argument("--voxel", type=float, default=0.01, help="voxel edge, metres")
    parser.add_argument(
        "--iterations",
        type=int,
        default=perception.DEFAULT_TRACK_ITERATIONS,
        help="Lloyd iterations when tracking",
    )
    parser.add_argument(
        "--table", choices=("fit", "known"), default="fit", help="RANSAC plane or known height"
    )
    parser.add_argument("--batch", type=int, default=1, help="scenes per call (vmap); 1 = unbatched")
    parser.add_argument("--repeats", type=int, default=20, help="timed repeats (median reported)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)

    rng = np.random.default_rng(args.seed)
    moved_boxes = DEFAULT_BOXES.copy()
    moved_boxes[0, 1] += 0.04  # the first box is pushed 4 cm between the observations
    scenes = [tabletop_scene(rng, args.points) for _ in range(args.batch)]
    after = [tabletop_scene(rng, args.points, moved_boxes) for _ in range(args.batch)]
    points = jnp.asarray(np.stack([s[0] for s in after]))
    colors = jnp.asarray(np.stack([s[1] for s in after]))
    known = args.table == "known"
    options = dict(
        lower=LOWER, upper=UPPER, voxel_size=args.voxel, max_points=args.max_points,
        table_height=0.0 if known else None,
    )  # fmt: skip

    def observe(p, c, key):
        return perception.prepare_scene(p, c, key=None if known else key, **options)

    def first(p, c, key):
        obs = observe(p, c, key)
        seg = perception.oversegment(
            obs.cloud.points, obs.cloud.colors, args.segments, key, valid=obs.cloud.valid
        )
        return seg

    def step(p, c, previous, key):
        obs = observe(p, c, key)
        cloud = obs.cloud
        current = perception.track(cloud.points, cloud.colors, previous, valid=cloud.valid,
                                   iterations=args.iterations)  # fmt: skip
        return current, perception.movement(previous, current)

    keys = jax.random.split(jax.random.key(args.seed), args.batch)
    p0 = jnp.asarray(np.stack([s[0] for s in scenes]))
    c0 = jnp.asarray(np.stack([s[1] for s in scenes]))
    if args.batch == 1:
        first_fn, step_fn = jax.jit(first), jax.jit(step)
        p0, c0, points, colors, keys = p0[0], c0[0], points[0], colors[0], keys[0]
    else:
        first_fn, step_fn = jax.jit(jax.vmap(first)), jax.jit(jax.vmap(step))
    previous = jax.block_until_ready(first_fn(p0, c0, keys))

    start = time.perf_counter()
    out = jax.block_until_ready(step_fn(points, colors, previous, keys))
    compile_s = time.perf_counter() - start
    times = []
    for _ in range(args.repeats):
        start = time.perf_counter()
        out = jax.block_until_ready(step_fn(points, colors, previous, keys))
        times.append(time.perf_counter() - start)
    median = float(np.median(times))
    current, motion = out
    moved = np.asarray(motion.moved).reshape(args.batch, -1)
    result = {
        "device": str(jax.devices()[0].device_kind),
        "platform": jax.default_backend(),
        "cpu_count": os.cpu_count(),
        "machine": platform.processor() or platform.machine(),
        "jax": jax.__version__,
        "points": args.points,
        "segments": args.segments,
        "max_points": args.max_points,
        "table": args.table,
        "batch": args.batch,
        "repeats": args.repeats,
        "compile_plus_first_s": round(compile_s, 3),
        "median_ms_per_call": round(median * 1e3, 3),
        "median_ms_per_scene": round(median * 1e3 / args.batch, 3),
        "min_ms_per_call": round(float(np.min(times)) * 1e3, 3),
        "moved_segments_mean": float(moved.sum(1).mean()),
        "reliable_segments_mean": float(np.asarray(motion.reliable).reshape(args.batch, -1).sum(1).mean()),
    }
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
