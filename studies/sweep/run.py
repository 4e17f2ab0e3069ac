"""``miil sweep CONFIG.toml --out DIR``: many abstract studies ("cells") into one DuckDB file.

A TOML configuration names the study, a ``[base]`` table of study options (``miil study``'s
names, dashes as underscores), an ``[axes]`` table of options to vary over a full grid, and
optionally ``[[cells]]``, explicit cells added after the grid (docs/sweeps.md). Every cell is
turned into ``miil study`` arguments and parsed by the study's own parser and checks, so an
unknown option or a bad value stops the sweep before anything runs, and a cell's numbers are
those of ``miil study`` run alone with the same arguments.

Cells of one ``sims.abstract.batch_key`` (trials, segments, actions, ML or MAP and the prior's
strength, success weighting, warm start) run together, their trials side by side in one batch
(``sims.abstract.run_cells``): flip, stuck segments, objects, seed, warm-up, EM iterations and the
model's starting point may differ inside a batch. Each shape compiles once (a batch's last chunk
is padded with copies of its cells). Results go to ``DIR/sweep.duckdb`` (``studies.results.sweep_db``),
one transaction per cell; ``--resume`` skips the committed cells. With ``--ray`` the batches are
Ray tasks (one per CPU, or per GPU where the cluster has them); the driver is the only writer.

Replicates: ``[sweep] seeds = [...]`` (or ``replicates = N``, seeds 0 .. N-1) runs every setting
(a grid cell or a ``[[cells]]`` entry) once per seed, each seed its own cell with ``--seed`` in its
arguments and ``setting_id`` / ``replicate`` in the DB; a setting's seeds share its batch key, so
they batch together and a shape still compiles once. ``studies.results.sweep_summary`` pools them.

``--out`` follows the rule of every command: a new or empty folder is filled; a folder that holds
this sweep's DB is continued with ``--resume`` (``sweep_db.SweepDB.open`` checks that it is a
sweep's DB of the same configuration); anything else is refused unless ``--overwrite``, which
deletes what the folder holds first. A grid of more than ``[sweep] max_cells`` cells (``MAX_CELLS``
unless raised) is refused from the axes' lengths, before any cell is built.
"""

from __future__ import annotations

import argparse
import itertools
import math
import os
import shlex
import shutil
import signal
import socket
import sys
import time
import tomllib
from collections import Counter
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path

import duckdb
import jax
import numpy as np

from sims import abstract as sim
from studies import abstract_study, cluster
from studies.results import outputs, sweep_db
from studies.results.sweep_db import SweepError, cell_rows

__all__ = [
    "FAULT_ENV",
    "MAX_CELLS",
    "Cell",
    "SweepConfig",
    "SweepError",
    "add_arguments",
    "batch_limit",
    "cell_rows",
    "check_out",
    "load_config",
    "main",
    "plan_batches",
    "run_batch",
    "run_sweep",
]

STUDIES = ("abstract", "physics")
NOT_YET = ("validate",)
ABSTRACT_ONLY = ("batch_trials", "shard")  # [sweep] keys of abstract batches, refused for physics
LIST_OPTIONS = ("init_theta", "ttest")  # options whose one value is a list
TOP_LEVEL = ("study", "base", "axes", "cells", "sweep", "figures")
SWEEP_KEYS = ("batch_trials", "shard", "max_cells", "seeds", "replicates")
SEED_MAX = 2**32 - 1  # the largest seed a study takes (docs/study.md, "Seeds")
MAX_CELLS = 10_000  # cells a configuration may give unless its [sweep] max_cells raises the limit
FIGURE_KEYS = ("x", "y", "action", "informed")
# Test hooks (docs/sweeps.md): "exit-worker-once:PATH" makes the first batch to start os._exit(1)
# (creating PATH first, so the retry runs); "interrupt-after:N" raises KeyboardInterrupt in the
# driver after N cells are committed; "exit-after:N" os._exit(1)s the driver there instead.
FAULT_ENV = "MIIL_SWEEP_FAULT"


