"""Camera clouds to one table-free, downsampled cloud in the robot frame (section III-A).

:func:`prepare_scene` checks its inputs and calls :func:`prepare_scene_traced` through a
``jax.jit``: camera frame to robot frame, merge viewpoints, crop to the workspace, remove
the table plane, voxel-grid downsample to ``max_points`` rows.
"""

from __future__ import annotations

import warnings
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from miil_jax._checks import (
    check_cloud,
    check_int,
    check_key,
    check_positive,
    check_scalar,
    check_vector,
    concrete,
    jitted,
    shape_of,
)
from miil_jax.perception.cloud import (
    Cloud,
    Plane,
    crop,
    fit_table_plane,
    make_cloud,
    merge,
    pose_matrix,
    remove_table,
    table_at_height,
    transform,
    voxel_downsample,
)

__all__ = ["Observation", "prepare_scene", "prepare_scene_traced"]


class Observation(NamedTuple):
    """One observed scene in the robot frame, ready for :func:`oversegment` / :func:`track`."""

    cloud: Cloud  # (max_points,) voxel averages, padded; cloud.valid masks the padding
    plane: Plane  # the table plane that was removed
    index: jax.Array  # (V * P,) voxel row of every input point, -1 if removed or dropped
    num_voxels: jax.Array  # () occupied voxels; above max_points means voxels were dropped
    viewpoint: jax.Array  # (3,) mean camera position (origin when no poses are given)


def prepare_scene_traced(
    points, colors, valid, poses, lower, upper, voxel_size, table_height, table_margin, key,
    *, max_points, num_hypotheses, sample_size, known_table,
):  # fmt: skip
    """Traceable core of :func:`prepare_scene` for ``(V, P, 3)`` views and ``(V, 4, 4)`` poses.

    ``max_points``, ``num_hypotheses``, ``sample_size`` and ``known_table`` must be static.
    """
    views = make_cloud(points, colors, valid)
    views = jax.vmap(transform)(views, poses.astype(views.points.dtype))
    cloud = crop(merge(views), lower, upper)
    if known_table:
        plane = table_at_height(table_height, cloud.points.dtype)
    else:
        plane = fit_table_plane(cloud, key, num_hypotheses=num_hypotheses, sample_size=sample_size)
    cloud = remove_table(cloud, plane, table_margin)
    down = voxel_downsample(cloud, voxel_size, max_points)
    return Observation(
        cloud=down.cloud,
        plane=plane,
        index=down.index,
        num_voxels=down.num_voxels,
        viewpoint=jnp.mean(poses[:, :3, 3], 0),
    )


_prepare_scene_jit = jitted(
    prepare_scene_traced, static_argnames=("max_points", "num_hypotheses", "sample_size", "known_table")
)


def prepare_scene(
    points,
    colors,
    valid=None,
    *,
    poses=None,
    lower,
    upper,
    voxel_size=0.01,
    max_points: int = 4096,
    table_height=None,
    table_margin=0.01,
    key=None,
    num_hypotheses: int = 128,
    sample_size: int = 2048,
) -> Observation:
    """Camera clouds to one downsampled, table-free cloud in the robot frame (section III-A).

    Args:
      points: ``(P, 3)`` or ``(V, P, 3)`` camera-frame points in metres (robot frame when
        ``poses`` is None); non-finite rows are holes and ignored.
      colors: same shape, sRGB in [0, 1].
      valid: optional ``(P,)`` or ``(V, P)`` bool.
      poses: camera poses in the robot frame, ``(4, 4)`` / ``(V, 4, 4)`` or ``(R, t)``.
      lower, upper: ``(3,)`` workspace box, metres.
      voxel_size: voxel edge in metres.
      max_points: rows of the output cloud (static).
      table_height: known table height ``z`` in metres; None fits the plane by RANSAC.
      table_margin: points less than this above the table are removed, metres.
      key: PRNG key for RANSAC (required when ``table_height`` is None).
      num_hypotheses, sample_size: RANSAC effort (static).

    Returns:
      An :class:`Observation`. If a concrete result has more voxels than ``max_points``, a
      warning says how many were dropped.
    """
    single = len(shape_of(points, "points")) == 2
    if single:
        check_cloud(points, colors, valid)
        points, colors = jnp.asarray(points)[None], jnp.asarray(colors)[None]
        valid = None if valid is None else jnp.asarray(valid)[None]
    views = shape_of(points, "points")[0] if len(shape_of(points, "points")) == 3 else 1
    check_cloud(points, colors, valid, leading=(views,))
    if poses is None:
        poses = jnp.broadcast_to(jnp.eye(4), (views, 4, 4))
    else:
        poses = pose_matrix(poses)
        if np.shape(poses) == (4, 4):
            poses = jnp.broadcast_to(poses, (views, 4, 4))
        if np.shape(poses) != (views, 4, 4):
            raise ValueError(f"poses must have shape (4, 4) or ({views}, 4, 4); got {np.shape(poses)}")
        v = concrete(poses)
        if v is not None and not np.all(np.isfinite(v.astype(np.float64))):
            raise ValueError("poses contains NaN or infinite values")
    check_vector(lower, "lower")
    check_vector(upper, "upper")
    lo, hi = concrete(lower), concrete(upper)
    if lo is not None and hi is not None and np.any(lo >= hi):
        raise ValueError(f"workspace box is empty: lower {lo.tolist()} must be below upper {hi.tolist()}")
    check_positive(voxel_size, "voxel_size")
    max_points = check_int(max_points, "max_points", 1)
    check_scalar(table_margin, "table_margin")
    known = table_height is not None
    if known:
        check_scalar(table_height, "table_height")
    else:
        check_key(key)
    num_hypotheses = check_int(num_hypotheses, "num_hypotheses", 1)
    sample_size = check_int(sample_size, "sample_size", 1)
    dtype = (
        jnp.asarray(points).dtype if jnp.issubdtype(jnp.asarray(points).dtype, jnp.floating) else jnp.float32
    )
    result = _prepare_scene_jit(
        points=points,
        colors=colors,
        valid=valid,
        poses=poses,
        lower=jnp.asarray(lower, dtype),
        upper=jnp.asarray(upper, dtype),
        voxel_size=jnp.asarray(voxel_size, dtype),
        table_height=jnp.asarray(0.0 if table_height is None else table_height, dtype),
        table_margin=jnp.asarray(table_margin, dtype),
        key=jax.random.key(0) if key is None else key,
        max_points=int(max_points),
        num_hypotheses=int(num_hypotheses),
        sample_size=int(sample_size),
        known_table=known,
    )
    n = concrete(result.num_voxels)
    if n is not None and int(n) > max_points:
        warnings.warn(
            f"prepare_scene: {int(n)} occupied voxels exceed max_points = {max_points}; "
            f"{int(n) - max_points} (the highest) were dropped; raise max_points or voxel_size",
            stacklevel=2,
        )
    return result
