"""The DuckDB file of a sweep (``DIR/sweep.duckdb``): its schema, one transaction per cell, resume.

Tables (docs/sweeps.md has every column):

- ``sweep``: one row, the configuration the sweep was started with (compared on resume).
- ``cells``: one row per finished cell: its id, one column per axis, its configuration (JSON),
  the ``miil study`` command that reproduces it, its shape, batch, seconds and timestamps.
- ``curves``: mean and standard error of the average error per edge, per cell, policy, action.
- ``tests``: per cell, the paired t-test of 6 informed vs 8 random actions (``headline``) and at
  each equal count (``equal``), with the random actions needed to match n informed.
- ``trials``: every trial's curve: error per cell, policy, trial and action (and the push).
- ``batches``: where a batch's time went (setup, compile, run, statistics, DB writes).

A physics sweep's DB (``study = "physics"``) has two tables more (``PHYSICS_TABLES``), same schema
version: ``push_outcomes`` (per cell and policy: how the pushes turned out) and ``physics`` (per
cell: pairs dropped as unstable, feasible pushes, movement detection against the simulator, time).

A cell's rows in ``cells``, ``curves``, ``tests`` and ``trials`` (and a physics cell's in
``push_outcomes`` and ``physics``) are written in one transaction:
a row in ``cells`` means the cell is complete, and a crash loses only the cells not yet committed.

``SweepDB.open`` continues only a sweep's own DB: exactly these tables, their columns and types,
one ``sweep`` row of ``SCHEMA_VERSION``, and the same configuration; an empty DuckDB file (a sweep
stopped before its schema was committed) is taken as new. Anything else is refused naming the file
as another program's DB, a damaged file, or one in use by another process (DuckDB's lock).
"""

from __future__ import annotations

import json
from datetime import UTC, datetime
from importlib import metadata
from pathlib import Path

import duckdb
import numpy as np

from studies.results import report

__all__ = [
    "DB_NAME",
    "OLD_VERSIONS",
    "PHYSICS_TABLES",
    "SCHEMA_VERSION",
    "TABLES",
    "SweepDB",
    "SweepDBError",
    "SweepError",
    "cell_rows",
    "canonical",
    "column_type",
    "tables_of",
]

DB_NAME = "sweep.duckdb"
SCHEMA_VERSION = 3
# Versions this miil knows but no longer writes, and what changed since: their DBs are refused on
# --resume with this reason (they stay readable with SQL; studies.results.sweep_summary reads them too).
OLD_VERSIONS = {
    1: "before replicates: its cells have no setting_id and replicate columns",
    2: "before the learning configuration: its trials have no converged column",
}
TABLES = ("sweep", "cells", "curves", "tests", "trials", "batches")
PHYSICS_TABLES = ("push_outcomes", "physics")  # a physics sweep's tables beyond TABLES


def tables_of(study: str) -> tuple[str, ...]:
    """The tables of a sweep of ``study``."""
    return TABLES + PHYSICS_TABLES if study == "physics" else TABLES


class SweepError(ValueError):
    """A configuration or a DB that the sweep refuses, with the reason."""


class SweepDBError(ValueError):
    """A DB the sweep cannot use (another configuration, another process holds it, ...)."""


def _one_line(e: BaseException) -> str:
    return " ".join(str(e).split())


def _opening_error(path: Path, e: BaseException) -> SweepDBError:
    """What a failed ``duckdb.connect`` means: the file is in use (DuckDB's lock) or damaged."""
    text = _one_line(e)
    if "Could not set lock" in text or "Conflicting lock" in text:
        return SweepDBError(f"cannot open {path}: another process is using it (a miil sweep?): {text}")
    return SweepDBError(
        f"{path} is damaged or not a DuckDB file ({text}): choose another --out, or --overwrite"
    )


