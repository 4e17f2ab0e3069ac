"""Running a batch of abstract cells (in the driver, or as a Ray task): ``payload`` is what a batch
sends to its worker, ``run_batch`` what the worker runs (``sims.abstract.run_cells``)."""

from __future__ import annotations

import os
import socket
from datetime import UTC, datetime
from pathlib import Path

from sims import abstract
from studies.sweep.configuration import Cell

__all__ = ["payload", "run_batch"]


def payload(batch: list[Cell], pad_to: int, fault: str | None, shard: bool) -> dict:
    """What a batch of abstract cells needs to run anywhere (in process or as a Ray task): plain
    data, no JAX arrays."""
    return {
        "cells": [(c.cell_id, abstract.config_dict(c.config)) for c in batch],
        "pad_to": pad_to,
        "fault": fault,
        "shard": shard,
    }


def run_batch(payload: dict) -> dict:
    """Runs one batch (in this process or as a Ray task): its cells, padded to ``pad_to`` cells with
    copies of the last (one compiled shape per group). Returns each cell's per-trial arrays and
    the batch's timings."""
    fault = payload.get("fault") or ""
    if fault.startswith("exit-worker-once:"):
        marker = Path(fault.partition(":")[2])
        if not marker.exists():
            marker.write_text(f"{os.getpid()}\n")
            os._exit(1)
    started = datetime.now(UTC).replace(tzinfo=None)
    ids = [cell_id for cell_id, _ in payload["cells"]]
    cfgs = [abstract.config_from_dict(d) for _, d in payload["cells"]]
    padded = cfgs + [cfgs[-1]] * max(0, payload["pad_to"] - len(cfgs))
    timings: dict = {}
    results = abstract.run_cells(padded, progress=False, timings=timings, shard=payload.get("shard", False))
    results = results[: len(cfgs)]
    keep = (
        "informed",
        "random",
        "pushed_informed",
        "pushed_random",
        "converged_informed",
        "converged_random",
    )
    return {
        "cells": [(i, {k: r[k] for k in keep}) for i, r in zip(ids, results, strict=True)],
        "padded_cells": len(padded),
        "timings": timings,
        "worker": f"{socket.gethostname()}:{os.getpid()}",
        "started_at": started,
        "finished_at": datetime.now(UTC).replace(tzinfo=None),
    }
