"""Running a sweep: ``run_sweep`` fills ``DIR/sweep.duckdb`` cell by cell (``--out``'s rule in
``check_out``), the abstract cells in batches (in process or over Ray), the physics cells one
after another (``studies.sweep.physics_cells``), each committed in one transaction."""

from __future__ import annotations

import os
import shlex
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

import duckdb
import jax

from sims import abstract
from studies import cluster
from studies.results import outputs, sweep_db
from studies.results.sweep_db import SweepError, cell_rows
from studies.sweep import abstract_cells, configuration, plan, ray_tasks
from studies.sweep.configuration import Cell, SweepConfig

__all__ = ["FAULT_ENV", "check_out", "commit_cell", "run_sweep"]


# Test hooks (docs/sweeps.md): "exit-worker-once:PATH" makes the first batch to start os._exit(1)
# (creating PATH first, so the retry runs); "interrupt-after:N" raises KeyboardInterrupt in the
# driver after N cells are committed; "exit-after:N" os._exit(1)s the driver there instead.
FAULT_ENV = "MIIL_SWEEP_FAULT"


def check_out(out, *, resume: bool = False, overwrite: bool = False) -> Path:
    """Raises ``SweepError`` unless ``out`` can take this sweep (``studies.sweep.command``): a new or empty
    folder; with ``resume`` one holding a ``sweep.duckdb`` (``SweepDB.open`` then checks whose it
    is); with ``overwrite`` any folder (not a file or a link). Creates nothing."""
    if resume and overwrite:
        raise SweepError("--resume continues the sweep in --out, --overwrite starts it again: choose one")
    try:
        out = outputs.check_out(out, overwrite=True)  # a file, a link, an unwritable parent: refused
    except outputs.OutputError as e:
        raise SweepError(str(e)) from None
    db = out / sweep_db.DB_NAME
    filled = out.is_dir() and any(out.iterdir())
    if resume and filled and not db.is_file():
        raise SweepError(
            f"--resume: {out} holds no {sweep_db.DB_NAME}, so it is not a sweep's folder: "
            "choose the sweep's --out, or --overwrite to replace the folder"
        )
    if filled and not resume and not overwrite:
        if db.exists():
            raise SweepError(
                f"{db} exists: pass --resume to finish it (committed cells are skipped), --overwrite to "
                "start again, or choose another --out"
            )
        raise SweepError(
            f"--out {out} is not empty and holds no sweep: pass --overwrite to replace it, or choose "
            "another --out"
        )
    return out


def _replace_folder(out: Path) -> None:
    """``--overwrite``: empties ``out`` (refused while another process holds its DB)."""
    db = out / sweep_db.DB_NAME
    if db.is_file():
        try:
            duckdb.connect(str(db)).close()
        except duckdb.Error as e:
            if "lock" in str(e).lower():
                why = " ".join(str(e).split())
                raise SweepError(f"--overwrite: {db} is in use by another process: {why}") from None
    if out.is_dir():
        old = out.with_name(f".{out.name}.old-{os.getpid()}")
        os.rename(out, old)
        shutil.rmtree(old)


