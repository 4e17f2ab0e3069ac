"""Perception: RGB-D point clouds to tracked segments and observed movement (III-A, III-G).

The pipeline, all on fixed-shape arrays with validity masks (jit- and vmap-able):

1. :func:`observe_scene`: camera frame to robot frame, merge viewpoints, crop to the
   workspace, remove the table plane, voxel-grid downsample to ``max_points`` rows.
2. :func:`oversegment`: k-means on CIELAB colour and position (SLIC-like weight).
3. :func:`track`: the next observation clustered from the previous centres.
4. :func:`moved` / :func:`movement`: which segments' centres moved more than a threshold.
5. :func:`push_geometry`: contact, direction, start and end of a push per segment, and
   the planner's feasibility mask.

The public functions here validate their inputs eagerly when the values are concrete
(shape checks always run) and raise ``ValueError``; the traceable cores they call are
``jax.jit``-ed and live in the submodules. See ``docs/perception.md``.
"""

from __future__ import annotations

import functools
import warnings
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from miil_jax import _checks
from miil_jax.perception.cloud import (
    Cloud,
    Downsampled,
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
from miil_jax.perception.color import rgb_to_lab
from miil_jax.perception.motion import (
    DEFAULT_APPROACH,
    DEFAULT_MOVE_THRESHOLD,
    DEFAULT_PUSH_LENGTH,
    Movement,
    Push,
    movement,
    push_geometry,
)
from miil_jax.perception.segment import Segmentation, oversegment_cloud, track_cloud

__all__ = [
    "Cloud",
    "DEFAULT_APPROACH",
    "DEFAULT_COMPACTNESS",
    "DEFAULT_MOTION_BANDWIDTH",
    "DEFAULT_MOVE_THRESHOLD",
    "DEFAULT_PUSH_LENGTH",
    "DEFAULT_SPACING",
    "DEFAULT_TRACK_ITERATIONS",
    "Downsampled",
    "Movement",
    "Observation",
    "Plane",
    "Push",
    "Segmentation",
    "crop",
    "fit_table_plane",
    "make_cloud",
    "merge",
    "moved",
    "movement",
    "observe_scene",
    "oversegment",
    "pose_matrix",
    "push_geometry",
    "remove_table",
    "rgb_to_lab",
    "table_at_height",
    "track",
    "transform",
    "voxel_downsample",
]

DEFAULT_COMPACTNESS = 10.0  # SLIC's m, CIELAB units
DEFAULT_SPACING = 0.05  # SLIC's S, metres: the intended segment size
DEFAULT_ITERATIONS = 50  # Lloyd steps of a fresh over-segmentation: run it to convergence
DEFAULT_TRACK_ITERATIONS = 5  # from the previous centres; more steps let unmoved centres drift
DEFAULT_MIN_POINTS = 5
DEFAULT_MOTION_BANDWIDTH = 20.0  # CIELAB units: 2 x compactness, one segment of the same colour


def _check_cloud(points, colors, valid, leading: tuple[int, ...] = ()) -> int:
    """Shape checks always, value checks when concrete; returns P."""
    want = len(leading) + 2
    shape = np.shape(points)
    if len(shape) != want or shape[-1] != 3 or tuple(shape[: len(leading)]) != leading:
        lead = "".join(f"{n}, " for n in leading)
        hint = " (batch scenes with jax.vmap)" if len(shape) == want + 1 else ""
        raise ValueError(f"points must have shape ({lead}P, 3){hint}; got shape {shape}")
    if shape[-2] == 0:
        raise ValueError("points is an empty cloud (P = 0); pass at least one point (mask with valid)")
    if np.shape(colors) != shape:
        raise ValueError(f"colors must have the shape of points {shape}; got shape {np.shape(colors)}")
    if valid is not None and np.shape(valid) != shape[:-1]:
        raise ValueError(f"valid must have shape {shape[:-1]}; got shape {np.shape(valid)}")
    for name, x in (("points", points), ("colors", colors)):
        dtype = getattr(x, "dtype", None)
        if dtype is not None and not (np.issubdtype(dtype, np.floating) or np.issubdtype(dtype, np.integer)):
            raise ValueError(f"{name} must be a real numeric array; got dtype {dtype}")
    c = _checks.concrete(colors)
    if c is not None:
        c = c.astype(np.float64)
        ok = np.all(np.isfinite(c), -1)
        if valid is not None and _checks.concrete(valid) is not None:
            ok &= np.asarray(valid, bool)
        if np.any((c[ok] < -1e-6) | (c[ok] > 1 + 1e-6)):
            raise ValueError(
                f"colors must be sRGB in [0, 1] (got [{c[ok].min():g}, {c[ok].max():g}]); "
                "divide 8-bit colours by 255"
            )
    return shape[-2]


def _check_key(key) -> None:
    if key is None:
        raise ValueError("key is required (a jax.random key) for seeding")
    dtype = getattr(key, "dtype", None)
    if dtype is not None and jax.dtypes.issubdtype(dtype, jax.dtypes.prng_key):
        if np.shape(key) != ():
            raise ValueError(f"key must be a single PRNG key; got shape {np.shape(key)}")
        return
    if np.shape(key) != (2,) or dtype != np.uint32:
        raise ValueError(f"key must be a jax.random key; got {type(key).__name__} with shape {np.shape(key)}")


def _check_vector(x, name):
    if np.shape(x) != (3,):
        raise ValueError(f"{name} must have shape (3,); got {np.shape(x)}")
    v = _checks.concrete(x)
    if v is not None and not np.all(np.isfinite(v.astype(np.float64))):
        raise ValueError(f"{name} contains NaN or infinite values")


def _check_positive(x, name):
    v = _checks.concrete(x)
    if np.ndim(x) != 0:
        raise ValueError(f"{name} must be a scalar; got shape {np.shape(x)}")
    if v is not None and not (np.isfinite(float(v)) and float(v) > 0):
        raise ValueError(f"{name} must be a positive finite number; got {float(v)}")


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
) -> Segmentation:
    """Over-segments a cloud by k-means on CIELAB colour and position (section III-A).

    Distance ``D^2 = |dLab|^2 + (compactness / spacing)^2 |dx|^2`` (SLIC's form in 3-D):
    ``spacing`` metres cost as much as ``compactness`` CIELAB units. Seeds by k-means++
    with noise hashed from each point's values and ``key``, so the result is the same for
    any order of the points. Rows with NaN or infinite values, or ``valid`` False, are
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
      min_points: fewest points of a *reliable* segment.
      up: ``(3,)`` table normal, to orient segment normals.
      viewpoint: optional ``(3,)`` camera position; near-vertical normals are turned to it.

    Returns:
      A :class:`Segmentation` with ``K`` segments.
    """
    _check_cloud(points, colors, valid)
    if not isinstance(num_segments, int | np.integer) or num_segments < 1:
        raise ValueError(f"num_segments must be a positive integer; got {num_segments!r}")
    if not isinstance(iterations, int | np.integer) or iterations < 0:
        raise ValueError(f"iterations must be a non-negative integer; got {iterations!r}")
    _check_key(key)
    _check_positive(compactness, "compactness")
    _check_positive(spacing, "spacing")
    _check_vector(up, "up")
    if viewpoint is not None:
        _check_vector(viewpoint, "viewpoint")
    cloud = make_cloud(points, colors, valid)
    weight = jnp.asarray(compactness, cloud.points.dtype) / jnp.asarray(spacing, cloud.points.dtype)
    return oversegment_cloud(
        cloud,
        key,
        weight,
        min_points,
        up,
        viewpoint,
        num_segments=int(num_segments),
        iterations=int(iterations),
    )