@dataclass
class Cell:
    """One study of the sweep: its id (order in the sweep), the options it sets, the ``miil study``
    arguments that reproduce it, and its parsed configuration. In a replicated sweep (``[sweep]
    seeds`` or ``replicates``) a cell is one seed of one setting: ``setting`` is the setting's id
    (its place among the grid and ``[[cells]]``) and ``replicate`` the seed's place in the list;
    without replicates every cell is its own setting (``setting_id == cell_id``, replicate 0)."""

    cell_id: int
    options: dict
    argv: list[str]
    config: sim.StudyConfig  # a physics cell's: studies.sweep.physics_cells.PhysicsCell
    setting: int | None = None
    replicate: int = 0

    @property
    def setting_id(self) -> int:
        return self.cell_id if self.setting is None else self.setting

    @property
    def shape_key(self) -> str:
        if not isinstance(self.config, sim.StudyConfig):  # a physics cell
            return self.config.shape_key
        trials, segments, actions, strength, weighted, warm = sim.batch_key(self.config)
        parts = [
            f"T{trials}",
            f"K{segments}",
            f"A{actions}",
            "ml" if strength is None else f"map{strength:g}",
        ]
        return "-".join(parts + ["sw"] * weighted + ["ws"] * warm)


@dataclass
class SweepConfig:
    """A parsed configuration: ``raw`` is the TOML as read (stored in the DB, compared on resume)."""

    study: str
    raw: dict
    axes: list[str]  # the columns of `cells` beyond the fixed ones: [axes] keys, then [[cells]] keys
    cells: list[Cell]
    batch_trials: int | None = None
    figures: dict = field(default_factory=dict)
    shard: bool = False  # split each batch over the local devices (last bits may differ)
    seeds: list[int] | None = None  # [sweep] seeds (or replicates = N: 0..N-1); None: not replicated

    @property
    def settings(self) -> int:
        """Settings of the sweep (cells / seeds where replicated)."""
        return len(self.cells) // len(self.seeds) if self.seeds else len(self.cells)


def _fail(where: str, message: str):
    raise SweepError(f"{where}: {message}")


def _normalise(table: dict, where: str) -> dict:
    if not isinstance(table, dict):
        _fail(where, f"expected a table of options; got {type(table).__name__}")
    out = {}
    for key, value in table.items():
        name = key.replace("-", "_")
        if name in out:
            _fail(where, f"option {name!r} is given twice")
        out[name] = value
    return out


def _format(value, where: str, name: str) -> str:
    if isinstance(value, bool):
        _fail(where, f"{name} = {value!r}: true/false only for on/off options")
    if isinstance(value, int | float):
        return repr(float(value)) if isinstance(value, float) else str(value)
    if isinstance(value, str):
        return value
    if isinstance(value, list):
        return ",".join(_format(v, where, name) for v in value)
    _fail(where, f"{name} = {value!r}: unsupported value type {type(value).__name__}")


def _replicate_seeds(runner: dict, where: str):
    """The seeds every setting runs with, from ``[sweep] seeds = [...]`` or ``replicates = N``
    (seeds 0 .. N-1, as a ``range``: N is checked against the cell limit before a list is made);
    None when neither is given. Each seed is an integer in [0, 2**32 - 1], none twice."""
    if "seeds" in runner and "replicates" in runner:
        _fail(
            where,
            "seeds and replicates both given: give one (replicates = N means seeds = [0, 1, ..., N-1])",
        )
    if "replicates" in runner:
        n = runner["replicates"]
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            _fail(where, f"replicates must be a positive integer (it runs seeds 0 .. N-1); got {n!r}")
        if n > SEED_MAX + 1:
            _fail(where, f'replicates = {n} needs seeds beyond {SEED_MAX} (docs/study.md, "Seeds")')
        return range(n)
    if "seeds" not in runner:
        return None
    seeds = runner["seeds"]
    rule = f"a non-empty list of distinct integers in [0, {SEED_MAX}]"
    if not isinstance(seeds, list) or not seeds:
        _fail(where, f"seeds must be {rule}; got {seeds!r}")
    for seed in seeds:
        if isinstance(seed, bool) or not isinstance(seed, int):
            _fail(where, f"seeds: {seed!r} is not an integer; seeds must be {rule}")
        if not 0 <= seed <= SEED_MAX:
            _fail(
                where,
                f'seeds: {seed} is outside [0, {SEED_MAX}] (docs/study.md, "Seeds": JAX would wrap it '
                "onto another seed)",
            )
    counts = Counter(seeds)
    twice = [seed for seed, n in counts.items() if n > 1]
    if twice:
        _fail(where, f"seeds: {twice} given more than once; each seed is one replicate of every cell")
    return seeds


