"""Physics cells of ``miil sweep`` (``study = "physics"``, docs/sweeps.md, "Physics sweeps").

A cell is one ``miil study --sim physics``: its options are parsed by that command's parser and
checked by ``studies.physics_study.configs`` (and ``ttest_pair``), exactly as the study checks them, so
a cell's numbers are those of the study run alone with the command stored in ``cells.argv``.

Cells run one after another in the driver, grouped by what their compiled loop depends on
(engine, environment, loop configuration, trials, ``--batch``, workers), so that each group compiles
once: ``studies.physics_study.push_env`` keeps one environment per configuration and
``sims.physics.batch.run_batches`` one compiled loop per environment and loop configuration. With
``--ray`` each cell's trial pairs go out as chunks, one per task slot, through
``studies.physics_ray.run`` (the native engine only: the chunks are CPU processes).

Besides the abstract cell's rows (``cells``, ``curves``, ``tests``, ``trials``, ``batches``), a
physics cell writes, in the same transaction, ``push_outcomes`` (per policy: how the pushes turned
out, ``studies.results.physics_metrics.push_outcomes``) and ``physics`` (per cell: pairs dropped as
unstable, feasible pushes per action, movement detection against the simulator's truth, time).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import socket
import time
from collections.abc import Iterator
from datetime import UTC, datetime

import jax
import jax.numpy as jnp
import numpy as np

from sims.physics import batch, env
from studies import cluster, options, physics_ray, physics_study
from studies.results import outputs, physics_metrics
from studies.results.sweep_db import SweepError, cell_rows

__all__ = ["NOT_SETTABLE", "PhysicsCell", "cell_tables", "make_cell", "run_cell", "run_cells"]

# miil study --sim physics options a cell cannot set, and why (the rest it can).
NOT_SETTABLE = {
    "sim": 'the study is the configuration\'s study = "physics"',
    "out": "the sweep writes its DB to miil sweep --out",
    "overwrite": "use miil sweep --overwrite",
    "no_progress": "use miil sweep --no-progress",
    "resume": "use miil sweep --resume (it skips the committed cells)",
    "ray": "use miil sweep --ray (each cell's trial pairs as Ray chunks)",
    "ray_chunk": "miil sweep --ray gives every task slot one chunk of a cell",
    "frames": "a sweep writes no frames",
    "checkpoint_every": "a sweep resumes cell by cell (--resume), not inside a cell",
    "time_limit": "a cell runs all its actions (a limit would make its numbers depend on the machine)",
}


@dataclasses.dataclass(frozen=True, eq=False)
class PhysicsCell:
    """A parsed physics cell: its ``miil study`` options (``physics_study.PhysicsOptions``), the
    environment and loop configurations (``physics_study.configs``), the engine (``auto``
    resolved), the headline t-test's action counts (random, informed), and ``config``: everything
    its numbers depend on, as JSON (``cells.config``; compared on ``--resume`` and between cells:
    equal means the same study)."""

    options: physics_study.PhysicsOptions
    env: object
    loop: object
    engine: str
    ttest: tuple[int, int]
    config: dict

    @property
    def identity(self) -> str:
        """The cell's options as canonical JSON: two cells of the same identity compute the same study."""
        return json.dumps(self.config, sort_keys=True, separators=(",", ":"))

    def axis(self, name: str):
        """A cell's value of an option, as it took effect: the engine resolved, flip 0 unless
        ``movement = "truth"``, the t-test's (random, informed) counts."""
        if name == "engine":
            return self.engine
        if name == "flip":
            return float(self.loop.flip)
        if name == "ttest":
            return tuple(self.ttest)
        return getattr(self.options, name)

    @property
    def compile_key(self) -> tuple:
        """What the compiled loop depends on: cells of one key reuse it."""
        a = self.options
        return (self.engine, self.env, self.loop, a.trials, a.batch, a.workers)

    @property
    def shape_key(self) -> str:
        """The compiled shape the cell needs (trials, segments, actions, engine, push, movement, ...)."""
        a, defaults = self.options, env.EnvConfig()
        parts = [f"T{a.trials}", f"K{a.segments}", f"A{a.actions}", self.engine, a.push, a.movement]
        if a.movement == "truth":
            parts.append(f"flip{self.loop.flip:g}")
        parts += [f"O{a.objects}", f"{a.width}x{a.height}"]
        parts += ["sw"] * bool(a.success_weighted)
        if self.env.settle_time != defaults.settle_time:
            parts.append(f"settle{self.env.settle_time:g}")
        if self.env.retract_time != defaults.retract_time:
            parts.append(f"retract{self.env.retract_time:g}")
        if a.batch:
            parts.append(f"B{a.batch}")
        return "-".join(parts)