def _check_segmentation(s, name) -> int:
    if not isinstance(s, Segmentation):
        raise ValueError(f"{name} must be a miil_jax.perception.Segmentation; got {type(s).__name__}")
    shape = np.shape(s.centers)
    if len(shape) != 2 or shape[1] != 3:
        raise ValueError(f"{name}.centers must have shape (K, 3); got {shape}")
    return shape[0]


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
    propagate: bool = True,
    bandwidth=DEFAULT_MOTION_BANDWIDTH,
) -> Segmentation:
    """Clusters a new observation starting from ``previous``'s centres (section III-G).

    Segment ``i`` of the result continues segment ``i`` of ``previous``; the colour/space
    weight is ``previous.spatial_weight``. A segment that gets no points is empty
    (``valid`` False, ``counts`` 0) and keeps its previous centre; it is never relabelled.

    Plain k-means from the old centres loses segments when an object moves by more than
    about half a segment: its trailing segments end up empty or half-way. With
    ``propagate`` (default) a second run starts every centre shifted by the smoothed
    displacement of its neighbours of similar colour and position from the first run
    (Gaussian kernel of ``bandwidth`` in units of ``D``), so the segments of a pushed
    object move together. Cost: twice the Lloyd steps.

    Args:
      points: ``(P, 3)`` metres; ``P`` may differ from the previous observation.
      colors: ``(P, 3)`` sRGB in [0, 1].
      previous: the previous :class:`Segmentation`.
      valid, iterations, min_points, up, viewpoint: as in :func:`oversegment`.
      propagate: run the second, motion-propagated pass (static).
      bandwidth: kernel width of the propagation, CIELAB units (``D``).

    Returns:
      A :class:`Segmentation` with the same ``K``.
    """
    _check_cloud(points, colors, valid)
    _check_segmentation(previous, "previous")
    if not isinstance(iterations, int | np.integer) or iterations < 0:
        raise ValueError(f"iterations must be a non-negative integer; got {iterations!r}")
    _check_vector(up, "up")
    if viewpoint is not None:
        _check_vector(viewpoint, "viewpoint")
    cloud = make_cloud(points, colors, valid)
    _check_positive(bandwidth, "bandwidth")
    return track_cloud(
        cloud,
        previous,
        min_points,
        up,
        viewpoint,
        bandwidth,
        iterations=int(iterations),
        propagate=bool(propagate),
    )


