"""Algorithm 1 at the level of perception, written once for every robot, simulated or real.

``planner`` knows segments and counts; a robot sees point clouds. This module is the step in
between, as pure functions over arrays (jit- and vmap-able; the caller jits):

    obs = episode.prepare(cfg, views, key)              # merge the views, crop, drop the table
    ep = episode.begin(cfg, obs, key)                   # over-segment, planner.init
    loop:
        push = episode.candidates(cfg, ep, length=L, approach=A)   # a push per segment
        feasible = push.feasible & reachable            # the caller's: IK (simulator), safety (robot)
        pushed = episode.select(cfg, ep, key, feasible, informed)  # Algorithm 1, line 4
        ... the caller executes push[pushed] and observes again ...
        ep, seen = episode.after_push(cfg, ep, pushed, episode.prepare(cfg, views, key))

``after_push`` is ``track`` (the new cloud clustered from the old centres, docs/perception.md) then
``learn`` (the count update and EM, docs/model.md, sections 2 and 4). A caller that knows the
movement by other means (the simulator's ground truth) calls ``learn`` directly.

What a push looks like (its length, how far before the contact it starts) and which pushes the
arm can execute belong to whoever executes it, so they are arguments, not configuration.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from miil_jax import planner
from miil_jax.learning import Learning
from miil_jax.perception import (
    DEFAULT_RESEED_ROUNDS,
    DEFAULT_TRACK_PASSES,
    DEFAULT_TRACK_REGAIN,
    Aim,
    Cloud,
    Movement,
    Observation,
    Push,
    Segmentation,
    aim_pushes,
    movement_traced,
    oversegment_traced,
    prepare_scene_traced,
    push_geometry,
    track_traced,
)

__all__ = [
    "Episode",
    "EpisodeConfig",
    "Views",
    "after_push",
    "begin",
    "candidates",
    "learn",
    "prepare",
    "select",
    "sparse_look",
    "track",
]

UP = (0.0, 0.0, 1.0)  # the table normal in the robot base frame


class EpisodeConfig(NamedTuple):
    """Perception and planning settings of one episode (lengths in metres, robot base frame)."""

    segments: int = 30  # K
    move_threshold: float = 0.02  # a segment moved when its centre moved further
    voxel_size: float = 0.005  # docs/perception.md, "Where missed movement came from"
    max_points: int = 4096  # rows of the downsampled cloud
    compactness: float = 10.0  # SLIC's m, CIELAB units
    spacing: float = 0.04  # SLIC's S: the intended segment size
    kmeans_iterations: int = 10  # Lloyd steps of the first look's over-segmentation
    min_points: int = 5  # fewest points of a reliable segment
    reseed: int = DEFAULT_RESEED_ROUNDS  # first look: rounds of re-seeding segments under min_points
    track_passes: int = DEFAULT_TRACK_PASSES  # tracking: motion-propagated passes after the first
    track_regain: int = DEFAULT_TRACK_REGAIN  # tracking: rounds of re-seeding segments a merge emptied
    track_iterations: int = 10  # tracking: Lloyd steps a pass (5, track's own default: measured, not
    # adopted: informed ended worse on 4 of 5 seeds; docs/perception.md, "Where missed movement came from")
    workspace_lower: tuple = (0.3, -0.45, -0.05)
    workspace_upper: tuple = (0.95, 0.45, 0.4)
    table_height: float = 0.0  # the table plane z, known from calibration
    table_margin: float = 0.01  # points less than this above the table are dropped
    success_weighted: bool = False  # informed: weight the gain by the push's estimated success
    aim: Aim | None = None  # aim pushes from the cloud (perception.aim_pushes); None: centre and normal only
    learning: Learning = Learning()  # how EM refits after every push (docs/model.md, section 4)
    warmup: int = 0  # random pushes before the informed policy takes over


class Views(NamedTuple):
    """What the camera saw from ``V`` viewpoints (``P`` pixels each)."""

    points: jax.Array  # (V, P, 3) camera frame, metres; non-finite rows are holes
    colors: jax.Array  # (V, P, 3) sRGB in [0, 1]
    valid: jax.Array  # (V, P) bool
    poses: jax.Array  # (V, 4, 4) camera-to-base transforms


class Episode(NamedTuple):
    """What the robot knows: the tracked segments and the planner's state."""

    segmentation: Segmentation  # K segments in the base frame
    planner: planner.PlannerState


def prepare(cfg: EpisodeConfig, views: Views, key: jax.Array) -> Observation:
    """Merges the views into one table-free, downsampled cloud in the base frame (section III-A)."""
    dtype = views.points.dtype
    return prepare_scene_traced(
        points=views.points,
        colors=views.colors,
        valid=views.valid,
        poses=views.poses,
        lower=jnp.asarray(cfg.workspace_lower),
        upper=jnp.asarray(cfg.workspace_upper),
        voxel_size=jnp.asarray(cfg.voxel_size, dtype),
        table_height=jnp.asarray(cfg.table_height, dtype),
        table_margin=jnp.asarray(cfg.table_margin, dtype),
        key=key,
        max_points=cfg.max_points,
        num_hypotheses=1,
        sample_size=1,
        known_table=True,
    )