class _ParseError(Exception):
    pass


def _raise(message: str):
    raise _ParseError(message)


def _cell_argv(
    options: dict, defaults: dict, where: str, study_name: str = "abstract", nargs: dict | None = None
) -> list[str]:
    """``miil study`` arguments for the options (flags for true/false options; an option of several
    arguments, ``nargs`` in the parser, as its flag and each value)."""
    argv = [f"--sim={study_name}"]
    for name, value in options.items():
        flag = "--" + name.replace("_", "-")
        if isinstance(defaults[name], bool):
            if not isinstance(value, bool):
                _fail(where, f"{name} is an on/off option: use true or false; got {value!r}")
            if value != defaults[name]:
                if not value:
                    _fail(where, f"{name} is on by default and cannot be turned off")
                argv.append(flag)
        elif isinstance(value, list) and (nargs or {}).get(name) not in (None, "?"):
            argv += [flag, *(_format(v, where, name) for v in value)]
        else:
            argv.append(f"{flag}={_format(value, where, name)}")
    return argv


def _describe(options: dict) -> str:
    return ", ".join(f"{k}={v!r}" for k, v in options.items())


def load_config(path, study_parser, *, ray: str | None = None) -> SweepConfig:
    """Reads and checks a sweep configuration; raises ``SweepError`` naming what is wrong.

    ``study_parser(sim)`` builds ``miil study``'s parser (``studies.cli`` passes its own): each
    cell's arguments are parsed by it and checked by ``sims.abstract.validate_config`` (abstract)
    or by ``studies.physics_study.configs`` (physics, ``studies.sweep.physics_cells.make_cell``; ``ray``, the
    sweep's ``--ray``, refuses what the Ray path cannot run)."""
    path = Path(path)
    try:
        raw = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise SweepError(f"{path}: no such file") from None
    except tomllib.TOMLDecodeError as e:
        raise SweepError(f"{path}: not valid TOML: {e}") from None
    where = str(path)
    unknown = sorted(set(raw) - set(TOP_LEVEL))
    if unknown:
        _fail(where, f"unknown top-level key(s) {unknown}; expected some of {list(TOP_LEVEL)}")
    study_name = raw.get("study")
    if study_name is None:
        _fail(where, f'study is missing: say which study to sweep (study = "abstract"); one of {STUDIES}')
    if study_name in NOT_YET:
        _fail(where, f'study = "{study_name}" is not yet supported by miil sweep; only "abstract" is')
    if study_name not in STUDIES:
        _fail(where, f"study = {study_name!r} is not a study; one of {STUDIES}")

    parser = study_parser(study_name)
    parser.error = _raise  # the parser's messages, as exceptions instead of an exit
    defaults = vars(parser.parse_args([f"--sim={study_name}"]))
    nargs = {action.dest: action.nargs for action in parser._actions}
    physical = study_name == "physics"
    if physical:  # imported only here: the physics study needs MuJoCo
        try:
            from studies.sweep import physics_cells
        except ImportError as e:
            _fail(where, f"study = \"physics\" needs MuJoCo: pip install 'miil-jax[physics]' ({e})")

        settable = physics_cells.settable(defaults)
        why_not = physics_cells.NOT_SETTABLE
    else:
        settable = [name for name in defaults if name in sim.StudyConfig._fields]
        why_not = {}
    base = _normalise(raw.get("base", {}), f"{where} [base]")
    axes = _normalise(raw.get("axes", {}), f"{where} [axes]")
    explicit = raw.get("cells", [])
    if not isinstance(explicit, list):
        _fail(where, "cells must be an array of tables ([[cells]])")
    explicit = [_normalise(c, f"{where} [[cells]] #{i + 1}") for i, c in enumerate(explicit)]

    def check_names(table: dict, what: str):
        for name in table:
            if name not in settable:
                hint = "" if name in defaults else " (not an option of miil study)"
                hint = f" ({why_not[name]})" if name in why_not else hint
                _fail(
                    f"{where} {what}",
                    f"{name!r} is not a study option a sweep can set{hint}; options: {', '.join(settable)}",
                )

    check_names(base, "[base]")
    check_names(axes, "[axes]")
    for i, c in enumerate(explicit):
        check_names(c, f"[[cells]] #{i + 1}")
    for name, values in axes.items():
        if not isinstance(values, list) or not values:
            _fail(f"{where} [axes]", f"{name} must be a non-empty list of values; got {values!r}")
        if name in base:
            _fail(f"{where} [axes]", f"{name} is both in [base] and in [axes]; keep one")
    for name, value in base.items():
        if isinstance(value, list) and name not in LIST_OPTIONS:
            _fail(f"{where} [base]", f"{name} = {value!r} is a list: put the values to sweep in [axes]")

    runner = _normalise(raw.get("sweep", {}), f"{where} [sweep]")
    for key in runner:
        if key not in SWEEP_KEYS:
            _fail(f"{where} [sweep]", f"unknown key {key!r}; expected some of {list(SWEEP_KEYS)}")
        if physical and key in ABSTRACT_ONLY:
            _fail(
                f"{where} [sweep]",
                f"{key} is of abstract sweeps (their batches of cells); a physics cell runs on its own "
                "(its scenes per chunk are the cell option batch)",
            )
    batch_trials = runner.get("batch_trials")
    if batch_trials is not None and (isinstance(batch_trials, bool) or not isinstance(batch_trials, int)):
        _fail(f"{where} [sweep]", f"batch_trials must be a positive integer; got {batch_trials!r}")
    if batch_trials is not None and batch_trials < 1:
        _fail(f"{where} [sweep]", f"batch_trials must be a positive integer; got {batch_trials!r}")
    shard = runner.get("shard", False)
    if not isinstance(shard, bool):
        _fail(f"{where} [sweep]", f"shard must be true or false; got {shard!r}")
    max_cells = runner.get("max_cells", MAX_CELLS)
    if isinstance(max_cells, bool) or not isinstance(max_cells, int) or max_cells < 1:
        _fail(f"{where} [sweep]", f"max_cells must be a positive integer; got {max_cells!r}")
    seeds = _replicate_seeds(runner, f"{where} [sweep]")
    if seeds is not None:
        tables = [("[base]", base), ("[axes]", axes)]
        tables += [(f"[[cells]] #{i + 1}", c) for i, c in enumerate(explicit)]
        for what, table in tables:
            if "seed" in table:
                key = "seeds" if "seeds" in runner else "replicates"
                _fail(
                    f"{where} {what}",
                    f"seed is set here and [sweep] {key} runs every cell once per seed: keep one "
                    "([sweep] seeds are pooled in the summaries; a seed axis is not)",
                )
    size = math.prod(len(v) for v in axes.values()) if axes else (0 if explicit else 1)
    replicas = 1 if seeds is None else len(seeds)
    total = (size + len(explicit)) * replicas
    if total > max_cells:
        lengths = " x ".join(f"{len(v)} {k}" for k, v in axes.items()) or "no axes"
        each = "" if seeds is None else f", each on {replicas:,} seeds"
        _fail(
            where,
            f"the sweep has {total:,} cells (a grid of {lengths}, and {len(explicit)} "
            f"[[cells]]{each}), more than the limit of {max_cells:,}: shorten an axis, or raise the "
            f"limit with max_cells = {total} in [sweep]",
        )
    seeds = None if seeds is None else list(seeds)
    combos = [dict(zip(axes, values, strict=True)) for values in itertools.product(*axes.values())]
    if not axes:  # no grid: the explicit cells alone, or the base as the one cell
        combos = [] if explicit else [{}]

    def make(argv: list[str], label: str):
        """The cell's configuration from its arguments, by the study's own parser and checks."""
        try:
            args = parser.parse_args(argv)
            if physical:
                return physics_cells.make_cell(args, ray)
            cfg = abstract_study.config_from_args(args)
            sim.validate_config(cfg)
            return cfg
        except (_ParseError, ValueError) as e:
            raise SweepError(f"{label}: {e}") from None

    cells = []
    for i, own in enumerate(combos + explicit):
        options = {**base, **own}
        label = f"cell {i} ({_describe(own)})" if own else f"cell {i}"
        argv = _cell_argv(options, defaults, f"{where} {label}", study_name, nargs)
        cfg = make(argv, f"{where} {label}")
        if physical and cfg.args.engine == "auto":  # the command names the engine it ran on
            argv = _cell_argv(
                {**options, "engine": cfg.engine}, defaults, f"{where} {label}", study_name, nargs
            )
            cfg = make(argv, f"{where} {label}")
        cells.append(Cell(i, own, argv, cfg))
    seen = {}
    for cell in cells:
        other = seen.setdefault(_identity(cell.config), cell.cell_id)
        if other != cell.cell_id:
            first = cells[other].options
            differ = sorted(k for k in {*first, *cell.options} if first.get(k) != cell.options.get(k))
            hint = f": they differ only in {', '.join(differ)}, which changes nothing here" if differ else ""
            if physical and "flip" in differ:
                hint += ' (flip is used only with movement = "truth")'
            _fail(
                where, f"cells {other} and {cell.cell_id} are the same study ({shlex.join(cell.argv)}){hint}"
            )
    if seeds is not None:
        cells = _replicated(cells, seeds, make, where)

    figures = _normalise(raw.get("figures", {}), f"{where} [figures]")
    for key in figures:
        if key not in FIGURE_KEYS:
            _fail(f"{where} [figures]", f"unknown key {key!r}; expected some of {list(FIGURE_KEYS)}")
    columns = list(axes) + [name for c in explicit for name in c if name not in axes]
    columns = list(dict.fromkeys(columns)) + ([] if seeds is None else ["seed"])
    for key in ("x", "y"):
        if key in figures and figures[key] not in columns:
            _fail(f"{where} [figures]", f"{key} = {figures[key]!r} is not an axis; axes: {columns}")
    return SweepConfig(study_name, raw, columns, cells, batch_trials, figures, shard, seeds)