def _columns(con) -> dict:
    """table -> [(column, type), ...] of the DB's main schema, in order."""
    rows = con.execute(
        "SELECT table_name, column_name, data_type FROM information_schema.columns "
        "WHERE table_schema = 'main' ORDER BY table_name, ordinal_position"
    ).fetchall()
    out: dict = {}
    for table, column, kind in rows:
        out.setdefault(table, []).append((column, kind))
    return out


def _expected_columns(axes: dict, study: str = "abstract") -> dict:
    con = duckdb.connect(":memory:")
    try:
        for statement in _schema(axes, study):
            con.execute(statement)
        return _columns(con)
    finally:
        con.close()


def canonical(obj) -> str:
    """JSON with sorted keys and no spaces: equal configurations give equal text."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), default=str)


def column_type(default) -> str:
    """The DuckDB type of an axis column from the option's default value."""
    if isinstance(default, bool):
        return "BOOLEAN"
    if isinstance(default, int):
        return "BIGINT"
    if isinstance(default, float):
        return "DOUBLE"
    if isinstance(default, tuple | list):
        return "DOUBLE[]"
    return "VARCHAR"


def _now():
    return datetime.now(UTC).replace(tzinfo=None)


def _version() -> str:
    try:
        return metadata.version("miil-jax")
    except metadata.PackageNotFoundError:
        return "unknown"


def _quote(name: str) -> str:
    return '"' + name.replace('"', '""') + '"'


def _schema(axes: dict, study: str = "abstract") -> list[str]:
    axis_columns = "".join(f",\n  {_quote(name)} {kind}" for name, kind in axes.items())
    return (_PHYSICS_SCHEMA if study == "physics" else []) + [
        """CREATE TABLE sweep (
  schema_version INTEGER NOT NULL,
  study VARCHAR NOT NULL,
  config VARCHAR NOT NULL,
  axes VARCHAR NOT NULL,
  cells INTEGER NOT NULL,
  settings INTEGER NOT NULL,
  seeds VARCHAR,
  created_at TIMESTAMP NOT NULL,
  miil_version VARCHAR
)""",
        f"""CREATE TABLE cells (
  cell_id INTEGER PRIMARY KEY,
  setting_id INTEGER NOT NULL,
  replicate INTEGER NOT NULL{axis_columns},
  config VARCHAR NOT NULL,
  argv VARCHAR NOT NULL,
  shape_key VARCHAR NOT NULL,
  batch_id INTEGER NOT NULL,
  seconds DOUBLE,
  started_at TIMESTAMP,
  finished_at TIMESTAMP,
  committed_at TIMESTAMP NOT NULL,
  worker VARCHAR
)""",
        """CREATE TABLE curves (
  cell_id INTEGER NOT NULL,
  policy VARCHAR NOT NULL,
  action INTEGER NOT NULL,
  mean DOUBLE,
  stderr DOUBLE,
  PRIMARY KEY (cell_id, policy, action)
)""",
        """CREATE TABLE tests (
  cell_id INTEGER NOT NULL,
  kind VARCHAR NOT NULL,
  informed_actions INTEGER NOT NULL,
  random_actions INTEGER NOT NULL,
  t DOUBLE,
  p DOUBLE,
  df INTEGER,
  mean_difference DOUBLE,
  n INTEGER,
  random_to_match INTEGER,
  PRIMARY KEY (cell_id, kind, informed_actions)
)""",
        """CREATE TABLE trials (
  cell_id INTEGER NOT NULL,
  policy VARCHAR NOT NULL,
  trial INTEGER NOT NULL,
  action INTEGER NOT NULL,
  error DOUBLE NOT NULL,
  pushed INTEGER,
  converged BOOLEAN
)""",
        """CREATE TABLE batches (
  batch_id INTEGER PRIMARY KEY,
  shape_key VARCHAR NOT NULL,
  cells INTEGER NOT NULL,
  padded_cells INTEGER NOT NULL,
  trials_per_cell INTEGER NOT NULL,
  setup_seconds DOUBLE,
  compile_seconds DOUBLE,
  run_seconds DOUBLE,
  statistics_seconds DOUBLE,
  write_seconds DOUBLE,
  worker VARCHAR,
  started_at TIMESTAMP,
  finished_at TIMESTAMP
)""",
    ]