def run_sweep(
    config_path,
    out,
    study_parser,
    *,
    ray: str | None = None,
    resume: bool = False,
    overwrite: bool = False,
    export: str | None = None,
    progress: bool = True,
    figures: bool = True,
) -> dict:
    """Runs the sweep of ``config_path`` into ``out/sweep.duckdb``; returns what it did (``cells``,
    ``computed``, ``skipped``, ``seconds``, ``timings``, ``db``, ``figures``, ``exports``). The
    plan alone, run nothing: ``studies.sweep.plan.plan_sweep``."""
    start = time.perf_counter()
    out = check_out(out, resume=resume, overwrite=overwrite)
    config = configuration.load_config(config_path, study_parser, ray=ray)
    plan.check_memory(config, ray is not None)  # before the DB, before any compile
    db_path = out / sweep_db.DB_NAME
    if overwrite:
        _replace_folder(out)
    out.mkdir(parents=True, exist_ok=True)
    db = _open_db(db_path, config)
    tally = _Tally(os.environ.get(FAULT_ENV) or None)
    finished = False
    try:
        done = db.committed()
        todo = [c for c in config.cells if c.cell_id not in done]
        if config.study == "physics":
            tally.timings["compile"] = None  # inside the set-up and run time of a shape's first cell
            _run_physics(todo, db, config, ray, progress, tally)
        else:
            _run_abstract(todo, db, config, ray, progress, tally)
        exports = db.export(export, out) if export else []
        finished = True
    finally:
        db.close(checkpoint=finished)
    made = []
    if figures:
        from studies.results import sweep_figures

        made = sweep_figures.make_figures(db_path, out, config.figures)
    return {
        "cells": len(config.cells),
        "computed": tally.computed,
        "skipped": len(config.cells) - len(todo),
        "seconds": time.perf_counter() - start,
        "timings": tally.timings,
        "db": str(db_path),
        "figures": [str(p) for p in made],
        "exports": [str(p) for p in exports],
    }


def _open_db(path: Path, config: SweepConfig) -> sweep_db.SweepDB:
    """``SweepDB.open`` with the sweep's cells, its axes' column types, seeds and settings. A physics
    axis's type is that of the value that took effect in the first cell; an abstract axis's that of
    the default configuration's value (a learning option's too)."""
    typed = config.cells[0].config if config.study == "physics" else abstract.StudyConfig()
    columns = {name: sweep_db.column_type(configuration.axis_value(typed, name)) for name in config.axes}
    return sweep_db.SweepDB.open(
        path,
        study=config.study,
        config=config.raw,
        cells={c.cell_id: configuration.config_json(c.config) for c in config.cells},
        axes=columns,
        seeds=config.seeds,
        settings=config.settings,
    )


@dataclass
class _Tally:
    """What the run has done so far: the cells committed and the summed timings; ``committed`` counts a
    cell and fires the test hooks of ``FAULT_ENV`` (``fault``) at their count."""

    fault: str | None
    computed: int = 0
    timings: dict = field(
        default_factory=lambda: {"setup": 0.0, "compile": 0.0, "run": 0.0, "statistics": 0.0, "write": 0.0}
    )

    def committed(self) -> None:
        self.computed += 1
        if self.fault == f"interrupt-after:{self.computed}":
            raise KeyboardInterrupt(f"{FAULT_ENV}={self.fault}")
        if self.fault == f"exit-after:{self.computed}":
            os._exit(1)


def _bar(todo: list[Cell], progress: bool):
    from tqdm.auto import tqdm

    return tqdm(total=len(todo), desc="sweep", unit="cell", disable=not progress)


def commit_cell(
    db: sweep_db.SweepDB, config: SweepConfig, cell: Cell, batch_id: int, ran: dict, rows: dict, extra=None
) -> float:
    """Commits one cell (``SweepDB.write_cell``, one transaction): its rows (``cell_rows``), a physics
    cell's ``extra`` tables, its axes' values, configuration and ``miil study`` command, and from
    ``ran`` where and when it ran (``seconds``, ``started_at``, ``finished_at``, ``worker``).
    Returns the seconds the write took."""
    clock = time.perf_counter()
    db.write_cell(
        cell.cell_id,
        setting_id=cell.setting_id,
        replicate=cell.replicate,
        axes={name: configuration.axis_value(cell.config, name) for name in config.axes},
        config=configuration.config_json(cell.config),
        argv=shlex.join(["miil", "study", *cell.argv]),
        shape_key=cell.shape_key,
        batch_id=batch_id,
        seconds=ran["seconds"],
        started_at=ran["started_at"],
        finished_at=ran["finished_at"],
        worker=ran["worker"],
        rows=rows,
        extra=extra,
    )
    return time.perf_counter() - clock


