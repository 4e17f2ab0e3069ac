"""``miil study --sim abstract``: the paper's simulated study (section IV-B, Fig. 6)."""

from __future__ import annotations

import argparse

from sims import abstract
from studies import curves, options, outputs, report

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

    defaults = abstract.StudyConfig._field_defaults
    parser.add_argument(
        "--init-theta",
        type=_four_probabilities,
        default=defaults["init_theta"],
        metavar="T00,T01,T10,T11",
        help="the model's starting theta[h, c] (EM restarts from it after each action): "
        "h = 0 different objects, 1 same object; c = 0 one of the pair pushed, 1 neither",
    )
    parser.add_argument(
        "--init-pi", type=float, default=defaults["init_pi"], help="the model's starting pi = P(same object)"
    )
    parser.add_argument(
        "--prior-strength",
        type=float,
        default=defaults["prior_strength"],
        help="with --map-prior: scale of em.default_prior()'s pseudo-counts above 1 "
        "(0: flat, 2: twice as strong)",
    )


def _four_probabilities(text: str) -> tuple[float, float, float, float]:
    """``"a,b,c,d"`` -> four floats (``--init-theta``)."""
    try:
        values = tuple(float(x) for x in text.split(","))
    except ValueError:
        values = ()
    if len(values) != 4:
        raise argparse.ArgumentTypeError(f"expected four numbers T00,T01,T10,T11; got {text!r}")
    return values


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
        init_theta=tuple(args.init_theta),
        init_pi=args.init_pi,
        prior_strength=args.prior_strength,
    )


def run(args: argparse.Namespace) -> dict:
    """Runs the study and writes its outputs to ``args.out`` (all or nothing, ``studies.outputs``);
    returns the summary."""
    cfg = config_from_args(args)
    abstract.validate_config(cfg)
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
    )
