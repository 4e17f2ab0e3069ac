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
from miil_jax.perception.cloud import Cloud
from miil_jax.perception.segment import Segmentation, check_segmentation

__all__ = [
    "DEFAULT_APPROACH",
    "DEFAULT_MOVE_THRESHOLD",
    "DEFAULT_PUSH_LENGTH",
    "REJECTIONS",
    "Aim",
    "Movement",
    "Push",
    "aim_pushes",
    "moved",
    "movement",
    "movement_traced",
    "push_geometry",
]

DEFAULT_MOVE_THRESHOLD = 0.02  # metres
DEFAULT_PUSH_LENGTH = 0.10  # metres
DEFAULT_APPROACH = 0.05  # metres of free travel before the contact point
# Why a candidate push was rejected: `Push.reason` indexes this tuple (0: not rejected). The
# checks run in this order and a push records the first one it fails; callers may add their own
# after these (the simulator adds "unreachable" for its arm's IK).
REJECTIONS = ("ok", "unreliable", "no direction", "workspace", "friction cone", "start blocked", "neighbour")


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
    reason: jax.Array  # (K,) int32 index into REJECTIONS: the first check failed, 0 if feasible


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

    checks = (segmentation.reliable, ok, inside(start) & inside(end))
    return _with_reasons(Push(contact, direction, start, end, None, None), checks, offset=1)


def _with_reasons(push: Push, checks, offset: int) -> Push:
    """`push` with `reason` = offset + index of the first of `checks` ((K,) bool each) it fails,
    an earlier reason kept, and `feasible` = no reason."""
    new = jnp.zeros(checks[0].shape, jnp.int32)
    for i in reversed(range(len(checks))):  # the first failed check wins
        new = jnp.where(checks[i], new, offset + i)
    reason = new if push.reason is None else jnp.where(push.reason == 0, new, push.reason)
    return push._replace(feasible=reason == 0, reason=reason)


class Aim(NamedTuple):
    """How a careful robot aims a push (:func:`aim_pushes`); lengths in metres."""

    friction: float = 0.4  # the lowest friction coefficient expected between pusher and objects
    height: tuple = (1 / 3, 1 / 2)  # push at this fraction of the object's height above the table
    column_radius: float = 0.02  # the object's height is the highest point this close (horizontally)
    corridor: float = 0.03  # half-width of the corridor checked ahead of the contact
    cell: float = 0.005  # resolution of the corridor's occupancy along the push
    gap: float = 0.01  # an empty stretch this long ends the pushed object
    clearance: float = 0.015  # free space wanted beyond the push's end
    start_clearance: float = 0.005  # free space wanted around the pusher where it comes down
    pusher_radius: float = 0.01
    reach: float = 0.25  # how far ahead of the contact the corridor is checked


DEFAULT_AIM = Aim()


