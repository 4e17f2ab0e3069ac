"""Command-line options that more than one command offers, defined once."""

from __future__ import annotations

import argparse

__all__ = ["add_success_weighted"]


def add_success_weighted(parser: argparse.ArgumentParser) -> None:
    """``--success-weighted`` (``planner.select(success_weighted=True)``)."""
    parser.add_argument(
        "--success-weighted",
        action="store_true",
        help="informed policy: weight each push's gain by its estimated chance of moving the segment",
    )
