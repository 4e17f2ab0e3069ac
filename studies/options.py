"""Command-line options that more than one command offers, defined once."""

from __future__ import annotations

import argparse

__all__ = [
    "ENGINES", "FLIP_MAX", "add_engine", "add_flip", "add_out", "add_success_weighted", "engine_of",
    "flip_probability",
]  # fmt: skip

# Every command's --flip lies in [0, FLIP_MAX]: at 0.5 an observed bit says nothing about the push;
# above it the bit is more often wrong than right, which is the same experiment with the observation
# inverted (the model would learn theta's columns swapped), not more noise. The loop itself
# (`sims.physics.loop`) accepts any probability in [0, 1]; the commands offer the meaningful half.
FLIP_MAX = 0.5


def flip_probability(text: str) -> float:
    """argparse type of ``--flip``: a float in ``[0, FLIP_MAX]``."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not 0.0 <= value <= FLIP_MAX:
        raise argparse.ArgumentTypeError(
            f"{value} is outside [0, {FLIP_MAX}] (above {FLIP_MAX} the observation is inverted, not noisier)"
        )
    return value


def add_flip(parser: argparse.ArgumentParser, default: float = 0.1, extra: str = "") -> None:
    """``--flip``: the probability that each observed movement bit is flipped, in [0, 0.5]."""
    parser.add_argument(
        "--flip",
        type=flip_probability,
        default=default,
        help=f"probability that each observed movement bit is flipped, in [0, {FLIP_MAX}] (at 0.5 the "
        f"observation is pure noise; above it, inverted){extra}",
    )


def add_out(parser: argparse.ArgumentParser, default: str) -> None:
    """``--out`` and ``--overwrite`` of a command that writes results (``studies.results.outputs``)."""
    parser.add_argument(
        "--out",
        default=default,
        help="output folder; written to a hidden folder beside it and renamed into place when complete",
    )
    parser.add_argument(
        "--overwrite", action="store_true", help="replace an existing non-empty --out (else refused)"
    )


def add_success_weighted(parser: argparse.ArgumentParser) -> None:
    """``--success-weighted`` (``planner.select(success_weighted=True)``)."""
    parser.add_argument(
        "--success-weighted",
        action="store_true",
        help="informed policy: weight each push's gain by its estimated chance of moving the segment",
    )


ENGINES = ("auto", "mujoco", "mjx")


def add_engine(parser: argparse.ArgumentParser) -> None:
    """``--engine`` and ``--workers`` of the commands that simulate physics."""
    parser.add_argument(
        "--engine", choices=ENGINES, default="auto",
        help="physics engine: mujoco (native MuJoCo on the CPU, in worker processes), mjx (MuJoCo MJX "
        "under JAX, for GPUs), auto (mjx where JAX has a GPU, else mujoco); the same scenes, push and "
        "camera either way (docs/physics.md)",
    )  # fmt: skip
    parser.add_argument(
        "--workers", type=int, default=0,
        help="native engine: worker processes stepping the scenes (0: one per core); results are the "
        "same for any number",
    )  # fmt: skip


def engine_of(args) -> str:
    """The engine ``--engine`` names (``auto`` resolved against JAX's backend)."""
    if args.engine != "auto":
        return args.engine
    import jax

    return "mjx" if jax.default_backend() != "cpu" else "mujoco"