def aim_pushes(
    push: Push,
    segmentation: Segmentation,
    cloud: Cloud,
    *,
    length,
    approach,
    aim: Aim = DEFAULT_AIM,
    table_height=0.0,
) -> Push:
    """Aims each segment's push the way a careful robot would, from the observed cloud.

    * Friction cone: the pusher moves horizontally against the face's normal; where the face is
      tilted so that this direction leaves the friction cone (an angle to the inward normal above
      ``atan(aim.friction)``), the pusher would slide along the face: rejected. Top faces (and
      their fallback direction) are rejected the same way.
    * Height: the push passes through the segment's centre horizontally, at a height between the
      ``aim.height`` fractions of the object's height there (the highest cloud point within
      ``column_radius``): the centre's height, clipped to that range.
    * Start: nothing may lie where the pusher comes down, ``approach`` before the contact (what
      it meets on its way to the contact it pushes along: often the same object's lower part).
    * Neighbour: along the corridor ahead, the pushed object ends at the first empty stretch of
      ``gap``; anything seen within the push's ``length`` (plus ``clearance``) beyond that end
      means the push would drive the object into a neighbour: rejected.
    The workspace check of :func:`push_geometry` still holds (contacts move only vertically).

    Args:
      push: from :func:`push_geometry` of ``segmentation`` (its rejections are kept).
      segmentation: the ``K`` tracked segments (for their normals).
      cloud: the observation they were tracked in (robot frame, table removed, ``z`` up).
      length, approach: as in :func:`push_geometry`.
      aim: the thresholds (:class:`Aim`).
      table_height: the table plane's ``z``.

    Returns:
      The :class:`Push` with contact heights set and new rejections recorded (``REJECTIONS``).
    """
    u = push.direction  # (K, 3) horizontal unit vectors
    side = jnp.stack([-u[:, 1], u[:, 0], jnp.zeros_like(u[:, 0])], -1)
    rel = cloud.points[None] - push.contact[:, None]  # (K, P, 3)
    along = jnp.sum(rel * u[:, None], -1)
    lateral = jnp.abs(jnp.sum(rel * side[:, None], -1))
    horizontal = jnp.linalg.norm(rel[..., :2], axis=-1)
    height = cloud.points[:, 2] - table_height  # (P,)
    valid = cloud.valid[None]

    # Height: a third to a half of the object's height near the contact.
    top = jnp.max(jnp.where(valid & (horizontal <= aim.column_radius), height[None], 0.0), -1)
    z = jnp.clip(push.contact[:, 2] - table_height, aim.height[0] * top, aim.height[1] * top)
    contact = push.contact.at[:, 2].set(z + table_height)

    # Friction cone: |horizontal part of the unit normal| is the cosine of the push's angle to it.
    n = segmentation.normals
    n_horizontal = jnp.linalg.norm(n[:, :2], axis=-1)
    flat = jnp.sum(n[:, :2] * -u[:, :2], -1) >= 0.0  # the push goes into the face, not out of it
    in_cone = flat & (n_horizontal >= 1.0 / np.sqrt(1.0 + aim.friction**2))

    # Start: the pusher comes down from above at the start; nothing may lie within
    # `start_clearance` of its footprint there.
    start_xy = contact[:, None, :2] - approach * u[:, None, :2]
    under_start = jnp.linalg.norm(cloud.points[None, :, :2] - start_xy, axis=-1) <= (
        aim.pusher_radius + aim.start_clearance
    )
    start_free = ~jnp.any(valid & under_start, -1)

    # Neighbour: the corridor's occupancy ahead of the contact, in cells of `aim.cell`.
    cells = int(np.ceil(aim.reach / aim.cell))
    index = jnp.floor(along / aim.cell).astype(jnp.int32)
    ahead = valid & (along >= 0) & (index < cells) & (lateral <= aim.corridor)
    occupied = jax.vmap(
        lambda i, m: jnp.zeros(cells, bool).at[jnp.where(m, i, cells)].set(True, mode="drop")
    )(index, ahead)  # (K, cells)
    gap_cells = max(int(np.ceil(aim.gap / aim.cell)), 1)
    empty = ~occupied
    run = empty
    for shift in range(1, gap_cells):  # a gap starts at cell c when cells c .. c + gap_cells - 1 are empty
        run = run & jnp.concatenate([empty[:, shift:], jnp.ones((empty.shape[0], shift), bool)], -1)
    c = jnp.arange(cells)
    gap_start = jnp.min(jnp.where(run & (c[None] >= 1), c[None], cells), -1)  # (K,) object's end
    sweep = int(np.ceil((length + aim.clearance) / aim.cell))
    hit = occupied & (c[None] >= gap_start[:, None]) & (c[None] < gap_start[:, None] + gap_cells + sweep)
    no_neighbour = (gap_start < cells) & ~jnp.any(hit, -1)

    aimed = push._replace(contact=contact, start=contact - approach * u, end=contact + length * u)
    offset = REJECTIONS.index("friction cone")
    return _with_reasons(aimed, (in_cone, start_free, no_neighbour), offset=offset)