def _identity(cfg):
    """What makes two cells the same study: the abstract configuration, or a physics cell's JSON."""
    return cfg if isinstance(cfg, sim.StudyConfig) else cfg.identity


def _config_json(cfg) -> dict:
    """A cell's full configuration as stored in ``cells.config`` (compared on ``--resume``)."""
    return sim.config_dict(cfg, full=True) if isinstance(cfg, sim.StudyConfig) else cfg.config


def _axis(cfg, name: str):
    """A cell's value of an axis column (for physics, the value that took effect)."""
    return getattr(cfg, name) if isinstance(cfg, sim.StudyConfig) else cfg.axis(name)


def _replicated(settings: list[Cell], seeds: list[int], make, where: str) -> list[Cell]:
    """Every setting once per seed, seeds varying fastest (so a setting's replicates are neighbours
    and share its batch key): cell ``s * len(seeds) + r`` is setting ``s`` with ``seeds[r]``, its
    arguments the setting's with ``--seed``, parsed and checked again by the study's own rules
    (``make(argv, label)``)."""
    cells = []
    for setting in settings:
        for r, seed in enumerate(seeds):
            argv = [*setting.argv, f"--seed={seed}"]
            label = f"{where} cell {len(cells)} (setting {setting.cell_id}, seed={seed})"
            cfg = make(argv, label)
            options = {**setting.options, "seed": seed}
            cells.append(Cell(len(cells), options, argv, cfg, setting.cell_id, r))
    return cells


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
        groups.setdefault(sim.batch_key(cell.config), []).append(cell)
    batches = []
    for group in groups.values():
        cfg = group[0].config
        per_batch = max(1, batch_limit(cfg.segments, cfg.trials, batch_trials, accelerator) // cfg.trials)
        chunks = max(math.ceil(len(group) / per_batch), min(slots, len(group)))
        sizes = [len(group) // chunks + (i < len(group) % chunks) for i in range(chunks)]
        starts = np.cumsum([0, *sizes])
        batches += [group[a:b] for a, b in zip(starts[:-1], starts[1:], strict=True)]
    return batches


def _payload(batch: list[Cell], pad_to: int, fault: str | None, shard: bool) -> dict:
    return {
        "cells": [(c.cell_id, sim.config_dict(c.config, full=True)) for c in batch],
        "pad_to": pad_to,
        "fault": fault,
        "shard": shard,
    }


def _config_from_dict(d: dict) -> sim.StudyConfig:
    return sim.StudyConfig(**{**d, "init_theta": tuple(d["init_theta"])})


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
    cfgs = [_config_from_dict(d) for _, d in payload["cells"]]
    padded = cfgs + [cfgs[-1]] * max(0, payload["pad_to"] - len(cfgs))
    timings: dict = {}
    results = sim.run_cells(padded, progress=False, timings=timings, shard=payload.get("shard", False))
    results = results[: len(cfgs)]
    keep = ("informed", "random", "pushed_informed", "pushed_random")
    return {
        "cells": [(i, {k: r[k] for k in keep}) for i, r in zip(ids, results, strict=True)],
        "padded_cells": len(padded),
        "timings": timings,
        "worker": f"{socket.gethostname()}:{os.getpid()}",
        "started_at": started,
        "finished_at": datetime.now(UTC).replace(tzinfo=None),
    }


def _ray_start(address: str) -> bool:
    """``cluster.start``, its missing-Ray error as the sweep's."""
    try:
        return cluster.start(address)
    except cluster.RayMissing as e:
        raise SweepError(str(e)) from None


def _ray_batches(batches, payloads, on_done):
    """Runs the payloads as Ray tasks (``cluster.run_tasks``: one GPU each where the cluster has
    them); calls ``on_done(batch, result)`` as each comes back."""
    _, gpus = cluster.slots()
    cluster.run_tasks(run_batch, payloads, lambda i, result: on_done(batches[i], result), gpus=gpus)


def check_out(out, *, resume: bool = False, overwrite: bool = False) -> Path:
    """Raises ``SweepError`` unless ``out`` can take this sweep (module docstring): a new or empty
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


def _check_memory(config: SweepConfig, ray: bool) -> None:
    """The largest batch of each shape must fit this machine's memory (``study.check_memory``; a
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
    dry_run: bool = False,
) -> dict:
    """Runs the sweep of ``config_path`` into ``out/sweep.duckdb``; returns what it did
    (``cells``, ``computed``, ``skipped``, ``seconds``, ``timings``, ``db``, ``figures``, ``exports``).
    ``dry_run`` checks the configuration and returns the plan (``shapes``: cells per shape) only."""
    start = time.perf_counter()
    if not dry_run:
        out = check_out(out, resume=resume, overwrite=overwrite)
    config = load_config(config_path, study_parser, ray=ray)
    if dry_run:
        _check_memory(config, ray is not None)
        shapes = {}
        for cell in config.cells:
            shapes[cell.shape_key] = shapes.get(cell.shape_key, 0) + 1
        return {
            "cells": len(config.cells),
            "axes": config.axes,
            "shapes": shapes,
            "settings": config.settings,
            "seeds": config.seeds,
        }
    _check_memory(config, ray is not None)  # before the DB, before any compile
    db_path = out / sweep_db.DB_NAME
    if overwrite:
        _replace_folder(out)
    out.mkdir(parents=True, exist_ok=True)
    fault = os.environ.get(FAULT_ENV) or None
    if config.study == "physics":  # the value that took effect in the first cell gives the type
        columns = {name: sweep_db.column_type(_axis(config.cells[0].config, name)) for name in config.axes}
    else:
        columns = {name: sweep_db.column_type(sim.StudyConfig._field_defaults[name]) for name in config.axes}
    cells = {c.cell_id: c for c in config.cells}
    db = sweep_db.SweepDB.open(
        db_path,
        study=config.study,
        config=config.raw,
        cells={i: _config_json(c.config) for i, c in cells.items()},
        axes=columns,
        seeds=config.seeds,
        settings=config.settings,
    )
    timings = {"setup": 0.0, "compile": 0.0, "run": 0.0, "statistics": 0.0, "write": 0.0}
    computed = 0
    finished = False
    try:
        done = db.committed()
        todo = [c for c in config.cells if c.cell_id not in done]
        if config.study == "physics":
            timings["compile"] = None  # inside the set-up and run time of a shape's first cell
            computed = _run_physics(todo, db, config, ray, fault, progress, timings)
        else:
            started_ray = False
            if todo and ray is not None:
                started_ray = _ray_start(ray)
            try:
                if todo and ray is not None:
                    slots, accelerator = cluster.slots()
                else:
                    slots, accelerator = 1, bool(todo) and jax.default_backend() != "cpu"
                batches = plan_batches(todo, slots, config.batch_trials, accelerator)
                sizes = {}
                for b in batches:
                    key = sim.batch_key(b[0].config)
                    sizes[key] = max(sizes.get(key, 0), len(b))
                payloads = [
                    _payload(b, sizes[sim.batch_key(b[0].config)], fault, config.shard) for b in batches
                ]
                from tqdm.auto import tqdm

                bar = tqdm(total=len(todo), desc="sweep", unit="cell", disable=not progress)

                def on_done(batch, result):
                    nonlocal computed
                    for k in ("setup", "compile", "run"):
                        timings[k] += result["timings"].get(k, 0.0)
                    cell_seconds = sum(result["timings"].values()) / len(batch)
                    batch_id = db.next_batch_id()
                    write_seconds = stats_seconds = 0.0
                    for cell_id, arrays in result["cells"]:
                        cell = cells[cell_id]
                        clock = time.perf_counter()
                        rows = cell_rows(arrays)
                        stats_seconds += time.perf_counter() - clock
                        clock = time.perf_counter()
                        db.write_cell(
                            cell_id,
                            setting_id=cell.setting_id,
                            replicate=cell.replicate,
                            axes={name: getattr(cell.config, name) for name in config.axes},
                            config=_config_json(cell.config),
                            argv=shlex.join(["miil", "study", *cell.argv]),
                            shape_key=cell.shape_key,
                            batch_id=batch_id,
                            seconds=cell_seconds,
                            started_at=result["started_at"],
                            finished_at=result["finished_at"],
                            worker=result["worker"],
                            rows=rows,
                        )
                        write_seconds += time.perf_counter() - clock
                        computed += 1
                        bar.update(1)
                        if fault == f"interrupt-after:{computed}":
                            raise KeyboardInterrupt(f"{FAULT_ENV}={fault}")
                        if fault == f"exit-after:{computed}":
                            os._exit(1)
                    timings["statistics"] += stats_seconds
                    timings["write"] += write_seconds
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

                with bar:
                    if ray is None:
                        for batch, payload in zip(batches, payloads, strict=True):
                            bar.set_postfix(shape=batch[0].shape_key, cells=len(batch))
                            on_done(batch, run_batch(payload))
                    else:
                        _ray_batches(batches, payloads, on_done)
            finally:
                cluster.stop(started_ray)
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
        "computed": computed,
        "skipped": len(config.cells) - len(todo),
        "seconds": time.perf_counter() - start,
        "timings": timings,
        "db": str(db_path),
        "figures": [str(p) for p in made],
        "exports": [str(p) for p in exports],
    }


