"""Observed movement (section III-G) and push geometry (section III-F) from segmentations.

A segment moved when its tracked centre moved more than a threshold. The paper gives no
value; the default, 2 cm, is twice the default voxel edge (a centre recomputed from a
re-observed, unmoved segment jitters by a few millimetres) and well below a push length
of 10 cm. Segments that are empty or have too few points in either observation are not
*reliable*: their movement is reported False and they are flagged so the planner and the
error metric can leave them out.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from miil_jax._checks import check_positive
from miil_jax.perception.segment import Segmentation, check_segmentation

__all__ = [
    "DEFAULT_APPROACH",
    "DEFAULT_MOVE_THRESHOLD",
    "DEFAULT_PUSH_LENGTH",
    "Movement",
    "Push",
    "moved",
    "movement",
    "movement_traced",
    "push_geometry",
]

DEFAULT_MOVE_THRESHOLD = 0.02  # metres
DEFAULT_PUSH_LENGTH = 0.10  # metres
DEFAULT_APPROACH = 0.05  # metres of free travel before the contact point


class Movement(NamedTuple):
    """Movement of the ``K`` tracked segments between two observations."""

    moved: jax.Array  # (K,) bool displacement above threshold, and reliable
    displacement: jax.Array  # (K,) metres between the two centres
    reliable: jax.Array  # (K,) bool reliable in both observations


def movement_traced(
    previous: Segmentation, current: Segmentation, threshold=DEFAULT_MOVE_THRESHOLD
) -> Movement:
    """Traceable core of :func:`movement`: compares tracked centres, no input checks.

    Args:
      previous: segmentation before the action, ``K`` segments.
      current: the tracked segmentation after it, same ``K``.
      threshold: displacement in metres above which a segment moved.

    Returns:
      A :class:`Movement`.
    """
    displacement = jnp.linalg.norm(current.centers - previous.centers, axis=-1)
    reliable = previous.reliable & current.reliable
    return Movement(reliable & (displacement > threshold), displacement, reliable)


def movement(previous: Segmentation, current: Segmentation, threshold=DEFAULT_MOVE_THRESHOLD) -> Movement:
    """Displacement, reliability and movement of the ``K`` tracked segments (section III-G).

    A segment moved when it is reliable in both observations (at least ``min_points``
    points) and its centre moved more than ``threshold`` metres.

    Args:
      previous: segmentation before the action, ``K`` segments.
      current: the tracked segmentation after it (:func:`~miil_jax.perception.track`), same ``K``.
      threshold: displacement in metres above which a segment moved; positive.

    Returns:
      A :class:`Movement`.

    Raises:
      ValueError: an argument is not a ``Segmentation``, the two have different ``K``, or
        ``threshold`` is not a positive scalar.
    """
    k = check_segmentation(previous, "previous")
    if check_segmentation(current, "current") != k:
        raise ValueError(f"previous has {k} segments but current has {np.shape(current.centers)[0]}")
    check_positive(threshold, "threshold")
    # Op by op, not through a jit of the core: fusing changes the last bits of the displacement.
    return movement_traced(previous, current, threshold)


def moved(previous: Segmentation, current: Segmentation, threshold=DEFAULT_MOVE_THRESHOLD):
    """``(K,)`` bool: segments whose centre moved more than ``threshold`` metres (section III-G).

    Only reliable segments (at least ``min_points`` points in both observations) can be
    reported as moved; see :func:`movement` for the displacement and the reliability flags.
    """
    return movement(previous, current, threshold).moved


class Push(NamedTuple):
    """A straight push per segment, all in the robot frame; ``(K, ...)`` for K segments."""

    contact: jax.Array  # (K, 3) the segment centre, where the pusher meets the surface
    direction: jax.Array  # (K, 3) unit push direction in the table plane
    start: jax.Array  # (K, 3) pusher position before contact, ``approach`` before the contact
    end: jax.Array  # (K, 3) pusher position at the end, ``length`` past the contact
    feasible: jax.Array  # (K,) bool reliable segment, defined direction, start and end in the workspace


def push_geometry(
    segmentation: Segmentation,
    lower,
    upper,
    *,
    length=DEFAULT_PUSH_LENGTH,
    approach=DEFAULT_APPROACH,
    up=(0.0, 0.0, 1.0),
    base=(0.0, 0.0, 0.0),
    min_horizontal=0.3,
    fallback: bool = True,
) -> Push:
    """Push of every segment's centre along its normal projected onto the table (section III-F).

    The pusher moves against the outward normal, into the surface. A segment whose normal
    is nearly vertical (horizontal component below ``min_horizontal``, a top face) has no
    defined direction; with ``fallback`` it is pushed horizontally away from ``base`` (the
    robot), otherwise it is infeasible. A push is infeasible when the segment is not
    reliable or when its start or end point leaves the workspace box ``[lower, upper]``
    (compared in ``x`` and ``y``; the pusher travels at the contact's height).

    Args:
      segmentation: ``K`` segments.
      lower, upper: ``(3,)`` workspace box in metres.
      length: push distance past the contact, metres.
      approach: distance before the contact where the pusher starts, metres.
      up: ``(3,)`` table normal.
      base: ``(3,)`` robot base position for the fallback direction.
      min_horizontal: smallest horizontal norm of a unit normal that defines a direction.
      fallback: push top faces away from the base instead of marking them infeasible.

    Returns:
      A :class:`Push`; its ``feasible`` is the planner's ``(K,)`` feasibility mask.
    """
    dtype = segmentation.centers.dtype
    up = jnp.asarray(up, dtype)
    up = (up / jnp.linalg.norm(up))[None]  # (1, 3)
    contact = segmentation.centers
    n = segmentation.normals
    horizontal = n - jnp.sum(n * up, -1, keepdims=True) * up
    size = jnp.linalg.norm(horizontal, axis=-1, keepdims=True)
    along_normal = -horizontal / jnp.maximum(size, 1e-9)
    away = contact - jnp.asarray(base, dtype)[None]
    away = away - jnp.sum(away * up, -1, keepdims=True) * up
    away_size = jnp.linalg.norm(away, axis=-1, keepdims=True)
    away = away / jnp.maximum(away_size, 1e-9)
    defined = size[:, 0] >= min_horizontal
    direction = jnp.where(defined[:, None], along_normal, away)
    ok = defined | (fallback & (away_size[:, 0] > 1e-6))
    start = contact - approach * direction
    end = contact + length * direction
    lo, hi = jnp.asarray(lower, dtype)[None, :2], jnp.asarray(upper, dtype)[None, :2]

    def inside(p):
        return jnp.all((p[:, :2] >= lo) & (p[:, :2] <= hi), -1)

    feasible = segmentation.reliable & ok & inside(start) & inside(end)
    return Push(contact, direction, start, end, feasible)
