"""A sweep's configuration: the TOML file read, checked and turned into cells (docs/sweeps.md).

``load_config`` reads the ``study``, ``[base]``, ``[axes]``, ``[[cells]]``, ``[sweep]`` and
``[figures]`` tables; every cell becomes ``miil study`` arguments (``Cell.argv``) parsed by the
study's own parser and checked by its own rules, so a cell's numbers are those of ``miil study`` run
alone with them. Replicates (``[sweep] seeds`` or ``replicates``) make one cell per seed of every
setting. Raises ``SweepError`` naming what is wrong, before anything runs.
"""

from __future__ import annotations

import argparse
import itertools
import math
import shlex
import tomllib
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

from miil_jax.learning import Learning
from sims import abstract
from studies import abstract_study
from studies.options import LEARNING_OPTIONS, learning_option
from studies.results.sweep_db import SweepError
from studies.seeds import SEED_MAX

__all__ = ["MAX_CELLS", "Cell", "SweepConfig", "axis_value", "config_json", "load_config"]


STUDIES = ("abstract", "physics")
NOT_YET = ("validate",)
ABSTRACT_ONLY = ("batch_trials", "shard")  # [sweep] keys of abstract batches, refused for physics
LIST_OPTIONS = ("init_theta", "ttest")  # options whose one value is a list
TOP_LEVEL = ("study", "base", "axes", "cells", "sweep", "figures")
SWEEP_KEYS = ("batch_trials", "shard", "max_cells", "seeds", "replicates")
MAX_CELLS = 10_000  # cells a configuration may give unless its [sweep] max_cells raises the limit
FIGURE_KEYS = ("x", "y", "action", "informed")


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
    config: abstract.StudyConfig  # a physics cell's: studies.sweep.physics_cells.PhysicsCell
    setting: int | None = None
    replicate: int = 0

    @property
    def setting_id(self) -> int:
        """The setting's id, shared by the replicates (seeds) of one setting; without replicates, the
        cell's own id."""
        return self.cell_id if self.setting is None else self.setting

    @property
    def shape_key(self) -> str:
        """The compiled shape the cell needs: cells with the same key run in one batch."""
        if not isinstance(self.config, abstract.StudyConfig):  # a physics cell
            return self.config.shape_key
        trials, segments, actions, learning, weighted = abstract.batch_key(self.config)
        prior = "ml" if learning.prior == "ml" else f"{learning.prior}{learning.prior_strength:g}"
        parts = [
            f"T{trials}",
            f"K{segments}",
            f"A{actions}",
            prior,
            "warm" if learning.warm_start else "restart",
        ]
        # The rest of the compiled learning where it is not the default's.
        default = Learning()
        parts += [learning.method] * (learning.method != default.method)
        parts += [f"pi_{learning.pi_update}"] * (learning.pi_update != default.pi_update)
        parts += [f"labels_{learning.labels}"] * (learning.labels != default.labels)
        parts += [f"tol{learning.tol:g}"] * (learning.tol != default.tol)
        return "-".join(parts + ["sw"] * weighted)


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
    sweep's ``--ray``, refuses what the Ray path cannot run). The checks, in order: the file and its
    study (``_read``), the option tables (``_tables``), ``[sweep]`` (``_runner``), the number of
    cells (``_check_size``), every cell (``_cells``), no two the same (``_check_distinct``), the
    replicates (``_replicated``), ``[figures]`` (``_figures``)."""
    raw, where = _read(Path(path))
    study = _study(raw["study"], study_parser, ray, where)
    base, axes, explicit = _tables(raw, where, study)
    runner = _runner(raw, where, study.physical)
    if runner.seeds is not None:
        _check_no_seed(
            base, axes, explicit, "replicates" if isinstance(runner.seeds, range) else "seeds", where
        )
    _check_size(axes, explicit, runner.seeds, runner.max_cells, where)
    seeds = None if runner.seeds is None else list(runner.seeds)
    cells = _cells(study, base, axes, explicit, where)
    _check_distinct(cells, where, study.physical)
    if seeds is not None:
        cells = _replicated(cells, seeds, study.make, where)
    columns = list(axes) + [name for c in explicit for name in c if name not in axes]
    columns = list(dict.fromkeys(columns)) + ([] if seeds is None else ["seed"])
    figures = _figures(raw, where, columns)
    return SweepConfig(study.name, raw, columns, cells, runner.batch_trials, figures, runner.shard, seeds)


def _read(path: Path) -> tuple[dict, str]:
    """The TOML as read and where it came from (for messages); its top-level keys and its study
    checked."""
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
    return raw, where


@dataclass(frozen=True)
class _Study:
    """The swept study as its own parser has it: the parser (its errors raised, not exiting), its
    defaults and ``nargs`` by option, the options a cell may set (and why the others not), and the
    sweep's ``--ray``. ``argv`` makes a cell's ``miil study`` arguments, ``make`` its configuration."""

    name: str
    parser: argparse.ArgumentParser
    defaults: dict
    nargs: dict
    settable: list[str]
    why_not: dict
    ray: str | None

    @property
    def physical(self) -> bool:
        return self.name == "physics"

    def check_names(self, table: dict, where: str) -> None:
        """Refuses an option a cell cannot set, saying why (not an option, or set elsewhere)."""
        for name in table:
            if name not in self.settable:
                hint = "" if name in self.defaults else " (not an option of miil study)"
                hint = f" ({self.why_not[name]})" if name in self.why_not else hint
                options = ", ".join(self.settable)
                _fail(where, f"{name!r} is not a study option a sweep can set{hint}; options: {options}")

    def argv(self, options: dict, where: str) -> list[str]:
        return _cell_argv(options, self.defaults, where, self.name, self.nargs)

    def make(self, argv: list[str], label: str):
        """The cell's configuration from its arguments, by the study's own parser and checks."""
        try:
            args = self.parser.parse_args(argv)
            if self.physical:
                from studies.sweep import physics_cells

                return physics_cells.make_cell(args, self.ray)
            cfg = abstract_study.config_from_args(args)
            abstract.validate_config(cfg)
            return cfg
        except (_ParseError, ValueError) as e:
            raise SweepError(f"{label}: {e}") from None


def _study(name: str, study_parser, ray: str | None, where: str) -> _Study:
    """``study_parser(name)`` read into a ``_Study`` (a physics study's cells need MuJoCo)."""
    parser = study_parser(name)
    parser.error = _raise  # the parser's messages, as exceptions instead of an exit
    defaults = vars(parser.parse_args([f"--sim={name}"]))
    nargs = {action.dest: action.nargs for action in parser._actions}
    if name == "physics":  # imported only here: the physics study needs MuJoCo
        try:
            from studies.sweep import physics_cells
        except ImportError as e:
            _fail(where, f"study = \"physics\" needs MuJoCo: pip install 'miil-jax[physics]' ({e})")
        settable, why_not = physics_cells.settable(defaults), physics_cells.NOT_SETTABLE
    else:
        settable = [name for name in defaults if name in (*abstract.StudyConfig._fields, *LEARNING_OPTIONS)]
        why_not = {}
    return _Study(name, parser, defaults, nargs, settable, why_not, ray)


def _tables(raw: dict, where: str, study: _Study) -> tuple[dict, dict, list[dict]]:
    """``[base]``, ``[axes]`` and ``[[cells]]``, their keys normalised (dashes as underscores) and
    checked: options a cell can set; every axis a non-empty list, not also in ``[base]``; a list in
    ``[base]`` only for an option whose one value is a list."""
    base = _normalise(raw.get("base", {}), f"{where} [base]")
    axes = _normalise(raw.get("axes", {}), f"{where} [axes]")
    explicit = raw.get("cells", [])
    if not isinstance(explicit, list):
        _fail(where, "cells must be an array of tables ([[cells]])")
    explicit = [_normalise(c, f"{where} [[cells]] #{i + 1}") for i, c in enumerate(explicit)]
    study.check_names(base, f"{where} [base]")
    study.check_names(axes, f"{where} [axes]")
    for i, c in enumerate(explicit):
        study.check_names(c, f"{where} [[cells]] #{i + 1}")
    for name, values in axes.items():
        if not isinstance(values, list) or not values:
            _fail(f"{where} [axes]", f"{name} must be a non-empty list of values; got {values!r}")
        if name in base:
            _fail(f"{where} [axes]", f"{name} is both in [base] and in [axes]; keep one")
    for name, value in base.items():
        if isinstance(value, list) and name not in LIST_OPTIONS:
            _fail(f"{where} [base]", f"{name} = {value!r} is a list: put the values to sweep in [axes]")
    return base, axes, explicit


class _Runner(NamedTuple):
    """``[sweep]``, checked: trials per batch (None: ``plan.batch_limit``'s), sharding, the cell
    limit and the replicate seeds (None: not replicated; a ``range`` for ``replicates = N``)."""

    batch_trials: int | None
    shard: bool
    max_cells: int
    seeds: list[int] | range | None


def _runner(raw: dict, where: str, physical: bool) -> _Runner:
    where = f"{where} [sweep]"
    runner = _normalise(raw.get("sweep", {}), where)
    for key in runner:
        if key not in SWEEP_KEYS:
            _fail(where, f"unknown key {key!r}; expected some of {list(SWEEP_KEYS)}")
        if physical and key in ABSTRACT_ONLY:
            _fail(
                where,
                f"{key} is of abstract sweeps (their batches of cells); a physics cell runs on its own "
                "(its scenes per chunk are the cell option batch)",
            )
    batch_trials = runner.get("batch_trials")
    if batch_trials is not None and (isinstance(batch_trials, bool) or not isinstance(batch_trials, int)):
        _fail(where, f"batch_trials must be a positive integer; got {batch_trials!r}")
    if batch_trials is not None and batch_trials < 1:
        _fail(where, f"batch_trials must be a positive integer; got {batch_trials!r}")
    shard = runner.get("shard", False)
    if not isinstance(shard, bool):
        _fail(where, f"shard must be true or false; got {shard!r}")
    max_cells = runner.get("max_cells", MAX_CELLS)
    if isinstance(max_cells, bool) or not isinstance(max_cells, int) or max_cells < 1:
        _fail(where, f"max_cells must be a positive integer; got {max_cells!r}")
    return _Runner(batch_trials, shard, max_cells, _replicate_seeds(runner, where))


def _check_no_seed(base: dict, axes: dict, explicit: list[dict], key: str, where: str) -> None:
    """A replicated sweep (``[sweep] seeds`` or ``replicates``, named by ``key``) sets no seed itself."""
    tables = [
        ("[base]", base),
        ("[axes]", axes),
        *((f"[[cells]] #{i + 1}", c) for i, c in enumerate(explicit)),
    ]
    for what, table in tables:
        if "seed" in table:
            _fail(
                f"{where} {what}",
                f"seed is set here and [sweep] {key} runs every cell once per seed: keep one "
                "([sweep] seeds are pooled in the summaries; a seed axis is not)",
            )


def _check_size(axes: dict, explicit: list[dict], seeds, max_cells: int, where: str) -> None:
    """Refuses more than ``max_cells`` cells, counted from the axes' lengths before any is built."""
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


def _cells(study: _Study, base: dict, axes: dict, explicit: list[dict], where: str) -> list[Cell]:
    """The grid of ``[axes]`` (the last axis varying fastest), then ``[[cells]]``, each over
    ``[base]``; without axes the explicit cells alone, or the base as the one cell. A physics cell
    of ``engine = "auto"`` gets the engine it resolved to in its arguments."""
    combos = [dict(zip(axes, values, strict=True)) for values in itertools.product(*axes.values())]
    if not axes:
        combos = [] if explicit else [{}]
    cells = []
    for i, own in enumerate(combos + explicit):
        options = {**base, **own}
        label = f"{where} cell {i} ({_describe(own)})" if own else f"{where} cell {i}"
        argv = study.argv(options, label)
        cfg = study.make(argv, label)
        if study.physical and cfg.options.engine == "auto":  # the command names the engine it ran on
            argv = study.argv({**options, "engine": cfg.engine}, label)
            cfg = study.make(argv, label)
        cells.append(Cell(i, own, argv, cfg))
    return cells


def _check_distinct(cells: list[Cell], where: str, physical: bool) -> None:
    """Refuses two cells of the same study, naming the options they differ in (to no effect)."""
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


def _figures(raw: dict, where: str, columns: list[str]) -> dict:
    """``[figures]``, checked: its keys, and ``x`` and ``y`` among the sweep's columns."""
    figures = _normalise(raw.get("figures", {}), f"{where} [figures]")
    for key in figures:
        if key not in FIGURE_KEYS:
            _fail(f"{where} [figures]", f"unknown key {key!r}; expected some of {list(FIGURE_KEYS)}")
    for key in ("x", "y"):
        if key in figures and figures[key] not in columns:
            _fail(f"{where} [figures]", f"{key} = {figures[key]!r} is not an axis; axes: {columns}")
    return figures


def _identity(cfg):
    """What makes two cells the same study: the abstract configuration, or a physics cell's JSON."""
    return cfg if isinstance(cfg, abstract.StudyConfig) else cfg.identity


def config_json(cfg) -> dict:
    """A cell's full configuration as stored in ``cells.config`` (compared on ``--resume``)."""
    return abstract.config_dict(cfg) if isinstance(cfg, abstract.StudyConfig) else cfg.config


def axis_value(cfg, name: str):
    """A cell's value of an axis column (for physics, the value that took effect)."""
    if not isinstance(cfg, abstract.StudyConfig):
        return cfg.axis(name)
    if name in LEARNING_OPTIONS and name != "warmup":
        return learning_option(cfg.learning, name)
    return getattr(cfg, name)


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
