"""``miil sweep``: many studies ("cells") into one DuckDB file (docs/sweeps.md), by job:

- ``command``: the command line (``main``, ``add_arguments``) and the rules of ``--out``;
- ``configuration``: the TOML file read and checked into cells (``load_config``, ``Cell``);
- ``plan``: the plan of ``--dry-run`` (``plan_sweep``, ``SweepPlan``) and an abstract sweep's cells
  cut into batches (``plan_batches``, ``check_memory``);
- ``abstract_cells``: a batch of abstract cells run (``run_batch``), in process or as a Ray task;
- ``ray_tasks``: those batches as Ray tasks (through ``studies.cluster``);
- ``physics_cells``: a physics cell, parsed, run and tabulated (imported only for physics sweeps:
  it needs MuJoCo);
- ``run``: ``run_sweep``, which fills ``sweep.duckdb`` (``studies.results.sweep_db``) cell by cell
  (each through ``commit_cell``).

This face re-exports what callers use.
"""

from studies.results.sweep_db import SweepError, cell_rows
from studies.sweep.abstract_cells import run_batch
from studies.sweep.command import add_arguments, main
from studies.sweep.configuration import MAX_CELLS, Cell, SweepConfig, load_config
from studies.sweep.plan import SweepPlan, batch_limit, plan_batches, plan_sweep
from studies.sweep.run import FAULT_ENV, check_out, run_sweep

__all__ = [
    "FAULT_ENV", "MAX_CELLS", "Cell", "SweepConfig", "SweepError", "SweepPlan", "add_arguments",
    "batch_limit", "cell_rows", "check_out", "load_config", "main", "plan_batches", "plan_sweep",
    "run_batch", "run_sweep",
]  # fmt: skip
