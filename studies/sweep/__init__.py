"""``miil sweep``: many studies ("cells") into one DuckDB file (docs/sweeps.md)."""

from studies.sweep.run import (
    FAULT_ENV,
    MAX_CELLS,
    Cell,
    SweepConfig,
    SweepError,
    add_arguments,
    batch_limit,
    cell_rows,
    check_out,
    load_config,
    main,
    plan_batches,
    run_batch,
    run_sweep,
)

__all__ = [
    "FAULT_ENV", "MAX_CELLS", "Cell", "SweepConfig", "SweepError", "add_arguments", "batch_limit",
    "cell_rows", "check_out", "load_config", "main", "plan_batches", "run_batch", "run_sweep",
]  # fmt: skip
