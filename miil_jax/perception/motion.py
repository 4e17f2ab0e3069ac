"""Observed movement (section III-G) from segmentations.

A segment moved when its tracked centre moved more than a threshold. The paper gives no
value; the default, 2 cm, is twice the default voxel edge (a centre recomputed from a
re-observed, unmoved segment jitters by a few millimetres) and well below a push length
of 10 cm. Segments that are empty or have too few points in either observation are not
*reliable*: their movement is reported False and they are flagged so the planner and the
error metric can leave them out. Where a push goes is ``miil_jax.perception.aim``.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from miil_jax._checks import check_positive
from miil_jax.perception.segment import Segmentation, check_segmentation

__all__ = ["DEFAULT_MOVE_THRESHOLD", "Movement", "moved", "movement", "movement_traced"]

DEFAULT_MOVE_THRESHOLD = 0.02  # metres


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