def settable(defaults: dict) -> list[str]:
    """The options of ``miil study --sim physics`` a cell can set."""
    return [name for name in defaults if name not in NOT_SETTABLE]


def make_cell(args: argparse.Namespace, ray: str | None = None) -> PhysicsCell:
    """A cell from its parsed arguments (frozen as ``miil study --sim physics`` freezes them,
    ``PhysicsOptions.from_args``), checked as that command checks them; ``ray``: the sweep's
    ``--ray`` (refuses the MJX engine and ``batch``). Raises ``ValueError``."""
    opts = physics_study.PhysicsOptions.from_args(args)
    env_cfg, loop_cfg = physics_study.configs(opts)
    ttest = physics_study.ttest_pair(opts.ttest, opts.actions)
    engine = options.engine_of(opts)
    if ray is not None:
        if engine != "mujoco":
            why = " (engine auto: JAX has a GPU here)" if opts.engine == "auto" else ""
            raise ValueError(
                f"miil sweep --ray runs physics cells on the native engine, each cell's trial pairs as Ray "
                f"chunks (studies/physics_ray.py); this cell's engine is {engine}{why}: set engine = "
                '"mujoco", or run the sweep without --ray'
            )
        if opts.batch:
            raise ValueError(
                "batch is the in-process chunk of scenes; with miil sweep --ray a cell's pairs go out one "
                "chunk per task slot: drop batch"
            )
    config = physics_study.checkpoint_config(opts, env_cfg, loop_cfg)  # what a resume of the study checks
    config.update(
        sim="physics", push=opts.push, flip=float(loop_cfg.flip),
        success_weighted=bool(opts.success_weighted), settle_time=env_cfg.settle_time,
        retract_time=env_cfg.retract_time, ttest=list(ttest),
    )  # fmt: skip
    return PhysicsCell(opts, env_cfg, loop_cfg, engine, ttest, json.loads(json.dumps(config)))


def run_cell(cell: PhysicsCell, ray: str | None = None) -> tuple[dict, dict]:
    """Runs the cell's trial pairs as ``miil study --sim physics`` runs them (``studies.physics_study``:
    the same keys, the same scenes for both policies); returns ``run_batches``' records and the
    timings. ``ray``: through ``physics_ray.run`` (one chunk per task slot of the cluster)."""
    opts = cell.options
    keys = jax.random.split(jax.random.key(opts.seed), opts.trials)
    if ray is not None:
        return physics_ray.run(cell.env, cell.loop, keys, opts.actions, address=ray, pairs=0, progress=False)
    env_obj = physics_study.push_env(cell.env, cell.engine, opts.workers)
    keys = jnp.concatenate([keys, keys])  # paired: the same scenes for both policies
    informed = jnp.arange(2 * opts.trials) < opts.trials
    timings: dict = {}
    result = batch.run_batches(
        env_obj, cell.loop, keys, informed, opts.actions, batch=opts.batch, progress=False, timings=timings
    )
    timings["workers"] = physics_study.engine_workers(env_obj)
    return result, timings


def _finite(x):
    return None if x is None or not math.isfinite(float(x)) else float(x)