_PHYSICS_SCHEMA = [
    """CREATE TABLE push_outcomes (
  cell_id INTEGER NOT NULL,
  policy VARCHAR NOT NULL,
  stopped DOUBLE,
  pushed_segment_moved DOUBLE,
  pushed_segment_moved_truth DOUBLE,
  same_segment_as_before DOUBLE,
  feasible_mean DOUBLE,
  unstable_trials INTEGER,
  PRIMARY KEY (cell_id, policy)
)""",
    """CREATE TABLE physics (
  cell_id INTEGER PRIMARY KEY,
  engine VARCHAR NOT NULL,
  trials_used INTEGER NOT NULL,
  pairs_dropped INTEGER NOT NULL,
  unstable_scenes VARCHAR NOT NULL,
  stopped_fraction DOUBLE,
  segments_evaluated_mean DOUBLE,
  feasible_mean DOUBLE,
  movement_accuracy DOUBLE,
  movement_recall DOUBLE,
  movement_false_positive_rate DOUBLE,
  movement_vs_truth VARCHAR,
  init_seconds DOUBLE,
  action_seconds_median DOUBLE,
  workers INTEGER,
  ray_chunks INTEGER
)""",
]
# The types of the physics tables' columns for _column (the rest are given as arrays).
_PHYSICS_KINDS = {
    "policy": "str", "engine": "str", "unstable_scenes": "str", "movement_vs_truth": "str",
    "unstable_trials": "int", "trials_used": "int", "pairs_dropped": "int", "workers": "int",
    "ray_chunks": "int",
}  # fmt: skip


def _column(values, kind: str):
    """A column for DuckDB's scan of a dict of arrays: None and NaN become NULL."""
    if isinstance(values, np.ndarray | np.ma.MaskedArray) and kind != "float":
        return values
    if kind == "float":
        arr = np.array([np.nan if v is None else v for v in values], float)
        return np.ma.masked_invalid(arr)
    if kind == "int":
        return np.ma.masked_array([0 if v is None else v for v in values], mask=[v is None for v in values])
    return np.array(values, dtype=object)


