"""Point clouds in the robot frame: transform, merge, crop, table removal, voxel grid.

Section III-A: the robot's RGB-D camera gives clouds in its own frame; calibration maps
them to the robot frame, several viewpoints are merged, and points that are not on the
table in front of the robot are removed. Everything here works on fixed-size arrays with a
validity mask (depth cameras have holes), so it traces once and vmaps over scenes. The
robot frame has ``z`` up; the table normal is estimated or given.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

__all__ = [
    "Cloud",
    "Downsampled",
    "Plane",
    "crop",
    "fit_table_plane",
    "make_cloud",
    "merge",
    "pose_matrix",
    "remove_table",
    "table_at_height",
    "transform",
    "voxel_downsample",
]


class Cloud(NamedTuple):
    """A point cloud with a validity mask; invalid rows are padding and carry no meaning."""

    points: jax.Array  # (P, 3) metres
    colors: jax.Array  # (P, 3) sRGB in [0, 1]
    valid: jax.Array  # (P,) bool


class Plane(NamedTuple):
    """The table plane ``{p : normal . p = height}``, ``normal`` a unit vector pointing up."""

    normal: jax.Array  # (3,)
    height: jax.Array  # ()
    inliers: jax.Array  # () fraction of the RANSAC sample within the threshold (1 if given)


def make_cloud(points, colors, valid=None) -> Cloud:
    """Builds a :class:`Cloud`; rows with a non-finite coordinate or colour are marked invalid.

    Args:
      points: ``(..., P, 3)`` metres.
      colors: ``(..., P, 3)`` sRGB in [0, 1] (clipped).
      valid: optional ``(..., P)`` bool; all True when omitted.

    Returns:
      A :class:`Cloud` whose invalid rows hold zeros (never NaN).
    """
    points = jnp.asarray(points)
    if not jnp.issubdtype(points.dtype, jnp.floating):
        points = points.astype(jnp.float32)
    colors = jnp.asarray(colors, points.dtype)
    ok = jnp.all(jnp.isfinite(points), -1) & jnp.all(jnp.isfinite(colors), -1)
    if valid is not None:
        ok = ok & jnp.asarray(valid, bool)
    points = jnp.where(ok[..., None], points, 0.0)
    colors = jnp.where(ok[..., None], jnp.clip(colors, 0.0, 1.0), 0.0)
    return Cloud(points, colors, ok)


def pose_matrix(pose):
    """Returns a ``(4, 4)`` homogeneous transform from a ``(4, 4)`` matrix or a pair ``(R, t)``."""
    if isinstance(pose, tuple | list):
        rotation, translation = (jnp.asarray(x) for x in pose)
        top = jnp.concatenate([rotation, translation[..., :, None]], axis=-1)
        bottom = jnp.broadcast_to(jnp.array([0.0, 0.0, 0.0, 1.0], top.dtype), top.shape[:-2] + (1, 4))
        return jnp.concatenate([top, bottom], axis=-2)
    return jnp.asarray(pose)


def transform(cloud: Cloud, pose) -> Cloud:
    """Maps a cloud from the camera frame to the robot frame, ``p' = R p + t``.

    Args:
      cloud: a :class:`Cloud` with ``(P, 3)`` points in the camera frame.
      pose: the camera pose in the robot frame, ``(4, 4)`` or ``(R (3, 3), t (3,))``.

    Returns:
      The cloud in the robot frame (mask unchanged).
    """
    m = pose_matrix(pose).astype(cloud.points.dtype)
    points = cloud.points @ m[:3, :3].T + m[None, :3, 3]
    return cloud._replace(points=jnp.where(cloud.valid[:, None], points, 0.0))


def merge(clouds: Cloud) -> Cloud:
    """Merges ``V`` stacked viewpoints ``(V, P, 3)`` into one cloud ``(V * P, 3)``."""
    return Cloud(clouds.points.reshape(-1, 3), clouds.colors.reshape(-1, 3), clouds.valid.reshape(-1))


def crop(cloud: Cloud, lower, upper) -> Cloud:
    """Invalidates points outside the axis-aligned workspace box ``[lower, upper]`` (metres, (3,))."""
    lower, upper = jnp.asarray(lower)[None], jnp.asarray(upper)[None]
    inside = jnp.all((cloud.points >= lower) & (cloud.points <= upper), -1)
    return cloud._replace(valid=cloud.valid & inside)


def fit_table_plane(
    cloud: Cloud,
    key,
    *,
    num_hypotheses: int = 128,
    sample_size: int = 2048,
    threshold: float = 0.005,
    max_tilt_deg: float = 30.0,
) -> Plane:
    """Fits the dominant near-horizontal plane with RANSAC, refined by least squares.

    Hypotheses are planes through three points of a random sample of the valid points;
    planes tilted more than ``max_tilt_deg`` from horizontal are rejected (box faces are
    planes too); the best one by inlier count is refit to its inliers (smallest principal
    axis of their scatter).

    Args:
      cloud: ``(P,)`` cloud in the robot frame (``z`` up).
      key: PRNG key for the sample and the hypotheses.
      num_hypotheses: number of three-point hypotheses (static).
      sample_size: points scored per hypothesis (static); cost is ``num_hypotheses * sample_size``.
      threshold: inlier distance in metres.
      max_tilt_deg: largest angle between the plane normal and ``z``.

    Returns:
      The :class:`Plane`, normal pointing up. With no valid points the result is ``z = 0``
      with ``inliers = 0``.
    """
    dtype = cloud.points.dtype
    k_sample, k_hyp = jax.random.split(key)
    weights = cloud.valid.astype(dtype)
    any_valid = jnp.any(cloud.valid)
    weights = jnp.where(any_valid, weights, 1.0)
    sample = jax.random.choice(
        k_sample, cloud.points.shape[0], (sample_size,), replace=True, p=weights / jnp.sum(weights)
    )
    pts = cloud.points[sample]  # (S, 3)
    tri = jax.random.randint(k_hyp, (num_hypotheses, 3), 0, sample_size)
    a, b, c = pts[tri[:, 0]], pts[tri[:, 1]], pts[tri[:, 2]]
    normal = jnp.cross(b - a, c - a)
    norm = jnp.linalg.norm(normal, axis=-1, keepdims=True)
    normal = normal / jnp.maximum(norm, 1e-12)
    normal = normal * jnp.where(normal[:, 2:3] < 0, -1.0, 1.0)
    height = jnp.sum(normal * a, -1)
    ok = (norm[:, 0] > 1e-9) & (normal[:, 2] >= jnp.cos(jnp.deg2rad(max_tilt_deg)))
    dist = jnp.abs(pts @ normal.T - height[None])  # (S, H)
    score = jnp.where(ok, jnp.sum(dist < threshold, 0), -1)
    best = jnp.argmax(score)
    inlier = dist[:, best] < threshold
    w = inlier.astype(dtype)
    count = jnp.maximum(jnp.sum(w), 1.0)
    centroid = jnp.sum(pts * w[:, None], 0) / count
    d = (pts - centroid[None]) * w[:, None]
    _, vecs = jnp.linalg.eigh(d.T @ d)
    refined = vecs[:, 0] * jnp.where(vecs[2, 0] < 0, -1.0, 1.0)
    # Keep the three-point plane when the refit is degenerate (fewer than 3 inliers).
    use_refit = jnp.sum(w) >= 3
    n = jnp.where(use_refit, refined, normal[best])
    h = jnp.where(use_refit, n @ centroid, height[best])
    good = any_valid & (score[best] > 0)
    z = jnp.array([0.0, 0.0, 1.0], dtype)
    return Plane(
        jnp.where(good, n, z), jnp.where(good, h, 0.0).astype(dtype), jnp.sum(w) / sample_size * good
    )


def table_at_height(height, dtype=jnp.float32) -> Plane:
    """A known horizontal table ``z = height`` (metres), the alternative to :func:`fit_table_plane`."""
    return Plane(jnp.array([0.0, 0.0, 1.0], dtype), jnp.asarray(height, dtype), jnp.asarray(1.0, dtype))


def remove_table(cloud: Cloud, plane: Plane, margin: float = 0.01) -> Cloud:
    """Invalidates the table and everything below it: keeps points more than ``margin`` above."""
    above = cloud.points @ plane.normal - plane.height > margin
    return cloud._replace(valid=cloud.valid & above)


class Downsampled(NamedTuple):
    """A voxel-grid average of a cloud, padded to ``max_points`` rows."""

    cloud: Cloud  # (max_points,) one row per occupied voxel, then padding
    index: jax.Array  # (P,) int32 row of each input point's voxel; -1 if invalid or dropped
    num_voxels: jax.Array  # () int32 occupied voxels; more than max_points means some were dropped


def voxel_downsample(cloud: Cloud, voxel_size: float, max_points: int) -> Downsampled:
    """Averages the points and colours in each occupied voxel of a world-aligned grid.

    The grid is aligned to the robot frame's origin (voxel ``floor(p / voxel_size)``), so
    a static part of the scene falls in the same voxels in every observation. Rows come in
    voxel order (``z`` slowest), which makes the output independent of the input order.
    When more than ``max_points`` voxels are occupied, the last ones in that order (the
    highest) are dropped; ``num_voxels`` reports it. The cost is one sort of ``P`` keys and a
    binary search of each.

    Args:
      cloud: ``(P,)`` input cloud.
      voxel_size: edge of a voxel in metres.
      max_points: rows of the output (static).

    Returns:
      A :class:`Downsampled`. The grid over the valid points' bounding box must have fewer
      than 2^31 cells (about 12 m on a side at 1 cm).
    """
    key = _voxel_keys(cloud, voxel_size)
    slot, num_voxels = _voxel_slots(key, max_points)
    num = cloud.points.shape[0]
    counts = jax.ops.segment_sum(jnp.ones((num,), cloud.points.dtype), slot, max_points)
    psum = jax.ops.segment_sum(cloud.points, slot, max_points)
    csum = jax.ops.segment_sum(cloud.colors, slot, max_points)
    denom = jnp.maximum(counts, 1.0)[:, None]
    out = Cloud(psum / denom, jnp.clip(csum / denom, 0.0, 1.0), counts > 0)
    return Downsampled(out, jnp.where(slot < max_points, slot, -1), num_voxels)


_BIG = jnp.iinfo(jnp.int32).max  # the key of an invalid point (`_voxel_keys`): it sorts last


def _voxel_keys(cloud: Cloud, voxel_size) -> jax.Array:
    """(P,) int32 each point's voxel as one number over the valid points' bounding box (``z``
    slowest); ``_BIG`` for invalid points."""
    cell = jnp.floor(cloud.points / voxel_size).astype(jnp.int32)
    lo = jnp.min(jnp.where(cloud.valid[:, None], cell, _BIG), 0)
    hi = jnp.max(jnp.where(cloud.valid[:, None], cell, -_BIG), 0)
    any_valid = jnp.any(cloud.valid)
    lo, hi = jnp.where(any_valid, lo, 0), jnp.where(any_valid, hi, 0)
    dims = jnp.maximum(hi - lo + 1, 1)
    rel = jnp.clip(cell - lo[None], 0, (dims - 1)[None])
    key = rel[:, 0] + dims[0] * (rel[:, 1] + dims[1] * rel[:, 2])
    return jnp.where(cloud.valid, key, _BIG)


def _voxel_slots(key, max_points: int):
    """((P,) int32 each point's output row, ``max_points`` and above dropped; () int32 occupied
    voxels). A point's row is the rank of its voxel among the occupied ones: the keys sorted alone (a
    CPU sorts one int32 operand about 6x faster than keys with their indices), each key's rank, and
    every point's key found again in the sorted ones (benchmarks/bench_study_parts.py; same rows)."""
    sorted_key = lax.sort(key)
    new = jnp.concatenate([jnp.ones((1,), bool), sorted_key[1:] != sorted_key[:-1]])
    rank = jnp.cumsum(new.astype(jnp.int32)) - 1
    slot = rank[jnp.searchsorted(sorted_key, key, side="left", method="scan")]
    num_voxels = jnp.sum(new & (sorted_key != _BIG)).astype(jnp.int32)
    return jnp.where(key == _BIG, max_points, slot), num_voxels
