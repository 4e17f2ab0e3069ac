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
import signal
import sys
from pathlib import Path

import duckdb

from studies.results import outputs, sweep_db
from studies.results.sweep_db import SweepError
from studies.sweep.plan import SweepPlan, plan_sweep
from studies.sweep.run import run_sweep

__all__ = ["add_arguments", "main"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """``miil sweep``'s options on ``parser``."""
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
        if args.dry_run:
            return _print_plan(args.config, plan_sweep(args.config, study_parser, ray=args.ray))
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
    return _print_done(done, args.ray)


def _print_done(done: dict, ray: str | None) -> int:
    """The run's lines: the DB and its cells, the time by phase, the files written."""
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
            + (" (summed over workers)" if ray else "")
        )
    for path in done["figures"] + done["exports"]:
        print(f"wrote {path}")
    return 0


def _print_plan(config, plan: SweepPlan) -> int:
    """``--dry-run``'s lines: the cells and axes, the settings and seeds, the cells per shape."""
    print(f"{config}: {plan.cells} cells over axes {', '.join(plan.axes) or '(none)'}")
    if plan.seeds:
        seeds = plan.seeds
        listed = ", ".join(map(str, seeds)) if len(seeds) <= 10 else f"{seeds[0]}, ..., {seeds[-1]}"
        print(f"  {plan.settings} settings, each on {len(seeds)} seeds ({listed})")
    for shape, count in plan.shapes.items():
        print(f"  {shape}: {count} cells")
    return 0