def _run_abstract(todo: list[Cell], db, config: SweepConfig, ray, progress: bool, tally: _Tally) -> None:
    """Runs the abstract cells in batches (``plan.plan_batches``: one compiled shape each, padded to
    the largest batch of its shape), in this process or as Ray tasks; each batch's cells committed as
    it comes back (``_commit_batch``)."""
    started_ray = ray_tasks.start(ray) if todo and ray is not None else False
    try:
        if todo and ray is not None:
            slots, accelerator = cluster.slots()
        else:
            slots, accelerator = 1, bool(todo) and jax.default_backend() != "cpu"
        batches = plan.plan_batches(todo, slots, config.batch_trials, accelerator)
        sizes: dict = {}
        for b in batches:
            key = abstract.batch_key(b[0].config)
            sizes[key] = max(sizes.get(key, 0), len(b))
        payloads = [
            abstract_cells.payload(b, sizes[abstract.batch_key(b[0].config)], tally.fault, config.shard)
            for b in batches
        ]
        with _bar(todo, progress) as bar:

            def on_done(batch, result):
                _commit_batch(db, config, batch, result, tally, bar)

            if ray is None:
                for batch, payload in zip(batches, payloads, strict=True):
                    bar.set_postfix(shape=batch[0].shape_key, cells=len(batch))
                    on_done(batch, abstract_cells.run_batch(payload))
            else:
                ray_tasks.run(batches, payloads, on_done)
    finally:
        cluster.stop(started_ray)


def _commit_batch(db, config: SweepConfig, batch: list[Cell], result: dict, tally: _Tally, bar) -> None:
    """Commits a batch's cells (``abstract_cells.run_batch``'s ``result``), each in its own
    transaction, then its row of ``batches``; adds its timings to the tally's."""
    for k in ("setup", "compile", "run"):
        tally.timings[k] += result["timings"].get(k, 0.0)
    ran = {**result, "seconds": sum(result["timings"].values()) / len(batch)}
    batch_id = db.next_batch_id()
    write_seconds = stats_seconds = 0.0
    cells = {c.cell_id: c for c in batch}
    for cell_id, arrays in result["cells"]:
        clock = time.perf_counter()
        rows = cell_rows(arrays)
        stats_seconds += time.perf_counter() - clock
        write_seconds += commit_cell(db, config, cells[cell_id], batch_id, ran, rows)
        bar.update(1)
        tally.committed()
    tally.timings["statistics"] += stats_seconds
    tally.timings["write"] += write_seconds
    db.write_batch(
        batch_id,
        shape_key=batch[0].shape_key,
        cells=len(batch),
        padded_cells=result["padded_cells"],
        trials_per_cell=batch[0].config.trials,
        timings=result["timings"],
        statistics_seconds=stats_seconds,
        write_seconds=write_seconds,
        worker=result["worker"],
        started_at=result["started_at"],
        finished_at=result["finished_at"],
    )


def _run_physics(todo: list[Cell], db, config: SweepConfig, ray, progress: bool, tally: _Tally) -> None:
    """Runs the physics cells one after another (``studies.sweep.physics_cells.run_cells``), each
    committed in one transaction with its push outcomes and physics facts as it finishes."""
    from contextlib import closing

    from studies.sweep import physics_cells

    with _bar(todo, progress) as bar:

        def starting(cell):
            bar.set_postfix(shape=cell.shape_key, cell=cell.cell_id)

        with closing(physics_cells.run_cells(todo, ray, on_start=starting)) as runs:
            for cell, done in runs:
                for k in ("setup", "run"):
                    tally.timings[k] += done["timings"][k]
                tally.timings["statistics"] += done["statistics_seconds"]
                batch_id = db.next_batch_id()
                write_seconds = commit_cell(db, config, cell, batch_id, done, done["rows"], done["extra"])
                tally.timings["write"] += write_seconds
                bar.update(1)
                tally.committed()
                db.write_batch(
                    batch_id,
                    shape_key=cell.shape_key,
                    cells=1,
                    padded_cells=1,
                    trials_per_cell=cell.config.options.trials,
                    timings={**done["timings"], "compile": None},
                    statistics_seconds=done["statistics_seconds"],
                    write_seconds=write_seconds,
                    worker=done["worker"],
                    started_at=done["started_at"],
                    finished_at=done["finished_at"],
                )
