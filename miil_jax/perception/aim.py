"""Push geometry (section III-F) and push aiming from segmentations and the observed cloud.

:func:`push_geometry` is the paper's push of every segment (its centre, against its normal
projected on the table) with the workspace check; :func:`aim_pushes` aims it the way a careful
robot would (friction cone, height, a free start, no neighbour ahead) and adds side pushes
(:class:`Aim`). ``Push.reason`` says why a candidate was rejected (``REJECTIONS``).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from miil_jax.perception.cloud import Cloud
from miil_jax.perception.segment import Segmentation

__all__ = [
    "DEFAULT_AIM",
    "DEFAULT_APPROACH",
    "DEFAULT_PUSH_LENGTH",
    "REJECTIONS",
    "SIDE_AIM",
    "Aim",
    "Push",
    "aim_pushes",
    "push_geometry",
]

DEFAULT_PUSH_LENGTH = 0.10  # metres
DEFAULT_APPROACH = 0.05  # metres of free travel before the contact point
# Why a candidate push was rejected: `Push.reason` indexes this tuple (0: not rejected). The
# checks run in this order and a push records the first one it fails; callers may add their own
# after these (the simulator adds "unreachable" for its arm's IK).
REJECTIONS = ("ok", "unreliable", "no direction", "workspace", "friction cone", "start blocked", "neighbour")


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
    return _with_reasons(
        Push(contact=contact, direction=direction, start=start, end=end, feasible=None, reason=None),
        checks,
        offset=1,
    )


def _with_reasons(push: Push, checks, offset: int) -> Push:
    """`push` with `reason` = offset + index of the first of `checks` ((K,) bool each) it fails,
    an earlier reason kept, and `feasible` = no reason."""
    new = jnp.zeros(checks[0].shape, jnp.int32)
    for i in reversed(range(len(checks))):  # the first failed check wins
        new = jnp.where(checks[i], new, offset + i)
    reason = new if push.reason is None else jnp.where(push.reason == 0, new, push.reason)
    return push._replace(feasible=reason == 0, reason=reason)


class Aim(NamedTuple):
    """How a careful robot aims a push (:func:`aim_pushes`); lengths in metres, angles in degrees."""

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
    # Candidate pushes per segment: the paper's (1: only it, the aim before issue 22) and
    # `headings - 1` side pushes through the point under the segment's centre (`aim_pushes`).
    headings: int = 1
    face_radius: float = 0.015  # a side push's face: a cloud point this close to its contact
    snap: bool = True  # a side push turns against the normal of the face its heading meets
    vertical_faces: bool = False  # a side push's cone: the face's horizontal normal (its tilt ignored)
    tie: float = 2.0  # degrees: cone angles this close count as equal (the earlier candidate is kept)


DEFAULT_AIM = Aim()  # the paper's push, aimed: one candidate per segment
# The kept aim (docs/physics.md, "Side pushes"): the paper's push where it is feasible, else the best
# of eight side pushes, their friction cone read from the face's horizontal normal. The default of
# `miil study --sim physics` (`--push side`) and of `miil live`.
SIDE_AIM = Aim(headings=9, vertical_faces=True)


def aim_pushes(
    push: Push,
    segmentation: Segmentation,
    cloud: Cloud,
    *,
    length,
    approach,
    aim: Aim = DEFAULT_AIM,
    table_height=0.0,
    lower=None,
    upper=None,
) -> Push:
    """Aims each segment's push the way a careful robot would, from the observed cloud.

    Every segment gets ``aim.headings`` candidate pushes, each checked as below, and keeps one.

    Candidate 0 is the paper's push (section III-F): through the segment's centre against its
    normal (``push``), checked so:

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
    With ``aim.headings == 1`` this is the whole aim (the aim before issue 22).

    Candidates ``1 .. headings - 1`` are side pushes (a careful robot that cannot push a top face
    straight pushes the object under it from the side): horizontal headings through the point
    under the segment's centre, the paper's direction turned by 0, +d, -d, +2d, -2d, ... with
    ``d = 360 / (headings - 1)`` degrees. The pusher comes along the heading and meets the object at
    its *face*: walking back from the centre's column along the pusher's strip (``pusher_radius``
    either side of the heading), the object ends at the first empty stretch of ``gap``, and the
    contact is the outermost cloud point before it. The contact's height is the paper push's rule
    at that place; the face met is the reliable segment whose centre is nearest the contact, and
    its normal is the face's (no face: no cloud point within ``face_radius`` of the contact). With
    ``aim.snap`` the heading is then turned against that normal projected on the table and the
    face found again. Each is checked like the paper's push, in the same order and with the same
    reasons: unreliable segment, start or end outside the workspace box ``[lower, upper]``
    ("workspace"), the friction cone of the face met (its angle between the heading and the face's
    inward normal, or, with ``aim.vertical_faces``, its horizontal normal; also failed when the
    heading finds no face within ``reach``), start, neighbour.

    The kept push: the paper's where it is feasible (it pushes the segment itself, so every push
    the aim before kept is kept unchanged); else, among the feasible side pushes, the one whose
    angle to the inward normal of the face it meets is smallest (the largest friction-cone
    margin), an angle within ``aim.tie`` degrees of the smallest counting as a tie won by the
    heading nearest the paper's direction. A segment with no feasible candidate keeps the
    candidate that failed latest in the order of the checks (the earliest such candidate on ties,
    the paper's first), and its reason: ``Push.reason`` says why the segment has no push at all.

    Shapes: ``K`` segments, ``P`` cloud points. Traceable and vmappable; the work per candidate
    is ``O(P)`` and the side pushes run one heading at a time (``lax.map``), so memory stays that of
    one heading.

    Args:
      push: ``(K, ...)`` from :func:`push_geometry` of ``segmentation`` (its rejections are kept).
      segmentation: the ``K`` tracked segments (centres, normals, reliability).
      cloud: the ``P``-point observation they were tracked in (robot frame, table removed, ``z`` up).
      length, approach: as in :func:`push_geometry`.
      aim: the thresholds (:class:`Aim`); ``aim.headings`` a Python int >= 1.
      table_height: the table plane's ``z``.
      lower, upper: ``(3,)`` workspace box (metres) of :func:`push_geometry`; needed for side
        pushes (``aim.headings > 1``).

    Returns:
      The :class:`Push` (``(K, ...)`` fields) of the kept candidates, with contact heights set
      and rejections recorded (``REJECTIONS``).

    Raises:
      ValueError: ``aim.headings`` is not an int >= 1, or side pushes without ``lower``/``upper``.
    """
    headings = aim.headings
    if isinstance(headings, bool) or not isinstance(headings, (int, np.integer)) or headings < 1:
        raise ValueError(f"aim.headings must be an int >= 1, got {headings!r}")
    if headings > 1 and (lower is None or upper is None):
        raise ValueError("aim.headings > 1 needs the workspace box: aim_pushes(..., lower=, upper=)")
    paper = _aim_paper(push, segmentation, cloud, length=length, approach=approach, aim=aim,
                       table_height=table_height)  # fmt: skip
    if headings == 1:
        return paper

    def side(angle):  # one heading for all K segments
        return _side_push(push, segmentation, cloud, angle, length=length, approach=approach, aim=aim,
                          table_height=table_height, lower=lower, upper=upper)  # fmt: skip

    sides, cos = jax.lax.map(side, _side_turns(headings, push.contact.dtype))  # (H - 1, K, ...), (H - 1, K)
    return _kept(paper, sides, cos, aim)


def _side_turns(headings: int, dtype) -> jax.Array:
    """``(H - 1,)`` radians: the side pushes' turns from the paper's direction, 0, +d, -d, +2d, -2d,
    ... with ``d = 360 / (headings - 1)`` degrees (`aim_pushes`)."""
    turns = np.array([(1 if j % 2 else -1) * ((j + 1) // 2) for j in range(headings - 1)])
    return jnp.asarray(np.deg2rad(turns * 360.0 / (headings - 1)), dtype)


def _kept(paper: Push, sides: Push, cos, aim: Aim) -> Push:
    """The kept candidate of every segment (`aim_pushes`): the paper's push where it is feasible,
    else the feasible side push of the smallest friction-cone angle (``cos`` ``(H - 1, K)``, ties
    within ``aim.tie`` to the earlier heading), else the candidate that failed latest."""
    every = jax.tree.map(lambda a, b: jnp.concatenate([a[None], b]), paper, sides)  # (H, K, ...)
    angle = jnp.degrees(jnp.arccos(jnp.clip(cos, -1.0, 1.0)))
    angle = jnp.where(sides.feasible, angle, jnp.inf)  # (H - 1, K)
    best = jnp.min(angle, 0)  # (K,)
    best_side = 1 + jnp.argmax(sides.feasible & (angle <= best[None] + aim.tie), 0)
    latest_failure = jnp.argmax(every.reason, 0)  # the first of the candidates that failed latest
    kept = jnp.where(paper.feasible, 0, jnp.where(jnp.any(sides.feasible, 0), best_side, latest_failure))
    return jax.tree.map(lambda a: jnp.take_along_axis(a, kept.reshape((1, -1) + (1,) * (a.ndim - 2)), 0)[0],
                        every)  # fmt: skip


def _aim_paper(push: Push, segmentation: Segmentation, cloud: Cloud, *, length, approach, aim, table_height):
    """The paper's push aimed (candidate 0 of `aim_pushes`; the whole aim with `aim.headings == 1`)."""
    u = push.direction  # (K, 3) horizontal unit vectors
    rel = _offsets(cloud, push.contact)
    contact = _at_height(
        contact=push.contact, horizontal=_horizontal(rel), cloud=cloud, aim=aim, table_height=table_height
    )

    # Friction cone: |horizontal part of the unit normal| is the cosine of the push's angle to it.
    n = segmentation.normals
    n_horizontal = jnp.linalg.norm(n[:, :2], axis=-1)
    flat = jnp.sum(n[:, :2] * -u[:, :2], -1) >= 0.0  # the push goes into the face, not out of it
    in_cone = flat & (n_horizontal >= 1.0 / np.sqrt(1.0 + aim.friction**2))

    start_free, no_neighbour = _path_free(contact, u, rel, cloud, length=length, approach=approach, aim=aim)
    aimed = push._replace(contact=contact, start=contact - approach * u, end=contact + length * u)
    offset = REJECTIONS.index("friction cone")
    return _with_reasons(aimed, (in_cone, start_free, no_neighbour), offset=offset)


def _offsets(cloud: Cloud, origins):
    """The cloud's ``x`` and ``y`` relative to each of ``origins`` (K, 3): two (K, P) arrays.

    Kept as separate planes rather than one (K, P, 3) array: every test below is elementwise over
    (K, P), which a CPU vectorises; a minor axis of 3 it does not (about 3x the time per push)."""
    return (cloud.points[None, :, 0] - origins[:, None, 0], cloud.points[None, :, 1] - origins[:, None, 1])


def _horizontal(rel):
    """(K, P) horizontal distances from the offsets of :func:`_offsets`."""
    dx, dy = rel
    return jnp.sqrt(dx * dx + dy * dy)


def _along(rel, u):
    """(along, lateral), (K, P) each: the offsets `rel` along the horizontal unit vectors `u` (K, 3)
    and their distance from that line."""
    dx, dy = rel
    ux, uy = u[:, None, 0], u[:, None, 1]
    return dx * ux + dy * uy, jnp.abs(dy * ux - dx * uy)


def _at_height(contact, horizontal, cloud: Cloud, aim: Aim, table_height):
    """`contact` (K, 3) at a third to a half of the object's height near it (`horizontal` (K, P):
    the cloud's horizontal distances to the contacts); the height clipped from the contact's own."""
    height = cloud.points[:, 2] - table_height  # (P,)
    near = cloud.valid[None] & (horizontal <= aim.column_radius)
    top = jnp.max(jnp.where(near, height[None], 0.0), -1)
    z = jnp.clip(contact[:, 2] - table_height, aim.height[0] * top, aim.height[1] * top)
    return contact.at[:, 2].set(z + table_height)


def _path_free(contact, u, rel, cloud: Cloud, *, length, approach, aim: Aim):
    """(start free, no neighbour ahead), (K,) bool each, of pushes from `contact` (K, 3) along `u`
    (K, 3); `rel` is the cloud relative to the contacts (:func:`_offsets`)."""
    valid = cloud.valid[None]
    along, lateral = _along(rel, u)

    # Start: the pusher comes down from above at the start; nothing may lie within
    # `start_clearance` of its footprint there.
    start = contact - approach * u
    under_start = _horizontal(_offsets(cloud, start)) <= aim.pusher_radius + aim.start_clearance
    start_free = ~jnp.any(valid & under_start, -1)

    # Neighbour: the corridor's occupancy ahead of the contact, in cells of `aim.cell`.
    cells = int(np.ceil(aim.reach / aim.cell))
    ahead = valid & (along >= 0) & (lateral <= aim.corridor)
    occupied = _occupancy(along, ahead, aim.cell, cells)
    gap_start = _first_gap(occupied, aim)  # (K,) the pushed object's end
    gap_cells = max(int(np.ceil(aim.gap / aim.cell)), 1)
    c = jnp.arange(cells)
    sweep = int(np.ceil((length + aim.clearance) / aim.cell))
    hit = occupied & (c[None] >= gap_start[:, None]) & (c[None] < gap_start[:, None] + gap_cells + sweep)
    no_neighbour = (gap_start < cells) & ~jnp.any(hit, -1)
    return start_free, no_neighbour


def _occupancy(distance, mask, cell, cells):
    """(K, cells) bool: cell `floor(distance / cell)` holds a point of `mask` ((K, P) each).

    Each cell is a bit of an int32 word (31 cells a word), set by an OR over the points: a reduction
    a CPU vectorises, where a scatter into (K, cells) runs point by point (about 7x the time at
    K = 30, P = 4,096; benchmarks/bench_study_parts.py)."""
    index = jnp.floor(distance / cell).astype(jnp.int32)
    inside = mask & (index >= 0) & (index < cells)
    words = []
    for first in range(0, cells, _CELLS_PER_WORD):
        mine = inside & (index >= first) & (index < first + _CELLS_PER_WORD)
        bit = jnp.left_shift(jnp.int32(1), jnp.clip(index - first, 0, _CELLS_PER_WORD - 1))
        words.append(jnp.bitwise_or.reduce(jnp.where(mine, bit, 0), axis=-1))
    words = jnp.stack(words, -1)  # (K, words)
    c = np.arange(cells)
    shift = (c % _CELLS_PER_WORD).reshape((1,) * (words.ndim - 1) + (cells,))
    return (jnp.right_shift(words[..., c // _CELLS_PER_WORD], shift) & 1).astype(bool)


_CELLS_PER_WORD = 31  # bits of an int32 used by `_occupancy` (the sign bit left alone)


def _first_gap(occupied, aim: Aim):
    """(K,) the first cell c >= 1 that starts `aim.gap` of empty cells (`cells` where none does)."""
    cells = occupied.shape[-1]
    gap_cells = max(int(np.ceil(aim.gap / aim.cell)), 1)
    empty = ~occupied
    run = empty
    for shift in range(1, gap_cells):  # a gap starts at cell c when cells c .. c + gap_cells - 1 are empty
        run = run & jnp.concatenate([empty[:, shift:], jnp.ones((empty.shape[0], shift), bool)], -1)
    c = jnp.arange(cells)
    return jnp.min(jnp.where(run & (c[None] >= 1), c[None], cells), -1)


def _face(segmentation: Segmentation, cloud: Cloud, u, aim: Aim, table_height):
    """Where pushes along `u` (K, 3) through the points under the segments' centres meet the object:
    (contact (K, 3) at the push's height, met (K,) bool: a face was found and seen, face (K,) int:
    the segment met)."""
    dtype = cloud.points.dtype
    centre = segmentation.centers
    # Back from the centre's column along the pusher's strip, the object ends at the first gap;
    # the contact is the outermost point before it.
    along, lateral = _along(_offsets(cloud, centre), u)
    back = -along  # (K, P) distance behind the column
    strip = cloud.valid[None] & (back >= 0) & (lateral <= aim.pusher_radius)
    cells = int(np.ceil(aim.reach / aim.cell))
    end = _first_gap(_occupancy(back, strip, aim.cell, cells), aim)  # (K,) cells of object behind
    on_object = strip & (back < end[:, None].astype(dtype) * aim.cell)
    face_back = jnp.max(jnp.where(on_object, back, -1.0), -1)  # (K,) -1: no point
    found = (end < cells) & (face_back >= 0.0)
    contact = centre - jnp.maximum(face_back, 0.0)[:, None] * u
    rel = _offsets(cloud, contact)
    contact = _at_height(
        contact=contact, horizontal=_horizontal(rel), cloud=cloud, aim=aim, table_height=table_height
    )
    # The face met: the reliable segment whose centre is nearest the contact, where the cloud has a
    # point within `face_radius` of it (labels are not used: in the simulator's truth mode the
    # segments move with the objects and the cloud is a new view).
    dx, dy = rel  # the contact moved only vertically
    dz = cloud.points[None, :, 2] - contact[:, None, 2]
    seen = jnp.any(cloud.valid[None] & (dx * dx + dy * dy + dz * dz <= aim.face_radius**2), -1)
    to_centres = jnp.sum((contact[:, None] - segmentation.centers[None]) ** 2, -1)  # (K, K)
    face = jnp.argmin(jnp.where(segmentation.reliable[None], to_centres, jnp.inf), -1)
    return contact, found & seen & jnp.any(segmentation.reliable), face


def _side_push(push: Push, segmentation: Segmentation, cloud: Cloud, angle, *, length, approach, aim: Aim,
               table_height, lower, upper):  # fmt: skip
    """One side push per segment (`aim_pushes`): heading = the paper's direction turned by `angle`
    (radians, a scalar), through the point under the segment's centre; with `aim.snap` turned
    against the normal of the face it meets. Returns the checked (K, ...) `Push` and (K,) the
    cosine of its angle to the inward normal of the face it meets."""
    dtype = push.contact.dtype
    ca, sa = jnp.cos(angle), jnp.sin(angle)
    d = push.direction
    u = jnp.stack([ca * d[:, 0] - sa * d[:, 1], sa * d[:, 0] + ca * d[:, 1], jnp.zeros_like(d[:, 0])], -1)
    u = u / jnp.maximum(jnp.linalg.norm(u, axis=-1, keepdims=True), 1e-9)  # (K, 3) horizontal
    contact, met, face = _face(
        segmentation=segmentation, cloud=cloud, u=u, aim=aim, table_height=table_height
    )
    if aim.snap:  # against the face's normal projected on the table, where it has a direction
        n_xy = segmentation.normals[face, :2]
        size = jnp.linalg.norm(n_xy, axis=-1)
        turn = met & (size >= 0.3) & (jnp.sum(n_xy * u[:, :2], -1) < 0)
        u = jnp.where(turn[:, None], jnp.pad(-n_xy / jnp.maximum(size, 1e-9)[:, None], ((0, 0), (0, 1))), u)
        contact, met, face = _face(
            segmentation=segmentation, cloud=cloud, u=u, aim=aim, table_height=table_height
        )
    # The face's normal (outward: up, or to the viewer) against the heading: the cone's cosine.
    normal = segmentation.normals[face]
    if aim.vertical_faces:  # the face's horizontal direction only, where it has one
        size = jnp.linalg.norm(normal[:, :2], axis=-1, keepdims=True)
        flat = jnp.pad(normal[:, :2] / jnp.maximum(size, 1e-9), ((0, 0), (0, 1)))
        normal = jnp.where(size >= 0.3, flat, normal)
    cos = -jnp.sum(normal * u, -1)
    in_cone = met & (cos >= 1.0 / np.sqrt(1.0 + aim.friction**2))

    start, finish = contact - approach * u, contact + length * u
    lo, hi = jnp.asarray(lower, dtype)[None, :2], jnp.asarray(upper, dtype)[None, :2]

    def inside(p):
        return jnp.all((p[:, :2] >= lo) & (p[:, :2] <= hi), -1)

    start_free, no_neighbour = _path_free(contact, u, _offsets(cloud, contact), cloud, length=length,
                                          approach=approach, aim=aim)  # fmt: skip
    checks = (segmentation.reliable, inside(start) & inside(finish), in_cone, start_free, no_neighbour)
    reasons = [REJECTIONS.index(r) for r in ("unreliable", "workspace", "friction cone", "start blocked",
                                             "neighbour")]  # fmt: skip
    reason = jnp.zeros(u.shape[0], jnp.int32)
    for ok, why in reversed(list(zip(checks, reasons, strict=True))):  # the first failed check wins
        reason = jnp.where(ok, reason, why)
    return Push(
        contact=contact, direction=u, start=start, end=finish, feasible=reason == 0, reason=reason
    ), cos
