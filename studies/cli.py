"""The ``miil`` command line.

    miil study [--sim abstract|physics] [options]   the paper's study (Fig. 5/6, t-test)
    miil validate [options]                         approximation vs exact inference
    miil view [options]                             PNGs of a simulated scene
    miil diagnose RESULTS [...]                     where a physics study's pushes went
    miil live --robot sim|ros [--arm pa10|ur5e|panda] the planner driving an arm, one push at a time
    miil bridge [--host --port --arm]               the simulated arm served over rosbridge
    miil sweep CONFIG.toml --out DIR [--ray auto]   many abstract studies into one DuckDB file

Each command writes its results (CSV, NPZ, JSON, PNG) to ``--out`` and prints the
summary's headline to standard output. ``--out`` appears complete or not at all: the results are
written to a hidden folder beside it and renamed into place at the end; an existing non-empty
``--out`` needs ``--overwrite`` (``studies.results.outputs``). A file that cannot be written is one line
naming it and the cause, exit code 1.

Signals (``main()`` as the process's entry point, ``miil`` or ``python -m studies.cli``): from the
first line of ``main``, Ctrl-C (SIGINT) and SIGTERM during start-up (imports, parsing) exit at once
with one line and nothing written; while a command runs they stop it with one line saying what was
kept, exit code 130 (SIGINT) or 143 (SIGTERM). Once the outputs are safe the process leaves with
``os._exit``: interrupted, JAX can still have computations in flight on XLA's threads, and the
interpreter's shutdown under them crashed (a segmentation fault, exit -11, in about 1 try in 3).
``miil live`` and ``miil bridge`` handle their signals themselves. With ``main(argv)`` (a list, as
tests call it) no handler is installed and nothing exits: the exit code is returned.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import time

__all__ = ["main"]


# Only the standard library above: a Ctrl-C while numpy or JAX is being imported is start-up.
PAUSE_ENV = "MIIL_TEST_PAUSE_AT"  # outputs.PAUSE_ENV: with it set, "miil: phase start" once handled

# Command -> module of `studies`. Imported when the command runs (the physics ones need MuJoCo,
# which a user of the abstract study may not have installed); the import contract in
# pyproject.toml still sees these dependencies, since they are plain imports in `_module`.
SIMS = ("abstract", "physics")
COMMANDS = ("validate", "view", "diagnose", "live", "bridge", "sweep")
WRITERS = ("study", "validate", "view")  # commands whose --out is written all or nothing
OWN_SIGNALS = ("live", "bridge")  # commands that handle SIGINT themselves


def _module(name: str):
    """The `studies` module that runs `name` (a study or a command)."""
    if name == "abstract":
        from studies import abstract_study as module
    elif name == "physics":
        from studies import physics_study as module
    elif name == "validate":
        from studies import validate as module
    elif name == "view":
        from studies import view as module
    elif name == "diagnose":
        from studies import diagnose as module
    elif name == "live":
        from studies import live as module
    else:
        raise KeyError(name)
    return module


def _study_parser(sim: str) -> argparse.ArgumentParser:
    from studies import options, seeds

    parser = argparse.ArgumentParser(
        prog="miil study",
        description=(
            "Paired trials of maximally informative vs uniformly random pushes "
            "(van Hoof et al. 2012, section IV). Writes curves.csv, curves.npz, summary.json "
            "and errors.png to --out."
        ),
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    parser.add_argument(
        "--sim",
        choices=sorted(SIMS),
        default="abstract",
        help="abstract: the paper's bit-flip simulation; physics: a simulated PA-10 arm and camera (MuJoCo)",
    )
    parser.add_argument("--trials", type=int, default=100, help="paired trials per policy")
    parser.add_argument("--actions", type=int, default=30, help="pushes per trial")
    parser.add_argument("--objects", type=int, default=8, help="objects per scene")
    parser.add_argument("--segments", type=int, default=60, help="segments per scene (K)")
    options.add_flip(parser, extra="; physics: used only with --movement truth" if sim == "physics" else "")
    parser.add_argument(
        "--seed", type=seeds.seed, default=0,
        help=f"random seed (scenes, noise, tie-breaking), an integer in [0, {seeds.SEED_MAX}]",
    )  # fmt: skip
    options.add_out(parser, f"results/study-{sim}")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    options.add_success_weighted(parser)
    options.add_learning(parser)
    _module(sim).add_arguments(parser)
    return parser


def _print_headline(summary: dict, out: str, seconds: float) -> None:
    t = summary.get("paired_ttest", {})
    final = summary.get("final_error", {})
    print(f"wrote {out} in {seconds:.1f} s")
    if final:
        print(
            "final average error per edge: "
            + ", ".join(f"{p} {v:.4g}" for p, v in final.items() if v is not None)
        )
    if t.get("t") is not None:
        print(
            f"paired t-test, {t['random_actions']} random vs {t['informed_actions']} informed actions: "
            f"t({t['df']}) = {t['t']:.3f}, p = {t['p']:.3g}"
        )
    for line in _observation_lines(summary.get("paper_observations")):
        print(line)


def _observation_lines(obs: dict | None) -> list[str]:
    """One line per observation of the paper's simulated study: whether it holds, on what."""
    if not obs:
        return []
    word = {True: "holds", False: "does not hold", None: "not testable"}
    first, second = obs["random_ahead_early"], obs["informed_beats_more_random"]
    lines = []
    if first["holds"] is None:
        lines.append(f"paper's observation 1, random slightly ahead early: not testable ({first['why']})")
    else:
        at = first["random_lower_p_below_alpha"]
        where = f"significantly at action {', '.join(map(str, at))}" if at else "at no action significantly"
        lines.append(
            f"paper's observation 1, random slightly ahead early: {word[first['holds']]} (informed minus "
            f"random over actions {first['actions'][0]}-{first['actions'][-1]}: "
            f"{first['mean_difference']:+.4f}, {where})"
        )
    r, i = second["random_actions"], second["informed_actions"]
    if second["holds"] is None:
        lines.append(f"paper's observation 2, {i} informed beat {r} random: not testable")
    else:
        lines.append(
            f"paper's observation 2, {i} informed beat {r} random: {word[second['holds']]} "
            f"(t = {second['t']:+.2f}, p = {second['p']:.3g}; the paper: t(99) = -2.3)"
        )
    return lines