def moved(previous: Segmentation, current: Segmentation, threshold=DEFAULT_MOVE_THRESHOLD):
    """``(K,)`` bool: segments whose centre moved more than ``threshold`` metres (section III-G).

    Only reliable segments (at least ``min_points`` points in both observations) can be
    reported as moved; see :func:`movement` for the displacement and the reliability flags.
    """
    k = _check_segmentation(previous, "previous")
    if _check_segmentation(current, "current") != k:
        raise ValueError(f"previous has {k} segments but current has {np.shape(current.centers)[0]}")
    _check_positive(threshold, "threshold")
    return movement(previous, current, threshold).moved


class Observation(NamedTuple):
    """One observed scene in the robot frame, ready for :func:`oversegment` / :func:`track`."""

    cloud: Cloud  # (max_points,) voxel averages, padded; cloud.valid masks the padding
    plane: Plane  # the table plane that was removed
    index: jax.Array  # (V * P,) voxel row of every input point, -1 if removed or dropped
    num_voxels: jax.Array  # () occupied voxels; above max_points means voxels were dropped
    viewpoint: jax.Array  # (3,) mean camera position (origin when no poses are given)


@functools.partial(jax.jit, static_argnames=("max_points", "num_hypotheses", "sample_size", "known_table"))
def observe_cloud(
    points, colors, valid, poses, lower, upper, voxel_size, table_height, table_margin, key,
    *, max_points, num_hypotheses, sample_size, known_table,
):  # fmt: skip
    """Traceable core of :func:`observe_scene` for ``(V, P, 3)`` views and ``(V, 4, 4)`` poses."""
    views = make_cloud(points, colors, valid)
    views = jax.vmap(transform)(views, poses.astype(views.points.dtype))
    cloud = crop(merge(views), lower, upper)
    if known_table:
        plane = table_at_height(table_height, cloud.points.dtype)
    else:
        plane = fit_table_plane(cloud, key, num_hypotheses=num_hypotheses, sample_size=sample_size)
    cloud = remove_table(cloud, plane, table_margin)
    down = voxel_downsample(cloud, voxel_size, max_points)
    return Observation(down.cloud, plane, down.index, down.num_voxels, jnp.mean(poses[:, :3, 3], 0))


def observe_scene(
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
    single = np.ndim(points) == 2
    if single:
        points, colors = jnp.asarray(points)[None], jnp.asarray(colors)[None]
        valid = None if valid is None else jnp.asarray(valid)[None]
    views = np.shape(points)[0] if np.ndim(points) == 3 else 1
    _check_cloud(points, colors, valid, leading=(views,))
    if poses is None:
        poses = jnp.broadcast_to(jnp.eye(4), (views, 4, 4))
    else:
        poses = pose_matrix(poses)
        if np.shape(poses) == (4, 4):
            poses = jnp.broadcast_to(poses, (views, 4, 4))
        if np.shape(poses) != (views, 4, 4):
            raise ValueError(f"poses must have shape (4, 4) or ({views}, 4, 4); got {np.shape(poses)}")
        v = _checks.concrete(poses)
        if v is not None and not np.all(np.isfinite(v.astype(np.float64))):
            raise ValueError("poses contains NaN or infinite values")
    _check_vector(lower, "lower")
    _check_vector(upper, "upper")
    lo, hi = _checks.concrete(lower), _checks.concrete(upper)
    if lo is not None and hi is not None and np.any(lo >= hi):
        raise ValueError(f"workspace box is empty: lower {lo.tolist()} must be below upper {hi.tolist()}")
    _check_positive(voxel_size, "voxel_size")
    if not isinstance(max_points, int | np.integer) or max_points < 1:
        raise ValueError(f"max_points must be a positive integer; got {max_points!r}")
    known = table_height is not None
    if not known:
        _check_key(key)
    dtype = (
        jnp.asarray(points).dtype if jnp.issubdtype(jnp.asarray(points).dtype, jnp.floating) else jnp.float32
    )
    result = observe_cloud(
        points, colors, valid, poses, jnp.asarray(lower, dtype), jnp.asarray(upper, dtype),
        jnp.asarray(voxel_size, dtype), jnp.asarray(0.0 if table_height is None else table_height, dtype),
        jnp.asarray(table_margin, dtype), jax.random.key(0) if key is None else key,
        max_points=int(max_points), num_hypotheses=int(num_hypotheses), sample_size=int(sample_size),
        known_table=known,
    )  # fmt: skip
    n = _checks.concrete(result.num_voxels)
    if n is not None and int(n) > max_points:
        warnings.warn(
            f"observe_scene: {int(n)} occupied voxels exceed max_points = {max_points}; "
            f"{int(n) - max_points} (the highest) were dropped; raise max_points or voxel_size",
            stacklevel=2,
        )
    return result
