"""Benchmark of ``miil sweep``: where a sweep's time goes (setup, compile, run, statistics, DB writes).

    python benchmarks/bench_sweep.py                          # CPU: 24 cells of the default study
    python benchmarks/bench_sweep.py --target gpu-k60         # 100 cells x 100 trials, K = 60, 30 actions
    python benchmarks/bench_sweep.py --target gpu-k1024       # 1 cell of 100 trials, K = 1024, 500 actions
    python benchmarks/bench_sweep.py --ray auto               # the same, batches as Ray tasks

``cpu24`` is the default abstract study (100 paired trials, 30 actions, 8 objects, K = 60) over
flip (3 values) x stuck fraction (4) x ML/MAP (2): two shapes, so two compilations. ``gpu-k60`` is
10,000 paired trials at K = 60 (flip 5 x stuck 4 x seed 5 cells of 100 trials), ``gpu-k1024`` 100
paired trials at K = 1024 with 500 actions (128 objects). Runs the real ``miil sweep`` in this
process, then reads the time split from the DB's ``batches`` table; writes JSON (``--json``).
The split sums over batches: with Ray the batches run side by side, so it can exceed the wall time.
"""

from __future__ import annotations

import argparse
import json
import platform
import tempfile
import time
from pathlib import Path

import duckdb
import jax

from studies import cli

TARGETS = {
    "cpu24": """study = "abstract"
[base]
trials = 100
actions = 30
[axes]
prior = ["ml", "directional"]
flip = [0.05, 0.1, 0.2]
stuck = [0.0, 0.1, 0.2, 0.3]
""",
    "gpu-k60": """study = "abstract"
[base]
trials = 100
actions = 30
segments = 60
[axes]
flip = [0.05, 0.1, 0.15, 0.2, 0.25]
stuck = [0.0, 0.1, 0.2, 0.3]
seed = [0, 1, 2, 3, 4]
""",
    "gpu-k1024": """study = "abstract"
[base]
trials = 100
actions = 500
segments = 1024
objects = 128
""",
}


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--target", choices=sorted(TARGETS), default="cpu24")
    parser.add_argument("--ray", default=None, help="pass --ray to miil sweep (auto or an address)")
    parser.add_argument("--keep", default=None, help="folder to keep the sweep in (default: a temporary one)")
    parser.add_argument(
        "--json", default=None, help="write the results here (default benchmarks/results/...)"
    )
    args = parser.parse_args(argv)

    with tempfile.TemporaryDirectory() as tmp:
        work = Path(args.keep or tmp)
        work.mkdir(parents=True, exist_ok=True)
        config = work / f"{args.target}.toml"
        config.write_text(TARGETS[args.target])
        out = work / "sweep"
        command = ["sweep", str(config), "--out", str(out), "--no-figures"]
        command += ["--ray", args.ray] if args.ray else []
        start = time.perf_counter()
        code = cli.main(command)
        wall = time.perf_counter() - start
        if code != 0:
            raise SystemExit(code)
        con = duckdb.connect(str(out / "sweep.duckdb"), read_only=True)
        try:
            split = con.execute(
                """SELECT sum(setup_seconds), sum(compile_seconds), sum(run_seconds),
                sum(statistics_seconds), sum(write_seconds), count(*), sum(cells), sum(padded_cells)
                FROM batches"""
            ).fetchone()
            trials = con.execute("SELECT sum(trials_per_cell * cells) FROM batches").fetchone()[0]
            rows = con.execute("SELECT count(*) FROM trials").fetchone()[0]
            shapes = con.execute("SELECT DISTINCT shape_key FROM batches ORDER BY 1").fetchall()
        finally:
            con.close()
    names = ("setup", "compile", "run", "statistics", "write")
    result = {
        "target": args.target,
        "ray": args.ray,
        "device": str(jax.devices()[0].device_kind),
        "devices": jax.device_count(),
        "platform": platform.platform(),
        "jax": jax.__version__,
        "wall_seconds": wall,
        "seconds": dict(zip(names, split[:5], strict=True)),
        "other_seconds": wall - sum(split[:5]),
        "batches": split[5],
        "cells": split[6],
        "padded_cells": split[7],
        "paired_trials": trials,
        "trial_rows": rows,
        "shapes": [s for (s,) in shapes],
        "config": TARGETS[args.target],
    }
    print(
        f"{args.target}: {result['cells']} cells, {trials} paired trials, {split[5]} batches, "
        f"{wall:.1f} s wall"
    )
    for name in names:
        value = result["seconds"][name]
        print(f"  {name:<10} {value:8.2f} s  {100 * value / wall:5.1f} %")
    print(f"  {'other':<10} {result['other_seconds']:8.2f} s  (imports, config checks, DB open, ...)")
    path = Path(args.json or Path(__file__).parent / "results" / f"sweep-{args.target}.json")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {path}")
    return result


if __name__ == "__main__":
    main()
