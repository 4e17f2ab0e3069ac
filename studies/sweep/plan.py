"""A sweep's plan: ``plan_sweep`` (``miil sweep --dry-run``) checks the configuration and counts
its cells per compiled shape, running nothing; an abstract sweep's cells cut into batches: cells of
one ``sims.abstract.batch_key`` run side by side, cut into chunks of at most ``batch_limit`` trials
(one compiled shape a group)."""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass

import jax
import numpy as np

from sims import abstract
from studies import abstract_study
from studies.results.sweep_db import SweepError
from studies.sweep import configuration
from studies.sweep.configuration import Cell, SweepConfig

__all__ = ["SweepPlan", "batch_limit", "check_memory", "plan_batches", "plan_sweep"]


@dataclass(frozen=True)
class SweepPlan:
    """What a sweep would run: its cells, its axes (the ``cells`` table's columns beyond the fixed
    ones), the cells per compiled shape (in order of first appearance), its settings and the
    replicate seeds (None: not replicated)."""

    cells: int
    axes: list[str]
    shapes: dict[str, int]
    settings: int
    seeds: list[int] | None


def plan_sweep(config_path, study_parser, *, ray: str | None = None) -> SweepPlan:
    """The configuration read and checked (``configuration.load_config``) and its largest batches
    checked against this machine's memory (``check_memory``); nothing runs, nothing is written."""
    config = configuration.load_config(config_path, study_parser, ray=ray)
    check_memory(config, ray is not None)
    shapes = Counter(cell.shape_key for cell in config.cells)
    return SweepPlan(len(config.cells), config.axes, dict(shapes), config.settings, config.seeds)


def batch_limit(segments: int, trials: int, batch_trials: int | None, accelerator: bool) -> int:
    """Trials per batch: ``batch_trials``, else about 2**24 / K**2 on an accelerator and 2**19 / K**2
    on CPU, where larger batches ran slower per trial (docs/sweeps.md); at least one cell."""
    if batch_trials is None:
        batch_trials = (2**24 if accelerator else 2**19) // segments**2
    return max(trials, batch_trials)


def plan_batches(
    cells: list[Cell], slots: int = 1, batch_trials: int | None = None, accelerator: bool = False
) -> list[list[Cell]]:
    """Cells grouped by ``batch_key`` (in order of first appearance), each group cut into chunks of
    at most ``batch_limit`` trials and into at least ``slots`` chunks where it has that many cells;
    the chunks of a group are of near-equal size (``run_batch`` pads them to one size)."""
    groups: dict[tuple, list[Cell]] = {}
    for cell in cells:
        groups.setdefault(abstract.batch_key(cell.config), []).append(cell)
    batches = []
    for group in groups.values():
        cfg = group[0].config
        per_batch = max(1, batch_limit(cfg.segments, cfg.trials, batch_trials, accelerator) // cfg.trials)
        chunks = max(math.ceil(len(group) / per_batch), min(slots, len(group)))
        sizes = [len(group) // chunks + (i < len(group) % chunks) for i in range(chunks)]
        starts = np.cumsum([0, *sizes])
        batches += [group[a:b] for a, b in zip(starts[:-1], starts[1:], strict=True)]
    return batches


def check_memory(config: SweepConfig, ray: bool) -> None:
    """The largest batch of each shape must fit this machine's memory (``abstract_study.check_memory``; a
    Ray cluster's workers are not measured from here; a physics cell is a study of its own)."""
    if ray or config.study != "abstract":
        return
    batches = plan_batches(config.cells, 1, config.batch_trials, jax.default_backend() != "cpu")
    for batch in batches:
        cfg = batch[0].config
        try:
            abstract_study.check_memory(cfg.segments, cfg.trials * len(batch), batch="[sweep] batch_trials")
        except ValueError as e:
            raise SweepError(f"{config.raw.get('study')} cells of shape {batch[0].shape_key}: {e}") from None