def _run_physics(todo: list[Cell], db, config: SweepConfig, ray, fault, progress: bool, timings: dict) -> int:
    """Runs the physics cells one after another (``studies.sweep.physics_cells.run_cells``), each committed
    in one transaction with its push outcomes and physics facts as it finishes; returns how many."""
    from contextlib import closing

    from tqdm.auto import tqdm

    from studies.sweep import physics_cells

    computed = 0
    bar = tqdm(total=len(todo), desc="sweep", unit="cell", disable=not progress)

    def starting(cell):
        bar.set_postfix(shape=cell.shape_key, cell=cell.cell_id)

    with bar, closing(physics_cells.run_cells(todo, ray, on_start=starting)) as runs:
        for cell, done in runs:
            for k in ("setup", "run"):
                timings[k] += done["timings"][k]
            timings["statistics"] += done["statistics_seconds"]
            batch_id = db.next_batch_id()
            clock = time.perf_counter()
            db.write_cell(
                cell.cell_id,
                setting_id=cell.setting_id,
                replicate=cell.replicate,
                axes={name: _axis(cell.config, name) for name in config.axes},
                config=_config_json(cell.config),
                argv=shlex.join(["miil", "study", *cell.argv]),
                shape_key=cell.shape_key,
                batch_id=batch_id,
                seconds=done["seconds"],
                started_at=done["started_at"],
                finished_at=done["finished_at"],
                worker=done["worker"],
                rows=done["rows"],
                extra=done["extra"],
            )
            write_seconds = time.perf_counter() - clock
            timings["write"] += write_seconds
            computed += 1
            bar.update(1)
            if fault == f"interrupt-after:{computed}":
                raise KeyboardInterrupt(f"{FAULT_ENV}={fault}")
            if fault == f"exit-after:{computed}":
                os._exit(1)
            db.write_batch(
                batch_id,
                shape_key=cell.shape_key,
                cells=1,
                padded_cells=1,
                trials_per_cell=cell.config.args.trials,
                timings={**done["timings"], "compile": None},
                statistics_seconds=done["statistics_seconds"],
                write_seconds=write_seconds,
                worker=done["worker"],
                started_at=done["started_at"],
                finished_at=done["finished_at"],
            )
    return computed


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("config", help="the sweep's configuration (TOML; docs/sweeps.md)")
    parser.add_argument(
        "--out", help="folder of sweep.duckdb, figures and exports (required unless --dry-run)"
    )
    parser.add_argument(
        "--ray",
        metavar="auto|ADDRESS",
        help="run batches as Ray tasks: auto (a running cluster, else a local one) or a cluster address",
    )
    parser.add_argument("--resume", action="store_true", help="finish a sweep in --out: skip committed cells")
    parser.add_argument(
        "--overwrite", action="store_true", help="delete what --out holds and start the sweep again"
    )
    parser.add_argument("--export", choices=("parquet", "csv"), help="also write every table next to the DB")
    parser.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    parser.add_argument(
        "--dry-run", action="store_true", help="check the configuration, print the cells; run nothing"
    )
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")


