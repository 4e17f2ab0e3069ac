"""``miil study --sim abstract``: the paper's simulated study (section IV-B, Fig. 6)."""

from __future__ import annotations

import argparse

from sims import abstract
from studies import curves, options, report

__all__ = ["add_arguments", "config_from_args", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of the abstract study beyond the common ones of ``miil study``."""
    parser.add_argument(
        "--warmup",
        type=int,
        default=0,
        help="random actions before the informed policy takes over (the paper's bootstrapping cure)",
    )
    parser.add_argument(
        "--map-prior",
        action="store_true",
        help="MAP-EM with em.default_prior() pseudo-counts instead of maximum likelihood",
    )
    parser.add_argument("--em-iters", type=int, default=100, help="maximum EM iterations after each action")
    parser.add_argument(
        "--warm-start",
        action="store_true",
        help="start EM from the previous estimate instead of the initial parameters (can trap ML-EM)",
    )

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

    options.add_success_weighted(parser)


def config_from_args(args: argparse.Namespace) -> abstract.StudyConfig:
    return abstract.StudyConfig(
        trials=args.trials,
        actions=args.actions,
        objects=args.objects,
        segments=args.segments,
        flip=args.flip,
        seed=args.seed,
        warmup=args.warmup,
        map_prior=args.map_prior,
        em_iters=args.em_iters,
        warm_start=args.warm_start,
        stuck=args.stuck,
        stuck_by=args.stuck_by,
        success_weighted=args.success_weighted,
    )


def run(args: argparse.Namespace) -> dict:
    """Runs the study and writes its outputs to ``args.out``; returns the summary."""
    cfg = config_from_args(args)
    abstract.validate_config(cfg)
    result = abstract.run_study(cfg, progress=not args.no_progress)
    return report.write_study_outputs(
        args.out,
        result,
        {"sim": "abstract", **cfg._asdict()},
        title=f"abstract simulation: {cfg.objects} objects, {cfg.segments} segments, flip {cfg.flip}"
        + (
            f", {cfg.stuck:.0%} {'objects' if cfg.stuck_by == 'object' else 'segments'} stuck"
            if cfg.stuck
            else ""
        ),
        extra_arrays={name: result[name] for name in curves.ABSTRACT},
    )