def begin(cfg: EpisodeConfig, obs: Observation, key: jax.Array) -> Episode:
    """Over-segments the first observation into ``cfg.segments`` segments; no pushes yet."""
    seg = oversegment_traced(
        cloud=obs.cloud,
        key=key,
        weight=cfg.compactness / cfg.spacing,
        min_points=cfg.min_points,
        up=jnp.asarray(UP),
        viewpoint=obs.viewpoint,
        num_segments=cfg.segments,
        iterations=cfg.kmeans_iterations,
        reseed=cfg.reseed,
    )
    return Episode(seg, planner.init(cfg.segments, cfg.learning.start(obs.cloud.points.dtype)))


def candidates(
    cfg: EpisodeConfig, ep: Episode, *, length: float, approach: float, cloud: Cloud | None = None
) -> Push:
    """The push of every segment (its centre, against its normal, section III-F).

    With ``cfg.aim``, each push is also aimed from ``cloud`` (the observation the segments were
    last tracked in): height, friction cone, a free path and no neighbour in the way
    (:func:`~miil_jax.perception.aim_pushes`; with ``cfg.aim.headings > 1`` the best of several
    candidate pushes per segment, side pushes through the point under its centre included).
    ``Push.feasible`` says only what perception knows;
    ``Push.reason`` why a push was rejected; the caller adds what the arm can do.
    """
    push = push_geometry(
        ep.segmentation, cfg.workspace_lower, cfg.workspace_upper, length=length, approach=approach
    )
    if cfg.aim is None:
        return push
    if cloud is None:
        raise ValueError("EpisodeConfig.aim needs the observed cloud: pass candidates(..., cloud=obs.cloud)")
    return aim_pushes(
        push,
        ep.segmentation,
        cloud,
        length=length,
        approach=approach,
        aim=cfg.aim,
        table_height=cfg.table_height,
        lower=cfg.workspace_lower,
        upper=cfg.workspace_upper,
    )


def select(cfg: EpisodeConfig, ep: Episode, key: jax.Array, feasible: jax.Array, informed) -> jax.Array:
    """The segment to push (Algorithm 1, line 4): ``informed`` (a traced bool) picks the policy.

    Both policies draw with the same ``key``, so paired trials differ only in the policy.
    """
    pick_informed = planner.select_traced(
        ep.planner, key, feasible, "informed", warmup=cfg.warmup, success_weighted=cfg.success_weighted
    )
    pick_random = planner.select_traced(ep.planner, key, feasible, "random")
    return jnp.where(informed, pick_informed, pick_random).astype(jnp.int32)


def track(cfg: EpisodeConfig, ep: Episode, obs: Observation) -> tuple[Segmentation, Movement]:
    """Tracks the segments into a new observation and says which moved (section III-G)."""
    seg = track_traced(
        cloud=obs.cloud,
        previous=ep.segmentation,
        min_points=cfg.min_points,
        up=jnp.asarray(UP),
        viewpoint=obs.viewpoint,
        iterations=cfg.track_iterations,
        passes=cfg.track_passes,
        regain=cfg.track_regain,
    )
    return seg, movement_traced(ep.segmentation, seg, cfg.move_threshold)


def learn(cfg: EpisodeConfig, ep: Episode, pushed, moved: jax.Array, segmentation: Segmentation) -> Episode:
    """Adds the push's outcome to the counts and refits as ``cfg.learning`` says (Algorithm 1,
    lines 3 and 7)."""
    return Episode(segmentation, planner.update_traced(ep.planner, pushed, moved, learning=cfg.learning))


def after_push(cfg: EpisodeConfig, ep: Episode, pushed, obs: Observation) -> tuple[Episode, Movement]:
    """``track`` then ``learn``: the perception-level half of an action after the push."""
    seg, seen = track(cfg, ep, obs)
    return learn(cfg, ep, pushed, seen.moved, seg), seen


def sparse_look(cfg: EpisodeConfig, obs: Observation, segmentation: Segmentation) -> str | None:
    """Why a look is too sparse to trust, or None (host-side: reads concrete arrays).

    A segment with fewer than ``cfg.min_points`` points is never seen moving, so every push that
    moves it is a missed movement (docs/perception.md, "Where missed movement came from"); voxels
    beyond ``cfg.max_points`` were dropped from the cloud, the highest first. Either is said.
    """
    counts = np.asarray(segmentation.counts)
    active = np.asarray(segmentation.active)
    few = int(((counts < cfg.min_points) & active).sum())
    voxels = int(np.asarray(obs.num_voxels))
    why = []
    if few:
        why.append(
            f"{few} of {counts.size} segments have fewer than {cfg.min_points} points "
            f"(their movement cannot be seen; {int(np.asarray(obs.cloud.valid).sum())} points in the cloud)"
        )
    if voxels > cfg.max_points:
        why.append(f"{voxels} occupied voxels, {voxels - cfg.max_points} beyond max_points dropped")
    return "; ".join(why) or None
