"""The one rule for ``--seed``: an integer in ``[0, SEED_MAX]``, checked before any work.

``jax.random.PRNGKey(seed)`` and ``jax.random.key(seed)`` (without 64-bit mode) keep the low 32
bits of the seed: the key of seed ``s`` is ``[0, s]`` for ``0 <= s < 2**32``, so distinct seeds in
that range give distinct keys, while ``2**32`` is seed 0 again, ``-1`` is ``2**32 - 1`` and seeds of
``2**63`` or more overflow. Every command that takes ``--seed`` (``study``, ``validate``, ``view``,
``live``, ``bridge``, and each cell of ``sweep``) refuses a seed outside the range, naming it; the
seed a command records (``summary.json``'s ``config.seed``) is the one its keys were made from.
"""

from __future__ import annotations

import argparse

__all__ = ["SEED_MAX", "check_seed", "seed"]

SEED_MAX = 2**32 - 1


def check_seed(value, name: str = "--seed") -> int:
    """``value`` as an int if it is an integer in ``[0, SEED_MAX]``; else ``ValueError`` naming ``name``."""
    if isinstance(value, bool) or not isinstance(value, int):
        raise ValueError(f"{name} must be an integer in [0, {SEED_MAX}]; got {value!r}")
    if not 0 <= value <= SEED_MAX:
        raise ValueError(
            f"{name} {value} is outside [0, {SEED_MAX}] (2**32 - 1): JAX's key keeps a seed's low 32 bits, "
            "so it would silently repeat another seed"
        )
    return int(value)


def seed(text: str) -> int:
    """argparse type of ``--seed`` (``check_seed`` of the integer ``text``)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    try:
        return check_seed(value)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e).removeprefix("--seed ")) from None
