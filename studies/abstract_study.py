"""``miil study --sim abstract``: the paper's simulated study (section IV-B, Fig. 6)."""

from __future__ import annotations

import argparse
import math

from miil_jax.planner import POLICIES
from sims import abstract
from sims.physics.memory import memory_available  # one probe of free memory for both studies
from studies import options
from studies.results import curves, outputs, report

__all__ = [
    "BYTES_PER_TRIAL_EDGE", "add_arguments", "check_memory", "config_from_args", "memory_available",
    "memory_needed", "run",
]  # fmt: skip

# Memory of the compiled study step per trial and ordered pair of segments (K^2), both policies:
# its arguments (two policies' states, 16 K^2 bytes each), outputs (the same) and temporaries. XLA's
# own count (``memory_analysis`` of the compiled step) was 93-97 bytes on CPU for K = 64..512 with plain
# EM, 106-108 for K = 48 and 96 with the default learning (SQUAREM keeps more iterates), 124-128
# with the edge-list refit of issue 36 (571,528 and 3,533,772 bytes for 2 x 48 and 3 x 96);
# tests/test_abstract_study.py checks the estimate against it.
BYTES_PER_TRIAL_EDGE = 132


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of the abstract study beyond the common ones of ``miil study`` (the learning options
    are common: ``studies.options.add_learning``)."""
    parser.add_argument(
        "--stuck",
        type=float,
        default=0.0,
        help="fraction of segments whose pushes fail (nothing moves), as pushes fail in the physics study",
    )
    parser.add_argument(
        "--stuck-by",
        choices=("segment", "object"),
        default="segment",
        help="with --stuck: draw stuck segments one by one, or stuck objects (all their segments)",
    )


def config_from_args(args: argparse.Namespace) -> abstract.StudyConfig:
    """The ``sims.abstract.StudyConfig`` of ``miil study``'s parsed options."""
    return abstract.StudyConfig(
        trials=args.trials,
        actions=args.actions,
        objects=args.objects,
        segments=args.segments,
        flip=args.flip,
        seed=args.seed,
        warmup=args.warmup,
        stuck=args.stuck,
        stuck_by=args.stuck_by,
        success_weighted=args.success_weighted,
        learning=options.learning_of(args),
    )


def memory_needed(segments: int, trials: int) -> int:
    """Bytes the study step needs for a batch of ``trials`` trials of ``segments`` segments."""
    return BYTES_PER_TRIAL_EDGE * int(trials) * int(segments) ** 2


def _gib(n: float) -> str:
    return f"{n / 2**30:.3g} GiB"


def check_memory(segments: int, trials: int, *, batch: str = "trials") -> int:
    """Raises ``ValueError`` when a batch of ``trials`` trials of ``segments`` segments needs more
    memory than ``memory_available``, saying what fits; ``batch`` names what sets the batch's trials
    (``--trials``, or a sweep's ``[sweep] batch_trials``). Returns the bytes needed."""
    need = memory_needed(segments, trials)
    have, where = memory_available()
    if have is None or need <= have:
        return need
    fit_trials = have // (BYTES_PER_TRIAL_EDGE * segments**2)
    fit_segments = math.isqrt(max(0, have // (BYTES_PER_TRIAL_EDGE * trials)))
    fits = [f"segments <= {fit_segments} at {trials} trials" if fit_segments >= 2 else None]
    fits.append(f"{batch} <= {fit_trials} at {segments} segments" if fit_trials >= 1 else None)
    fits = [f for f in fits if f] or ["nothing at these sizes"]
    raise ValueError(
        f"{segments} segments x {trials} trials need about {_gib(need)} ({BYTES_PER_TRIAL_EDGE} bytes per "
        f"trial and pair of segments); {where} has {_gib(have)}: what fits is {' or '.join(fits)}"
    )


def run(args: argparse.Namespace) -> dict:
    """Runs the study and writes its outputs to ``args.out`` (all or nothing, ``studies.results.outputs``);
    returns the summary. Checks the memory the study needs (``check_memory``) before compiling."""
    cfg = config_from_args(args)
    abstract.validate_config(cfg)
    check_memory(cfg.segments, cfg.trials, batch="--trials")
    with outputs.output_dir(args.out, args.overwrite) as work:
        result = abstract.run_cells([cfg], progress=not args.no_progress, timings=_Phases())[0]
        return _write(work, cfg, result)  # phase "write" is in report.write_study_outputs


class _Phases(dict):
    """``run_cells``' timings dict, which marks the phases (``outputs.phase``) as they end: its
    ``setup`` seconds are stored when compiling starts, its ``compile`` seconds when running does."""

    def __setitem__(self, key, value):
        super().__setitem__(key, value)
        if key in ("setup", "compile"):
            outputs.phase("compile" if key == "setup" else "run")


def _write(work, cfg: abstract.StudyConfig, result: dict) -> dict:
    return report.write_study_outputs(
        work,
        result,
        {"sim": "abstract", **abstract.config_dict(cfg)},
        title=f"abstract simulation: {cfg.objects} objects, {cfg.segments} segments, flip {cfg.flip}"
        + (
            f", {cfg.stuck:.0%} {'objects' if cfg.stuck_by == 'object' else 'segments'} stuck"
            if cfg.stuck
            else ""
        ),
        extra_arrays={name: result[name] for name in curves.ABSTRACT},
        extra_summary={
            "learning": report.learning_report(
                result,
                converged={p: result[f"converged_{p}"] for p in POLICIES},
                em_steps={p: result[f"em_steps_{p}"] for p in POLICIES},
            )
        },
    )