def main(argv: list[str], study_parser) -> int:
    """``miil sweep``; ``study_parser(sim)`` is ``miil study``'s parser (from ``studies.cli``)."""
    parser = argparse.ArgumentParser(
        prog="miil sweep",
        description=__doc__.strip().splitlines()[0],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    add_arguments(parser)
    args = parser.parse_args(argv)
    if args.out is None and not args.dry_run:
        parser.error("--out DIR is required (the folder of sweep.duckdb)")
    try:
        done = run_sweep(
            args.config,
            args.out,
            study_parser,
            ray=args.ray,
            resume=args.resume,
            overwrite=args.overwrite,
            export=args.export,
            progress=not args.no_progress,
            figures=not args.no_figures,
            dry_run=args.dry_run,
        )
    except (SweepError, sweep_db.SweepDBError) as e:
        parser.error(str(e))
    except (OSError, duckdb.Error) as e:  # a full disk, a file-size limit, a folder gone
        kept = f"; the cells committed before are kept in {Path(args.out) / sweep_db.DB_NAME}"
        if isinstance(e, outputs.WriteError):
            what = str(e)
        elif isinstance(e, OSError):
            what = f"{e.filename}: {e.strerror or e}" if e.filename else str(e)
        else:
            what = f"cannot write {Path(args.out) / sweep_db.DB_NAME}: {e}"
        what = " ".join(what.split())
        print(f"miil sweep: error: {what}{kept} (--resume finishes the sweep)", file=sys.stderr)
        return 1
    except KeyboardInterrupt as e:
        signum = getattr(e, "signum", signal.SIGINT)
        word = "interrupted" if signum == signal.SIGINT else "terminated"
        where = (
            "nothing was written"
            if args.out is None
            else f"the cells committed so far are in {Path(args.out) / sweep_db.DB_NAME} "
            "(--resume finishes the sweep)"
        )
        print(f"\nmiil sweep: {word}; {where}", file=sys.stderr)
        return 128 + signum
    if args.dry_run:
        print(f"{args.config}: {done['cells']} cells over axes {', '.join(done['axes']) or '(none)'}")
        if done["seeds"]:
            seeds = done["seeds"]
            listed = ", ".join(map(str, seeds)) if len(seeds) <= 10 else f"{seeds[0]}, ..., {seeds[-1]}"
            print(f"  {done['settings']} settings, each on {len(seeds)} seeds ({listed})")
        for shape, count in done["shapes"].items():
            print(f"  {shape}: {count} cells")
        return 0
    t = done["timings"]
    print(
        f"wrote {done['db']}: {done['cells']} cells ({done['computed']} computed, {done['skipped']} already "
        f"there) in {done['seconds']:.1f} s"
    )
    if done["computed"]:
        print(
            "time: "
            + ", ".join(
                f"{k} {t[k]:.1f} s" if t[k] is not None else f"{k} (in setup and run)"
                for k in ("setup", "compile", "run", "statistics", "write")
            )
            + (" (summed over workers)" if args.ray else "")
        )
    for path in done["figures"] + done["exports"]:
        print(f"wrote {path}")
    return 0
