"""What the commands of ``studies`` write, and how: the lower floor, beneath the commands.

- ``outputs``: how every command writes (``--out`` all or nothing, strict JSON, checkpoints);
- ``curves``, ``report``: a study's curves (``curves.npz``, ``curves.csv``), ``summary.json`` and
  figures; ``frames``, ``physics_metrics``: the physics study's frames and ``physics.json``;
- ``live_log``, ``live_pictures``: a live session's crash-safe log, its Rerun recording and PNGs;
- ``sweep_db``, ``sweep_summary``, ``sweep_figures``: a sweep's DuckDB file, its pooled summaries
  and figures.

Nothing here imports a command (``lint-imports`` checks it); this package face imports nothing:
import by module (``from studies.results import outputs``).
"""

__all__: list[str] = []