def cell_tables(cell: PhysicsCell, result: dict, timings: dict) -> tuple[dict, dict]:
    """The cell's rows: ``cell_rows``' curves, tests and trials of the pairs kept (a pair whose
    physics went unstable in either policy is dropped, as the study drops it; ``trials.trial`` is
    the trial's index in the study), and the rows of ``push_outcomes`` and ``physics``."""
    n = cell.options.trials
    bad = result["unstable"][:n] | result["unstable"][n:]
    keep = ~bad
    if not keep.any():
        raise SweepError("every trial produced an unstable physics state (as miil study would report)")
    arrays = {
        "informed": result["errors"][:n][keep],
        "random": result["errors"][n:][keep],
        "pushed_informed": result["pushed"][:n][keep],
        "pushed_random": result["pushed"][n:][keep],
    }
    rows = cell_rows(arrays, ttest=cell.ttest, trial_ids=np.nonzero(keep)[0])
    outcomes = physics_metrics.push_outcomes(result, n)
    halves = {"informed": slice(0, n), "random": slice(n, None)}
    policies = list(outcomes)
    names = ("stopped", "pushed_segment_moved", "pushed_segment_moved_truth", "same_segment_as_before")
    push = {
        "policy": np.array(policies, dtype=object),
        **{name: [outcomes[p][name] for p in policies] for name in names},
        "feasible_mean": [float(result["feasible"][halves[p]].mean()) for p in policies],
        "unstable_trials": [int(result["unstable"][halves[p]].sum()) for p in policies],
    }
    movement = physics_metrics.movement_accuracy(result)
    action_s = timings.get("action_s", [])
    ray_info = timings.get("ray") or {}
    facts = {
        "engine": [cell.engine],
        "trials_used": [int(keep.sum())],
        "pairs_dropped": [int(bad.sum())],
        "unstable_scenes": [json.dumps(np.where(result["unstable"])[0].tolist())],
        "stopped_fraction": [float(result["stopped"].mean())],
        "segments_evaluated_mean": [float(result["segments_evaluated"].mean())],
        "feasible_mean": [float(result["feasible"].mean())],
        "movement_accuracy": [_finite(movement["accuracy"])],
        "movement_recall": [_finite(movement["recall_moved"])],
        "movement_false_positive_rate": [_finite(movement["false_positive_rate"])],
        "movement_vs_truth": [json.dumps({k: outputs.finite_or_null(v) for k, v in movement.items()})],
        "init_seconds": [float(sum(timings.get("init_s", [])))],
        "action_seconds_median": [float(np.median(action_s[1:])) if len(action_s) > 1 else None],
        "workers": [timings.get("workers") if not ray_info else 1],
        "ray_chunks": [ray_info.get("chunks")],
    }
    return rows, {"push_outcomes": push, "physics": facts}


def run_cells(cells: list, ray: str | None = None, on_start=None) -> Iterator[tuple[object, dict]]:
    """Runs the sweep's physics cells (``sweep.Cell``s) and yields ``(cell, done)`` as each finishes:
    ``done`` holds ``rows`` (``cell_rows``), ``extra`` (``push_outcomes`` and ``physics``), the
    timings, the worker and the timestamps. Cells of one ``compile_key`` run one after another (in
    order of their first cell), so each compiles once. With ``ray`` a cluster is joined (or started)
    for the run and left (stopped) when the generator ends. ``on_start(cell)`` is called as a cell
    starts."""
    groups: dict = {}
    for cell in cells:
        groups.setdefault(cell.config.compile_key, []).append(cell)
    started = False
    if ray is not None and cells:
        try:
            started = cluster.start(ray)
        except cluster.RayMissing as e:
            raise SweepError(str(e)) from None
    worker = f"{socket.gethostname()}:{os.getpid()}"
    try:
        for group in groups.values():
            for cell in group:
                if on_start is not None:
                    on_start(cell)
                started_at = datetime.now(UTC).replace(tzinfo=None)
                clock = time.perf_counter()
                result, timings = run_cell(cell.config, ray)
                run_seconds = time.perf_counter() - clock
                finished_at = datetime.now(UTC).replace(tzinfo=None)
                outputs.check_interrupt()
                clock = time.perf_counter()
                try:
                    rows, extra = cell_tables(cell.config, result, timings)
                except SweepError as e:
                    raise SweepError(f"cell {cell.cell_id} ({cell.config.shape_key}): {e}") from None
                chunks = (timings.get("ray") or {}).get("chunks")
                yield (
                    cell,
                    {
                        "rows": rows,
                        "extra": extra,
                        "statistics_seconds": time.perf_counter() - clock,
                        "seconds": run_seconds,
                        "timings": {
                            "setup": float(sum(timings.get("init_s", []))),
                            "run": float(sum(timings.get("action_s", []))),
                        },
                        "worker": worker if chunks is None else f"ray ({chunks} chunks) from {worker}",
                        "started_at": started_at,
                        "finished_at": finished_at,
                    },
                )
    finally:
        cluster.stop(started)
