"""Over-segmentation by k-means on colour and position, and tracking by warm starts.

Section III-A: points are clustered by k-means on six-dimensional features, CIELAB colour
and position, as SLIC does for image pixels. Section III-G: the next observation is
clustered starting from the previous centres (Heisele et al.), so segment ``i`` stays
segment ``i`` and its centre's displacement is the observed movement.

Distance between a point and a centre, with SLIC's compactness ``m`` and spacing ``S``:

    D^2 = |lab_p - lab_c|^2 + (m / S)^2 |x_p - x_c|^2

so a displacement of ``S`` metres costs as much as a colour difference of ``m`` CIELAB
units. It is implemented by scaling positions by ``spatial_weight = m / S`` (CIELAB units
per metre) and running plain k-means on ``(L*, a*, b*, w x, w y, w z)``.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from miil_jax._checks import (
    check_cloud,
    check_extent,
    check_int,
    check_key,
    check_positive,
    check_vector,
    jitted,
)
from miil_jax.perception.cloud import Cloud, make_cloud
from miil_jax.perception.color import rgb_to_lab_traced

__all__ = [
    "DEFAULT_COMPACTNESS",
    "DEFAULT_ITERATIONS",
    "DEFAULT_MIN_POINTS",
    "DEFAULT_MOTION_BANDWIDTH",
    "DEFAULT_RESEED_ROUNDS",
    "DEFAULT_SPACING",
    "DEFAULT_TRACK_ITERATIONS",
    "DEFAULT_TRACK_PASSES",
    "DEFAULT_TRACK_REGAIN",
    "Segmentation",
    "check_segmentation",
    "kmeans_plus_plus",
    "lloyd",
    "oversegment",
    "oversegment_traced",
    "regain_segments",
    "reseed_segments",
    "segment_statistics",
    "track",
    "track_traced",
]

DEFAULT_COMPACTNESS = 10.0  # SLIC's m, CIELAB units
DEFAULT_SPACING = 0.05  # SLIC's S, metres: the intended segment size
DEFAULT_ITERATIONS = 50  # Lloyd steps of a fresh over-segmentation: run it to convergence
DEFAULT_TRACK_ITERATIONS = 5  # from the previous centres; more steps let unmoved centres drift
DEFAULT_TRACK_PASSES = 3  # motion-propagated passes of tracking after the first
DEFAULT_TRACK_REGAIN = 1  # tracking: rounds of re-seeding segments a merge emptied (docs/perception.md)
DEFAULT_MIN_POINTS = 5
DEFAULT_RESEED_ROUNDS = 4  # rounds of re-seeding segments with fewer than min_points points
DEFAULT_MOTION_BANDWIDTH = 20.0  # CIELAB units: 2 x compactness, one segment of the same colour


class Segmentation(NamedTuple):
    """An over-segmentation of one cloud into ``K`` segments; a pytree of fixed shapes.

    A segment with no points is *empty* (``valid`` False); its centre keeps its last
    position so that tracking can pick it up again, but it must not be used.
    """

    labels: jax.Array  # (P,) int32 segment of each point; -1 for invalid points
    centers: jax.Array  # (K, 3) mean position of each segment's points, metres
    counts: jax.Array  # (K,) int32 points per segment
    lab: jax.Array  # (K, 3) mean CIELAB colour
    normals: jax.Array  # (K, 3) unit surface normal (least-variance axis), oriented up / to the viewer
    active: jax.Array  # (K,) bool the centre was seeded (False only when K exceeds the distinct points)
    valid: jax.Array  # (K,) bool at least one point
    reliable: jax.Array  # (K,) bool at least ``min_points`` points
    spatial_weight: jax.Array  # () CIELAB units per metre, m / S, reused by tracking


def check_segmentation(s, name: str) -> int:
    """Validates a ``miil_jax.perception.Segmentation`` with ``(K, 3)`` centres; returns K."""
    if not isinstance(s, Segmentation):
        raise ValueError(f"{name} must be a miil_jax.perception.Segmentation; got {type(s).__name__}")
    shape = np.shape(s.centers)
    if len(shape) != 2 or shape[1] != 3:
        raise ValueError(f"{name}.centers must have shape (K, 3); got {shape}")
    return shape[0]


def _mix(h):
    # murmur3's 32-bit finaliser: a cheap, well-spread hash.
    h = h ^ (h >> 16)
    h = h * jnp.uint32(0x85EBCA6B)
    h = h ^ (h >> 13)
    h = h * jnp.uint32(0xC2B2AE35)
    return h ^ (h >> 16)


def _point_hashes(points, colors, key):
    """Per-point uint32 hashes of the point's own values and the key, ``(P,)``.

    Seeding draws from these instead of from point indices, so the seeds (and hence the
    whole clustering) do not depend on the order of the points.
    """
    seed = jax.random.bits(key, (2,), jnp.uint32)
    bits = lax.bitcast_convert_type(jnp.concatenate([points, colors], -1).astype(jnp.float32), jnp.uint32)
    h = jnp.broadcast_to(seed[0], bits.shape[:1])
    for column in range(bits.shape[1]):
        h = _mix(h ^ (bits[:, column] + jnp.uint32(0x9E3779B9)))
    return h ^ seed[1]


def _gumbel(hashes, step):
    step = jnp.asarray(step).astype(jnp.uint32)
    h = _mix(hashes ^ _mix(step * jnp.uint32(0x9E3779B9) + jnp.uint32(1)))
    u = (h >> 8).astype(jnp.float32) * (2.0**-24) + 2.0**-25  # in (0, 1)
    return -jnp.log(-jnp.log(u))


def kmeans_plus_plus(features, valid, hashes, num_segments: int):
    """k-means++ seeding (Arthur & Vassilvitskii 2007) with order-free randomness.

    Each seed is drawn with probability proportional to the squared distance to the
    nearest seed so far, by the Gumbel-max trick with per-point hashed noise.

    Args:
      features: ``(P, F)`` clustering features.
      valid: ``(P,)`` bool.
      hashes: ``(P,)`` uint32 from :func:`_point_hashes`.
      num_segments: ``K`` (static).

    Returns:
      ``(centers (K, F), active (K,) bool)``; a seed is inactive when every valid point
      already coincides with a seed (fewer distinct points than ``K``).
    """
    num, dim = features.shape
    dtype = features.dtype

    def body(j, state):
        centers, active, d2 = state
        score = jnp.where(j == 0, 0.0, jnp.log(jnp.where(d2 > 0, d2, 1.0)))
        logits = jnp.where(valid & ((d2 > 0) | (j == 0)), score + _gumbel(hashes, j).astype(dtype), -jnp.inf)
        pick = jnp.argmax(logits)
        ok = jnp.isfinite(logits[pick])
        center = features[pick]
        dist = jnp.sum((features - center[None]) ** 2, -1)
        d2 = jnp.where(ok, jnp.where(j == 0, dist, jnp.minimum(d2, dist)), d2)
        return centers.at[j].set(jnp.where(ok, center, 0.0)), active.at[j].set(ok), d2

    init = (jnp.zeros((num_segments, dim), dtype), jnp.zeros((num_segments,), bool), jnp.ones((num,), dtype))
    centers, active, _ = lax.fori_loop(0, num_segments, body, init)
    return centers, active


def _assign(features, valid, centers, active):
    """Each valid point's nearest active centre ``(P,)`` (``K`` for invalid points, a dropped bin).

    ``|x - c|^2`` as ``|x|^2 - 2 x.c + |c|^2``, walked centre by centre with the nearest so far
    kept (the first on ties, as ``argmin``), in blocks of ``_ASSIGN_BLOCK`` centres written out
    element by element: XLA fuses a block into one pass over the points, where a ``(P, F) x
    (F, K)`` product and an ``argmin`` over its minor axis of ``K`` are separate passes that a CPU
    hardly vectorises (Lloyd steps several times faster, benchmarks/bench_lloyd.py; docs/perception.md,
    "Speed"). Blocks keep compilation short at any ``K``.
    """
    k, nf = centers.shape
    points = features.T  # (F, P): each feature a contiguous row
    x2 = jnp.sum(features**2, -1)
    c2 = jnp.where(active, jnp.sum(centers**2, -1), jnp.inf)  # an inactive centre is never nearest
    blocks = -(-k // _ASSIGN_BLOCK)
    pad = blocks * _ASSIGN_BLOCK - k
    block_centers = jnp.pad(centers, ((0, pad), (0, 0))).reshape(blocks, _ASSIGN_BLOCK, nf)
    block_c2 = jnp.pad(c2, (0, pad), constant_values=jnp.inf).reshape(blocks, _ASSIGN_BLOCK)

    def block(b, nearest):
        best, label = nearest
        c, cc = block_centers[b], block_c2[b]
        for j in range(_ASSIGN_BLOCK):
            d2 = x2 - 2.0 * sum(points[f] * c[j, f] for f in range(nf)) + cc[j]
            closer = d2 < best
            best, label = jnp.where(closer, d2, best), jnp.where(closer, b * _ASSIGN_BLOCK + j, label)
        return best, label

    p = features.shape[0]
    start = (jnp.full((p,), jnp.inf, features.dtype), jnp.zeros((p,), jnp.int32))
    _, labels = lax.fori_loop(0, blocks, block, start)
    return jnp.where(valid, labels, k)  # invalid points go to a dropped bin


# Centres a block of `_assign` (a fori_loop over blocks): 8 compiles in about half the time of 32 and
# ran the default study's stage after a push as fast (docs/perception.md, "Speed").
_ASSIGN_BLOCK = 8


def lloyd(features, valid, centers, active, iterations: int):
    """Runs ``iterations`` Lloyd steps; a centre that loses all its points stays where it was.

    Returns:
      ``(centers (K, F), labels (P,))`` with labels in ``[0, K]``, ``K`` for invalid points.
    """
    k = centers.shape[0]

    def body(_, centers):
        labels = _assign(features, valid, centers, active)
        sums = jax.ops.segment_sum(features, labels, k + 1)[:k]
        counts = jax.ops.segment_sum(jnp.ones_like(labels, features.dtype), labels, k + 1)[:k]
        return jnp.where(counts[:, None] > 0, sums / jnp.maximum(counts, 1.0)[:, None], centers)

    centers = lax.fori_loop(0, iterations, body, centers)
    return centers, _assign(features, valid, centers, active)


def segment_statistics(cloud: Cloud, lab, labels, centers_feat, active, weight, min_points, up, viewpoint):
    """Per-segment position, colour, normal and flags from final labels ``(P,)`` in ``[0, K]``."""
    k = centers_feat.shape[0]
    dtype = cloud.points.dtype
    counts = jax.ops.segment_sum(jnp.ones_like(labels), labels, k + 1)[:k]
    denom = jnp.maximum(counts, 1).astype(dtype)[:, None]
    pos = jax.ops.segment_sum(cloud.points, labels, k + 1)[:k] / denom
    col = jax.ops.segment_sum(lab, labels, k + 1)[:k] / denom
    has = counts > 0
    centers = jnp.where(has[:, None], pos, centers_feat[:, 3:] / weight)
    col = jnp.where(has[:, None], col, centers_feat[:, :3])
    offset = cloud.points - centers[jnp.minimum(labels, k - 1)]
    outer = jnp.where(cloud.valid[:, None, None], offset[:, :, None] * offset[:, None, :], 0.0)
    scatter = jax.ops.segment_sum(outer, labels, k + 1)[:k]
    _, vecs = jnp.linalg.eigh(scatter)
    normal = vecs[..., 0]  # least-variance axis of a surface patch
    up = jnp.asarray(up, dtype)
    # Away from the table; a near-vertical face is turned towards the viewer when known.
    toward = jnp.sum(normal * up[None], -1)
    if viewpoint is not None:
        view = jnp.sum(normal * (jnp.asarray(viewpoint, dtype)[None] - centers), -1)
        toward = jnp.where(jnp.abs(toward) >= 0.5, toward, view)
    normal = normal * jnp.where(toward < 0, -1.0, 1.0)[:, None]
    normal = jnp.where((counts >= 3)[:, None], normal, up[None])
    full = jnp.where(labels < k, labels, -1)
    return Segmentation(
        labels=full,
        centers=centers,
        counts=counts.astype(jnp.int32),
        lab=col,
        normals=normal,
        active=active,
        valid=has,
        reliable=counts >= min_points,
        spatial_weight=jnp.asarray(weight, dtype),
    )


def _features(cloud: Cloud, weight):
    lab = rgb_to_lab_traced(cloud.colors)
    return lab, jnp.concatenate([lab, cloud.points * weight], -1)


def _fit(features, valid, centers, labels):
    """Per point: inside a segment, and squared distance to its centre; per segment: points and
    spread (the sum of those distances)."""
    k = centers.shape[0]
    inside = valid & (labels < k)
    own = centers[jnp.minimum(labels, k - 1)]
    d2 = jnp.where(inside, jnp.sum((features - own) ** 2, -1), 0.0)
    counts = jax.ops.segment_sum(inside.astype(jnp.int32), labels, k + 1)[:k]
    spread = jax.ops.segment_sum(d2, labels, k + 1)[:k]
    return inside, d2, counts, spread


def reseed_segments(features, valid, centers, labels, small, score):
    """Moves the centre of every ``small`` segment into the segment of the highest ``score``
    among the others, at that segment's point farthest from its centre: it is split where it
    reaches furthest, and the next Lloyd steps share its points between the two. Each segment is
    split at most once a call.

    Over-segmentation re-seeds segments too small to be seen moving into the widest segment
    (``score``: the spread); tracking re-seeds a segment a merge emptied with
    :func:`regain_segments` instead, which keeps it on its own part
    (docs/perception.md, "Where missed movement came from").

    Returns:
      ``centers (K, F)``, with the small segments' centres moved.
    """
    k = centers.shape[0]
    inside, d2, _, _ = _fit(features, valid, centers, labels)
    score = jnp.where(small, -jnp.inf, score.astype(d2.dtype))

    def body(j, state):
        centers, score = state
        target = jnp.argmax(score)
        far_score = jnp.where(inside & (labels == target), d2, -1.0)
        far = jnp.argmax(far_score)
        split = small[j] & jnp.isfinite(score[target]) & (score[target] > 0) & (far_score[far] > 0)
        centers = centers.at[j].set(jnp.where(split, features[far], centers[j]))
        return centers, score.at[target].set(jnp.where(split, -jnp.inf, score[target]))

    return lax.fori_loop(0, k, body, (centers, score))[0]


def regain_segments(features, valid, centers, labels, lost, gained, previous):
    """Re-seeds every ``lost`` segment (emptied by a merge) where it would be had it moved with
    its nearest neighbour, if the points there look more like it than like that neighbour.

    For a lost segment ``j``: among the segments that ``gained`` points, the one whose centre was
    nearest to ``j``'s at the previous look (colour and position, ``previous``) is where its points
    most likely went; ``j``'s predicted feature is its previous centre shifted by that neighbour's
    displacement since then. ``j`` is re-seeded at the neighbour's point nearest to the prediction,
    only when that point is nearer to the prediction than to the neighbour's own centre: the
    neighbour's points there are ``j``'s, and ``j`` keeps its part (re-seeding at the neighbour's
    farthest point instead, :func:`reseed_segments`'s rule, moved a segment onto another object
    and its identity with it; docs/perception.md).

    Returns:
      ``centers (K, F)``, with the regained segments' centres moved.
    """
    k = centers.shape[0]
    inside = valid & (labels < k)
    shift = centers - previous

    def body(j, centers):
        near = jnp.sum((previous - previous[j][None]) ** 2, -1)
        near = jnp.where(gained & (jnp.arange(k) != j), near, jnp.inf)
        target = jnp.argmin(near)
        predicted = previous[j] + shift[target]
        d2 = jnp.where(inside & (labels == target), jnp.sum((features - predicted[None]) ** 2, -1), jnp.inf)
        point = jnp.argmin(d2)
        closer = d2[point] < jnp.sum((features[point] - centers[target]) ** 2)
        split = lost[j] & jnp.isfinite(near[target]) & closer
        return centers.at[j].set(jnp.where(split, features[point], centers[j]))

    return lax.fori_loop(0, k, body, centers)


def oversegment_traced(
    cloud, key, weight, min_points, up, viewpoint, *, num_segments, iterations, reseed=DEFAULT_RESEED_ROUNDS
):
    """Traceable core of :func:`oversegment`: k-means++ seeds, Lloyd steps, then ``reseed``
    rounds of :func:`reseed_segments` (segments under ``min_points`` into the widest) and Lloyd steps
    again.

    ``weight`` is ``compactness / spacing``; ``num_segments``, ``iterations`` and ``reseed``
    must be static.
    """
    weight = jnp.asarray(weight, cloud.points.dtype)
    lab, feats = _features(cloud, weight)
    hashes = _point_hashes(cloud.points, cloud.colors, key)
    seeds, active = kmeans_plus_plus(feats, cloud.valid, hashes, num_segments)
    centers, labels = lloyd(
        features=feats, valid=cloud.valid, centers=seeds, active=active, iterations=iterations
    )
    for _ in range(reseed):
        _, _, counts, spread = _fit(feats, cloud.valid, centers, labels)
        small = active & (counts < min_points)
        centers = reseed_segments(feats, cloud.valid, centers, labels, small, spread)
        centers, labels = lloyd(
            features=feats, valid=cloud.valid, centers=centers, active=active, iterations=iterations
        )
    return segment_statistics(
        cloud=cloud,
        lab=lab,
        labels=labels,
        centers_feat=centers,
        active=active,
        weight=weight,
        min_points=min_points,
        up=up,
        viewpoint=viewpoint,
    )


def _propagated_motion(start, centers, counts, weight, bandwidth):
    """Smoothed displacement of every segment from its neighbours in feature space.

    A push moves all segments of an object by about the same amount. When that is more
    than a segment's size, k-means started at the old centres can leave the trailing
    segments of the object empty or half-way, while its other segments follow. Averaging
    the first pass's displacements over neighbours of similar colour and position
    (Gaussian kernel of ``bandwidth`` in the units of ``D``, zero weight for empty
    segments) gives each segment a better starting point for a second pass.
    """
    shift = (centers[:, 3:] - start[:, 3:]) / weight  # (K, 3) metres
    d2 = jnp.sum((start[:, None, :] - start[None, :, :]) ** 2, -1)  # (K, K)
    kernel = jnp.exp(-0.5 * d2 / bandwidth**2) * (counts > 0)[None, :]
    total = jnp.sum(kernel, 1, keepdims=True)
    return jnp.where(total > 0, kernel @ shift / jnp.maximum(total, 1e-12), 0.0)


def track_traced(
    cloud,
    previous: Segmentation,
    min_points,
    up,
    viewpoint,
    bandwidth=DEFAULT_MOTION_BANDWIDTH,
    *,
    iterations,
    passes=DEFAULT_TRACK_PASSES,
    regain=DEFAULT_TRACK_REGAIN,
):
    """Traceable core of :func:`track`: Lloyd steps started from ``previous``'s centres.

    Then ``passes`` times (static) Lloyd steps again, from the previous centres shifted by their
    neighbours' smoothed displacement in the pass before (:func:`_propagated_motion`). Then
    ``regain`` times (static): every segment that was reliable and has fewer than ``min_points``
    points now is re-seeded where it would be had it moved with its nearest neighbour among those
    that gained at least ``min_points`` (:func:`regain_segments`), and Lloyd steps again (only
    when one was: more steps alone let unmoved centres drift).
    """
    dtype = cloud.points.dtype
    weight = previous.spatial_weight.astype(dtype)
    lab, feats = _features(cloud, weight)
    start = jnp.concatenate([previous.lab.astype(dtype), previous.centers.astype(dtype) * weight], -1)
    centers, labels = lloyd(
        features=feats, valid=cloud.valid, centers=start, active=previous.active, iterations=iterations
    )
    for _ in range(passes):
        counts = jax.ops.segment_sum(jnp.ones_like(labels), labels, start.shape[0] + 1)[:-1]
        shift = _propagated_motion(
            start=start,
            centers=centers,
            counts=counts,
            weight=weight,
            bandwidth=jnp.asarray(bandwidth, dtype),
        )
        moved_start = start.at[:, 3:].add(shift * weight)
        centers, labels = lloyd(
            features=feats,
            valid=cloud.valid,
            centers=moved_start,
            active=previous.active,
            iterations=iterations,
        )
    for _ in range(regain):
        _, _, counts, _ = _fit(feats, cloud.valid, centers, labels)
        lost = previous.active & previous.reliable & (counts < min_points)
        gained = counts - previous.counts >= min_points
        split = regain_segments(feats, cloud.valid, centers, labels, lost, gained, start)
        split_centers, split_labels = lloyd(
            features=feats, valid=cloud.valid, centers=split, active=previous.active, iterations=iterations
        )
        # Only where a segment was re-seeded: more Lloyd steps alone let unmoved centres drift.
        again = jnp.any(split != centers)
        centers = jnp.where(again, split_centers, centers)
        labels = jnp.where(again, split_labels, labels)
    return segment_statistics(
        cloud=cloud,
        lab=lab,
        labels=labels,
        centers_feat=centers,
        active=previous.active,
        weight=weight,
        min_points=min_points,
        up=up,
        viewpoint=viewpoint,
    )


_oversegment_jit = jitted(oversegment_traced, static_argnames=("num_segments", "iterations", "reseed"))
_track_jit = jitted(track_traced, static_argnames=("iterations", "passes", "regain"))


def oversegment(
    points,
    colors,
    num_segments: int,
    key,
    *,
    valid=None,
    compactness=DEFAULT_COMPACTNESS,
    spacing=DEFAULT_SPACING,
    iterations: int = DEFAULT_ITERATIONS,
    min_points=DEFAULT_MIN_POINTS,
    up=(0.0, 0.0, 1.0),
    viewpoint=None,
    reseed: int = DEFAULT_RESEED_ROUNDS,
) -> Segmentation:
    """Over-segments a cloud by k-means on CIELAB colour and position (section III-A).

    Distance ``D^2 = |dLab|^2 + (compactness / spacing)^2 |dx|^2`` (SLIC's form in 3-D):
    ``spacing`` metres cost as much as ``compactness`` CIELAB units. Seeds by k-means++
    with noise hashed from each point's values and ``key``, so the result is the same for
    any order of the points. Then ``reseed`` times, every segment with fewer than ``min_points``
    points is re-seeded where the widest segment is (:func:`reseed_segments`) and the Lloyd steps
    run again. Rows with NaN or infinite values, or ``valid`` False, are
    ignored (label -1). When ``num_segments`` exceeds the number of distinct valid points,
    the surplus segments are inactive and empty (documented masking, not an error).

    Args:
      points: ``(P, 3)`` positions in metres, robot frame.
      colors: ``(P, 3)`` sRGB in [0, 1].
      num_segments: ``K`` (static).
      key: a ``jax.random`` key.
      valid: optional ``(P,)`` bool mask.
      compactness: SLIC's ``m``, CIELAB units.
      spacing: SLIC's ``S``, metres.
      iterations: Lloyd iterations (static).
      min_points: fewest points of a *reliable* segment, an integer >= 1.
      up: ``(3,)`` table normal, to orient segment normals.
      viewpoint: optional ``(3,)`` camera position; near-vertical normals are turned to it.
      reseed: rounds of re-seeding segments with fewer than ``min_points`` points (static;
        0: plain k-means).

    Returns:
      A :class:`Segmentation` with ``K`` segments.

    Raises:
      ValueError: naming the argument: ``points``, ``colors``, ``valid`` (a bool mask of shape
        ``(P,)``), ``num_segments`` (integer >= 1), ``key``, ``iterations`` (integer >= 0),
        ``reseed`` (integer >= 0), ``min_points`` (integer >= 1), ``compactness``, ``spacing``,
        ``up``, ``viewpoint``.
    """
    check_cloud(points, colors, valid)
    num_segments = check_int(num_segments, "num_segments", 1)
    iterations = check_int(iterations, "iterations", 0)
    reseed = check_int(reseed, "reseed", 0)
    min_points = check_int(min_points, "min_points", 1, traced=True)
    check_key(key)
    check_positive(compactness, "compactness")
    check_positive(spacing, "spacing")
    check_vector(up, "up")
    if viewpoint is not None:
        check_vector(viewpoint, "viewpoint")
    check_extent(points, valid, np.float64(compactness) / np.float64(spacing))
    cloud = make_cloud(points, colors, valid)
    weight = jnp.asarray(compactness, cloud.points.dtype) / jnp.asarray(spacing, cloud.points.dtype)
    return _oversegment_jit(
        cloud=cloud,
        key=key,
        weight=weight,
        min_points=min_points,
        up=up,
        viewpoint=viewpoint,
        num_segments=num_segments,
        iterations=iterations,
        reseed=reseed,
    )


def track(
    points,
    colors,
    previous: Segmentation,
    *,
    valid=None,
    iterations: int = DEFAULT_TRACK_ITERATIONS,
    min_points=DEFAULT_MIN_POINTS,
    up=(0.0, 0.0, 1.0),
    viewpoint=None,
    passes: int = DEFAULT_TRACK_PASSES,
    regain: int = DEFAULT_TRACK_REGAIN,
    bandwidth=DEFAULT_MOTION_BANDWIDTH,
) -> Segmentation:
    """Clusters a new observation starting from ``previous``'s centres (section III-G).

    Segment ``i`` of the result continues segment ``i`` of ``previous``; the colour/space
    weight is ``previous.spatial_weight``. A segment that gets no points is empty
    (``valid`` False, ``counts`` 0) and keeps its previous centre; it is never relabelled.

    Plain k-means from the old centres loses segments when an object moves by more than
    about half a segment: its trailing segments end up empty or half-way. So ``passes`` more
    runs each start every centre shifted by the smoothed displacement of its neighbours of
    similar colour and position in the run before (Gaussian kernel of ``bandwidth`` in units
    of ``D``), so the segments of a pushed object move together; each pass closes part of the
    lag the one before left. Two segments of a pushed object can still merge (one takes the
    other's points, which is left empty and never seen moving); ``regain`` rounds re-seed such a
    segment where it would be had it moved with its nearest gaining neighbour, when the points
    there look more like it (:func:`regain_segments`). Cost: ``1 + passes + regain`` times the Lloyd
    steps.

    Args:
      points: ``(P, 3)`` metres; ``P`` may differ from the previous observation.
      colors: ``(P, 3)`` sRGB in [0, 1].
      previous: the previous :class:`Segmentation`.
      valid, iterations, min_points, up, viewpoint: as in :func:`oversegment`.
      passes: motion-propagated passes after the first (static, integer >= 0; 0: plain
        warm-started k-means).
      regain: rounds of re-seeding segments emptied by a merge (static, integer >= 0).
      bandwidth: kernel width of the propagation, CIELAB units (``D``).

    Returns:
      A :class:`Segmentation` with the same ``K``.
    """
    check_cloud(points, colors, valid)
    check_segmentation(previous, "previous")
    iterations = check_int(iterations, "iterations", 0)
    passes = check_int(passes, "passes", 0)
    regain = check_int(regain, "regain", 0)
    min_points = check_int(min_points, "min_points", 1, traced=True)
    check_vector(up, "up")
    if viewpoint is not None:
        check_vector(viewpoint, "viewpoint")
    cloud = make_cloud(points, colors, valid)
    check_positive(bandwidth, "bandwidth")
    return _track_jit(
        cloud=cloud,
        previous=previous,
        min_points=min_points,
        up=up,
        viewpoint=viewpoint,
        bandwidth=bandwidth,
        iterations=iterations,
        passes=passes,
        regain=regain,
    )
