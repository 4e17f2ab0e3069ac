"""An abstract sweep's batches as Ray tasks, through ``studies.cluster``."""

from __future__ import annotations

from studies import cluster
from studies.results.sweep_db import SweepError
from studies.sweep.abstract_cells import run_batch

__all__ = ["run", "start"]


def start(address: str) -> bool:
    """``cluster.start``, its missing-Ray error as the sweep's."""
    try:
        return cluster.start(address)
    except cluster.RayMissing as e:
        raise SweepError(str(e)) from None


def run(batches, payloads, on_done):
    """Runs the payloads as Ray tasks (``cluster.run_tasks``: one GPU each where the cluster has
    them); calls ``on_done(batch, result)`` as each comes back."""
    _, gpus = cluster.slots()
    cluster.run_tasks(run_batch, payloads, lambda i, result: on_done(batches[i], result), gpus=gpus)
