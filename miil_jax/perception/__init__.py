"""Perception: RGB-D point clouds to tracked segments and observed movement (III-A, III-G).

The pipeline, all on fixed-shape arrays with validity masks (jit- and vmap-able):

1. :func:`prepare_scene` (``prepare``): camera frame to robot frame, merge viewpoints, crop
   to the workspace, remove the table plane, voxel-grid downsample to ``max_points`` rows.
2. :func:`oversegment` (``segment``): k-means on CIELAB colour and position (SLIC-like weight).
3. :func:`track` (``segment``): the next observation clustered from the previous centres.
4. :func:`moved` / :func:`movement` (``motion``): which segments' centres moved more than a
   threshold.
5. :func:`push_geometry` (``aim``): contact, direction, start and end of a push per
   segment, and the planner's feasibility mask; :func:`aim_pushes` (``aim``) aims them.

Naming: a public function ``f`` is the checked entry point (shapes always, values when
concrete; ``ValueError`` naming the argument); ``f_traced`` is its traceable core, with no
value checks and no ``jax.jit`` of its own, for callers that trace and jit themselves. See
``docs/perception.md``. This module only re-exports; the code lives in the submodules.
"""

from __future__ import annotations

from miil_jax.perception.aim import (
    DEFAULT_APPROACH,
    DEFAULT_PUSH_LENGTH,
    REJECTIONS,
    SIDE_AIM,
    Aim,
    Push,
    aim_pushes,
    push_geometry,
)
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
from miil_jax.perception.color import rgb_to_lab, rgb_to_lab_traced
from miil_jax.perception.motion import DEFAULT_MOVE_THRESHOLD, Movement, moved, movement, movement_traced
from miil_jax.perception.prepare import Observation, prepare_scene, prepare_scene_traced
from miil_jax.perception.segment import (
    DEFAULT_COMPACTNESS,
    DEFAULT_ITERATIONS,
    DEFAULT_MIN_POINTS,
    DEFAULT_MOTION_BANDWIDTH,
    DEFAULT_RESEED_ROUNDS,
    DEFAULT_SPACING,
    DEFAULT_TRACK_ITERATIONS,
    DEFAULT_TRACK_PASSES,
    DEFAULT_TRACK_REGAIN,
    Segmentation,
    oversegment,
    oversegment_traced,
    track,
    track_traced,
)

__all__ = [
    "Cloud",
    "DEFAULT_APPROACH",
    "DEFAULT_COMPACTNESS",
    "DEFAULT_ITERATIONS",
    "DEFAULT_MIN_POINTS",
    "DEFAULT_MOTION_BANDWIDTH",
    "DEFAULT_MOVE_THRESHOLD",
    "DEFAULT_RESEED_ROUNDS",
    "DEFAULT_PUSH_LENGTH",
    "DEFAULT_SPACING",
    "DEFAULT_TRACK_ITERATIONS",
    "DEFAULT_TRACK_PASSES",
    "DEFAULT_TRACK_REGAIN",
    "Downsampled",
    "Movement",
    "Observation",
    "Plane",
    "Push",
    "REJECTIONS",
    "SIDE_AIM",
    "Aim",
    "aim_pushes",
    "Segmentation",
    "crop",
    "fit_table_plane",
    "make_cloud",
    "merge",
    "moved",
    "movement",
    "movement_traced",
    "prepare_scene",
    "prepare_scene_traced",
    "oversegment",
    "oversegment_traced",
    "pose_matrix",
    "push_geometry",
    "remove_table",
    "rgb_to_lab",
    "rgb_to_lab_traced",
    "table_at_height",
    "track",
    "track_traced",
    "transform",
    "voxel_downsample",
]