class SweepDB:
    """The single writer of a sweep's DuckDB file."""

    def __init__(self, con, path: Path, axes: dict, tables: tuple[str, ...] = TABLES):
        self.con = con
        self.path = path
        self.axes = axes
        self.tables = tables
        self._batch = con.execute(
            "SELECT coalesce(max(b), -1) + 1 FROM (SELECT max(batch_id) AS b FROM cells "
            "UNION ALL SELECT max(batch_id) FROM batches)"
        ).fetchone()[0]

    @classmethod
    def open(
        cls, path, *, study: str, config: dict, cells: dict, axes: dict, seeds: list[int] | None = None,
        settings: int | None = None,
    ) -> SweepDB:  # fmt: skip
        """Creates the DB, or opens one to resume: it must be a sweep's DB (module docstring), its
        study, configuration and axes those given, and every committed cell's configuration that of
        the cell of the same id. ``seeds``: the replicate seeds of ``[sweep] seeds`` / ``replicates``
        (None: not replicated); ``settings``: the cells' settings (default: one per cell)."""
        path = Path(path)
        try:
            con = duckdb.connect(str(path))
        except duckdb.Error as e:
            raise _opening_error(path, e) from None
        try:
            try:
                found = _columns(con)
                if not found:
                    con.begin()
                    for statement in _schema(axes, study):
                        con.execute(statement)
                    con.execute(
                        "INSERT INTO sweep VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
                        [
                            SCHEMA_VERSION,
                            study,
                            canonical(config),
                            canonical(list(axes)),
                            len(cells),
                            len(cells) if settings is None else settings,
                            None if seeds is None else canonical(list(seeds)),
                            _now(),
                            _version(),
                        ],
                    )
                    con.commit()
                else:
                    cls._check(con, path, found, study, config, cells, axes)
            except duckdb.Error as e:
                raise SweepDBError(
                    f"{path} is damaged ({_one_line(e)}): choose another --out, or --overwrite"
                ) from None
        except BaseException:
            con.close()
            raise
        return cls(con, path, axes, tables_of(study))

    @staticmethod
    def _check(con, path, found, study, config, cells, axes):
        expected = _expected_columns(axes, study)
        foreign = SweepDBError(
            f"{path} is not a miil sweep's DB (its tables: {', '.join(sorted(found))}): "
            "choose another --out, or --overwrite to replace it"
        )
        known = (set(TABLES), set(tables_of("physics")))
        if set(found) not in known or found["sweep"][:1] != [("schema_version", "INTEGER")]:
            raise foreign
        versions = con.execute("SELECT schema_version FROM sweep").fetchall()
        if len(versions) != 1:
            raise SweepDBError(f"{path} is damaged: its sweep table has {len(versions)} rows, not 1")
        (version,) = versions[0]
        if version in OLD_VERSIONS:
            raise SweepDBError(
                f"{path} was written by an older miil sweep (schema version {version}, "
                f"{OLD_VERSIONS[version]}); this miil writes version {SCHEMA_VERSION} and cannot resume "
                "it. Its tables stay readable (SQL, sweeps/summary.py); to finish the sweep start it "
                "again with --overwrite, or into another --out"
            )
        if version != SCHEMA_VERSION:
            raise SweepDBError(
                f"{path} has schema version {version}; this miil writes {SCHEMA_VERSION} (a newer miil's "
                "DB?): resume it with the miil that started it, or choose another --out"
            )
        if found["sweep"] != expected["sweep"]:
            raise foreign
        rows = con.execute("SELECT study, config, axes FROM sweep").fetchall()
        old_study, old_config, old_axes = rows[0]
        try:
            old, old_axes = json.loads(old_config), json.loads(old_axes)
        except ValueError:
            raise SweepDBError(f"{path} is damaged: its sweep row is not the JSON a sweep writes") from None
        if not isinstance(old, dict):
            raise SweepDBError(f"{path} is damaged: its configuration is not a table")
        if old_study != study or old_config != canonical(config):
            keys = set(old) | set(config)
            changed = sorted(k for k in keys if canonical(old.get(k)) != canonical(config.get(k)))
            raise SweepDBError(
                f"{path} was started with another configuration (it differs in "
                f"{', '.join(changed) or 'study'}): resume with the configuration it was started with, "
                "or choose another --out"
            )
        if old_axes != list(axes):
            raise SweepDBError(f"{path} has axes {old_axes}; the configuration has {list(axes)}")
        if found != expected:
            differ = sorted(t for t in {*found, *expected} if found.get(t) != expected.get(t))
            raise SweepDBError(
                f"{path} is damaged or not a sweep's DB: the columns of {', '.join(differ)} are not "
                "those a sweep writes"
            )
        for cell_id, stored in con.execute("SELECT cell_id, config FROM cells ORDER BY cell_id").fetchall():
            if cell_id not in cells or canonical(cells[cell_id]) != stored:
                raise SweepDBError(
                    f"{path}: committed cell {cell_id} was run as {stored}; the configuration now gives "
                    f"{canonical(cells.get(cell_id))} (the study's defaults changed?): choose another --out"
                )

    def committed(self) -> set[int]:
        """Ids of the cells whose results are committed."""
        return {r[0] for r in self.con.execute("SELECT cell_id FROM cells").fetchall()}

    def next_batch_id(self) -> int:
        """A new batch id, counting up from the database's last."""
        self._batch += 1
        return self._batch - 1

    def write_cell(
        self, cell_id: int, *, axes: dict, config: dict, argv: str, shape_key: str, batch_id: int,
        seconds: float, started_at, finished_at, worker: str, rows: dict, setting_id: int | None = None,
        replicate: int = 0, extra: dict | None = None,
    ) -> None:  # fmt: skip
        """Writes one cell's rows of every table in one transaction (``rows`` from ``sweep.cell_rows``);
        ``setting_id`` (default: the cell's own id) and ``replicate`` place it among its setting's seeds.
        ``extra``: a physics cell's ``push_outcomes`` and ``physics`` columns (``sweep_physics``)."""
        con = self.con
        row = {
            "cell_id": cell_id,
            "setting_id": cell_id if setting_id is None else setting_id,
            "replicate": replicate,
            **{name: list(v) if isinstance(v, tuple) else v for name, v in axes.items()},
            "config": canonical(config),
            "argv": argv,
            "shape_key": shape_key,
            "batch_id": batch_id,
            "seconds": seconds,
            "started_at": started_at,
            "finished_at": finished_at,
            "committed_at": _now(),
            "worker": worker,
        }
        names, values = list(row), list(row.values())
        curves, tests, trials = rows["curves"], rows["tests"], rows["trials"]
        tables = {
            "curves": {
                "policy": _column(curves["policy"], "str"),
                "action": np.asarray(curves["action"], np.int64),
                "mean": _column(curves["mean"], "float"),
                "stderr": _column(curves["stderr"], "float"),
            },
            "tests": {
                "kind": _column(tests["kind"], "str"),
                "informed_actions": np.asarray(tests["informed_actions"], np.int64),
                "random_actions": np.asarray(tests["random_actions"], np.int64),
                "t": _column(tests["t"], "float"),
                "p": _column(tests["p"], "float"),
                "df": _column(tests["df"], "int"),
                "mean_difference": _column(tests["mean_difference"], "float"),
                "n": _column(tests["n"], "int"),
                "random_to_match": _column(tests["random_to_match"], "int"),
            },
            "trials": trials,
        }
        for table, columns in (extra or {}).items():
            if table not in self.tables or table in tables:
                raise SweepDBError(f"{self.path} has no table {table!r} for a cell's extra rows")
            tables[table] = {
                name: _column(v, _PHYSICS_KINDS.get(name, "float")) if isinstance(v, list) else v
                for name, v in columns.items()
            }
        con.begin()
        try:
            con.execute(
                f"INSERT INTO cells ({', '.join(map(_quote, names))}) VALUES ({', '.join('?' * len(names))})",
                values,
            )
            for table, columns in tables.items():
                n = len(next(iter(columns.values())))
                data = {"cell_id": np.full(n, cell_id, np.int64), **columns}
                con.register("miil_rows", data)
                try:
                    cols = ", ".join(map(_quote, data))
                    con.execute(f"INSERT INTO {table} ({cols}) SELECT {cols} FROM miil_rows")
                finally:
                    con.unregister("miil_rows")
            con.commit()
        except BaseException:
            # The error that stopped the transaction is the one to report: a failed write or commit
            # can have ended the transaction already, and rollback then raises "no transaction".
            try:
                con.rollback()
            except duckdb.Error:
                pass
            raise

    def write_batch(
        self, batch_id: int, *, shape_key: str, cells: int, padded_cells: int, trials_per_cell: int,
        timings: dict, statistics_seconds: float, write_seconds: float, worker: str, started_at, finished_at,
    ) -> None:  # fmt: skip
        """One row of ``batches`` (after its cells are committed; informational)."""
        self.con.execute(
            "INSERT INTO batches VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
            [
                batch_id, shape_key, cells, padded_cells, trials_per_cell, timings.get("setup"),
                timings.get("compile"), timings.get("run"), statistics_seconds, write_seconds, worker,
                started_at, finished_at,
            ],
        )  # fmt: skip

    def export(self, fmt: str, out) -> list[Path]:
        """Writes every table to ``out/<table>.<fmt>`` (``parquet`` or ``csv``) with DuckDB's COPY."""
        if fmt not in ("parquet", "csv"):
            raise SweepDBError(f"export format must be parquet or csv; got {fmt!r}")
        paths = []
        for table in self.tables:
            path = Path(out) / f"{table}.{fmt}"
            options = "FORMAT parquet" if fmt == "parquet" else "FORMAT csv, HEADER"
            target = str(path).replace("'", "''")
            self.con.execute(f"COPY (SELECT * FROM {table} ORDER BY ALL) TO '{target}' ({options})")
            paths.append(path)
        return paths

    def close(self, checkpoint: bool = True) -> None:
        """Checkpoints the WAL into the file (so that a failure to write it is raised, not lost in
        DuckDB's silent checkpoint on close) and closes the connection. ``checkpoint=False`` after
        an error: the error in flight is the one to report."""
        try:
            if checkpoint:
                self.con.execute("CHECKPOINT")
        finally:
            self.con.close()