def _leave(signum, frame) -> None:
    """SIGINT or SIGTERM before a command runs (or after it is done): nothing written, leave now."""
    word = "interrupted" if signum == signal.SIGINT else "terminated"
    os.write(2, f"\nmiil: {word} while starting; nothing written\n".encode())
    os._exit(128 + signum)


def main(argv: list[str] | None = None) -> int:
    """``miil``. ``argv`` None: this is the process (module docstring, "Signals")."""
    if argv is not None:
        return _main(list(argv), process=False)
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, _leave)
    if os.environ.get(PAUSE_ENV) is not None:
        print("miil: phase start", file=sys.stderr, flush=True)
    try:
        code = _main(sys.argv[1:], process=True)
    finally:  # done or refused: a late signal changes nothing
        for s in (signal.SIGINT, signal.SIGTERM):
            signal.signal(s, signal.SIG_IGN)
    if code >= 128:  # interrupted; the outputs are safe: leave before the interpreter's shutdown
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    return code


def _main(argv: list[str], process: bool) -> int:
    commands = ["study", *COMMANDS]
    if not argv or argv[0] in ("-h", "--help"):
        print(__doc__.strip())
        print("\nRun `miil COMMAND --help` for a command's options.")
        return 0
    command, rest = argv[0], argv[1:]
    if command not in commands:
        print(f"miil: unknown command {command!r}; choose one of {', '.join(commands)}", file=sys.stderr)
        return 2
    from studies import seeds
    from studies.results import outputs

    if command in OWN_SIGNALS:
        _check_seed_option(f"miil {command}", rest)
        if process:  # as Python has them: the command installs its own
            signal.signal(signal.SIGINT, signal.default_int_handler)
            signal.signal(signal.SIGTERM, signal.SIG_DFL)
    if command == "bridge":  # a server: its own parser, runs until interrupted
        from studies import bridge

        return bridge.main(rest)
    if command == "sweep":  # many studies, each cell parsed by the study's parser (docs/sweeps.md)
        from studies import sweep

        with outputs.interruptible():
            return sweep.main(rest, _study_parser)
    if command == "study":
        pre = argparse.ArgumentParser(add_help=False)
        pre.add_argument("--sim", choices=sorted(SIMS), default="abstract")
        known, _ = pre.parse_known_args(rest)
        parser = _study_parser(known.sim)
        module = _module(known.sim)
    else:
        module = _module(command)
        parser = argparse.ArgumentParser(
            prog=f"miil {command}",
            description=module.__doc__.strip().splitlines()[0],
            formatter_class=argparse.ArgumentDefaultsHelpFormatter,
        )
        module.add_arguments(parser)
    args = parser.parse_args(rest)
    if getattr(args, "seed", None) is not None:
        try:
            seeds.check_seed(args.seed)
        except ValueError as e:
            parser.error(str(e))
    start = time.perf_counter()
    if command in OWN_SIGNALS:
        try:
            summary = module.run(args)
        except ValueError as e:
            parser.error(str(e))
    else:
        try:
            with outputs.interruptible():
                summary = module.run(args)
        except ValueError as e:
            parser.error(str(e))
        except OSError as e:  # a file that cannot be written (outputs.WriteError) or read
            print(f"{parser.prog}: error: {_os_error(e)}", file=sys.stderr)
            return 1
        except KeyboardInterrupt as e:
            signum = getattr(e, "signum", signal.SIGINT)
            word = "interrupted" if signum == signal.SIGINT else "terminated"
            where = _left_in(args.out) if command in WRITERS else "nothing half-written"
            print(f"\n{parser.prog}: {word}; {where}", file=sys.stderr)
            return 128 + signum
    if isinstance(summary, dict):
        _print_headline(summary, args.out, time.perf_counter() - start)
        if getattr(args, "json", False):
            print(json.dumps(summary, indent=2, allow_nan=False))
    return 0


def _check_seed_option(prog: str, rest: list[str]) -> None:
    """``--seed`` of a command whose parser is its own (``bridge``), checked before it runs."""
    from studies import seeds

    pre = argparse.ArgumentParser(prog=prog, add_help=False)
    pre.add_argument("--seed", type=seeds.seed)
    pre.parse_known_args(rest)  # exits 2 naming the seed when it is out of range


def _os_error(e: OSError) -> str:
    """One line: the file (when the error names one) and the cause."""
    from studies.results import outputs

    if isinstance(e, outputs.WriteError):
        return str(e)
    reason = " ".join(str(e.strerror or e).split())
    return f"{e.filename}: {reason}" if e.filename else reason


def _left_in(out: str) -> str:
    """What an interrupted command left: nothing half-written, maybe a checkpoint to resume."""
    from studies.results import outputs

    partial = outputs.partial_dir(out)
    try:
        manifest = outputs.read_checkpoint_manifest(partial / outputs.CHECKPOINT)
    except outputs.OutputError:
        return f"nothing half-written to {out}; {partial} holds a damaged checkpoint"
    if manifest is None:
        return f"nothing half-written to {out}"
    return f"nothing half-written to {out}; {partial} holds a checkpoint (--resume continues)"


if __name__ == "__main__":
    raise SystemExit(main())