def cell_rows(result: dict, ttest: tuple[int, int] = (8, 6), trial_ids=None) -> dict:
    """The ``curves``, ``tests`` and ``trials`` columns of one cell from its per-trial arrays, with
    the statistics of ``miil study``'s summary (``studies.results.report.summarise``; ``ttest``: the
    headline test's (random, informed) actions). ``trial_ids``: each row's trial number (default
    0, 1, ...; a physics cell's kept pairs keep their numbers in the study)."""
    errors = {p: np.asarray(result[p]) for p in ("informed", "random")}
    summary = report.summarise(errors, {}, ttest)
    trials, columns = errors["informed"].shape
    ids = np.arange(trials) if trial_ids is None else np.asarray(trial_ids, np.int64)
    curves = {"policy": [], "action": [], "mean": [], "stderr": []}
    for p in ("informed", "random"):
        curves["policy"] += [p] * columns
        curves["action"] += list(range(columns))
        curves["mean"] += summary["mean_error"][p]
        curves["stderr"] += summary["standard_error"][p]
    head = summary["paired_ttest"]
    match = summary["random_actions_to_match_informed"]
    rows = [("headline", head["informed_actions"], head["random_actions"], head, None)]
    rows += [
        ("equal", t["action"], t["action"], t, match[t["action"]])
        for t in summary["paired_ttest_equal_actions"]
    ]
    tests = {
        "kind": [r[0] for r in rows],
        "informed_actions": [r[1] for r in rows],
        "random_actions": [r[2] for r in rows],
        "t": [r[3]["t"] for r in rows],
        "p": [r[3]["p"] for r in rows],
        "df": [r[3]["df"] for r in rows],
        "mean_difference": [r[3]["mean_difference"] for r in rows],
        "n": [r[3]["n"] for r in rows],
        "random_to_match": [r[4] for r in rows],
    }
    per = []
    for p in ("informed", "random"):
        pushed = np.asarray(result[f"pushed_{p}"])
        pushed = np.concatenate([np.full((trials, 1), -1, np.int64), pushed.astype(np.int64)], axis=1)
        # Whether the refit after the action met its tolerance (NULL before any action, and where the
        # study does not record it: physics cells).
        fit = np.asarray(result.get(f"converged_{p}", np.zeros((trials, columns - 1))), np.int8)
        fit = np.concatenate([np.full((trials, 1), -1, np.int8), fit], axis=1)
        if f"converged_{p}" not in result:
            fit[:] = -1
        per.append(
            {
                "policy": np.full(trials * columns, p, dtype=object),
                "trial": np.repeat(ids, columns),
                "action": np.tile(np.arange(columns), trials),
                "error": errors[p].astype(np.float64).ravel(),
                "pushed": np.ma.masked_less(pushed.ravel(), 0),
                "converged": np.ma.masked_less(fit.ravel(), 0),
            }
        )
    trial_rows = {
        k: (np.ma.concatenate if k in ("pushed", "converged") else np.concatenate)([d[k] for d in per])
        for k in per[0]
    }
    return {"curves": curves, "tests": tests, "trials": trial_rows}
