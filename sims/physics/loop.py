"""The interaction loop of one trial (Algorithm 1 with real physics and a simulated camera).

Before the first action: observe from several viewpoints, merge, remove the table, over-segment
(`miil_jax.perception`), and fix the ground truth `g` of every segment from the majority object of
its points (segments with no points, too few, mostly table, or mixed objects are excluded, as in
the paper). Each action: push geometry of every segment (its centre, against its normal projected
on the table), feasibility (workspace box, IK reachable, reliable segment), the planner's choice,
the push executed by the arm, the scene settled, movement detected, the planner updated.

Movement modes:
  * ``perception``: observe again, track the segments (k-means started from the previous
    centres), a segment moved if its centre moved more than ``move_threshold``.
  * ``truth``: each segment is attached to the part carrying most of its points at the first
    observation; it moved if that point of the part moved more than ``move_threshold``. Each
    bit is then flipped with probability ``flip`` (the abstract study's observation noise). This
    separates physics from perception errors.

The perception-level step (observe, segment, candidate pushes, select, track, learn) is
`miil_jax.episode`, the same one a real robot runs; this module adds the simulator around it: the
scene and the arm (`PushEnv`), the camera, the ground truth, and the IK reachability of each push.
`make_loop` returns `init(key) -> Carry` and `act(carry, informed) -> (Carry, Record)` for one trial;
the study vmaps them over trials and jits them.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from miil_jax import episode, model, planner
from miil_jax.perception import REJECTIONS, Cloud, Push
from sims.physics import arm, camera
from sims.physics.env import PushEnv, State

__all__ = ["REJECTIONS", "Carry", "LoopConfig", "Record", "candidate_pushes", "make_loop", "segment_truth"]

# Why a candidate push was rejected (`Record.reason`): perception's reasons, then the arm's.
REJECTIONS = (*REJECTIONS, "unreachable")


class LoopConfig(NamedTuple):
    episode: episode.EpisodeConfig = episode.EpisodeConfig()  # perception and planning
    movement: str = "perception"  # or "truth"
    flip: float = 0.0  # truth mode only: probability of flipping each observed bit
    purity: float = 0.8  # a segment is mixed when its majority object has fewer points than this
    views: tuple = ((0.3, 0.0, 0.6), (0.35, -0.3, 0.5), (0.35, 0.3, 0.5))  # camera positions, m
    look_at: tuple = (0.6, 0.0, 0.03)
    camera: camera.CameraConfig = camera.CameraConfig()


class Carry(NamedTuple):
    state: State
    episode: episode.Episode  # the tracked segments and the planner
    g: jax.Array  # (K,) int32 ground-truth object of each segment
    evaluated: jax.Array  # (K,) bool segments counted in the error
    anchor_body: jax.Array  # (K,) int32 body carrying each segment (truth mode)
    anchor_local: jax.Array  # (K, 3) segment centre in that body's frame
    normal_local: jax.Array  # (K, 3) segment normal in that body's frame
    cloud: Cloud  # the latest observation (pushes are aimed from it)
    key: jax.Array


class Record(NamedTuple):
    error: jax.Array  # () average error per edge after the action
    pushed: jax.Array  # () int32
    moved: jax.Array  # (K,) bool, as observed (the planner's input)
    moved_truth: jax.Array  # (K,) bool, from the simulator (the segment's part moved)
    displacement: jax.Array  # (K,) m, observed centre displacement (truth mode: the true one)
    displacement_truth: jax.Array  # (K,) m, displacement of the segment's point of its part
    reliable: jax.Array  # (K,) bool, enough points before and after (truth mode: all True)
    feasible: jax.Array  # (K,) bool
    reason: jax.Array  # (K,) int32 why each push was rejected (index into REJECTIONS; 0: feasible)
    action: jax.Array  # (6,)
    stopped: jax.Array  # () bool: the force limit stopped the push
    unstable: jax.Array  # () bool: NaN or exploding state in this trial so far
    max_force: jax.Array  # ()


def _observe(env: PushEnv, cfg: LoopConfig, state: State, poses, key):
    """Renders every viewpoint and reduces them to one table-free cloud."""
    k_cam, k_obs = jax.random.split(key)
    images = env.render(state, poses, k_cam, cfg.camera)
    views = episode.Views(images.points, images.colors, images.valid, poses)
    return images, episode.observe(cfg.episode, views, k_obs)


def segment_truth(env: PushEnv, cfg: LoopConfig, images, obs, labels):
    """Majority object and part of every segment from the points' hit geoms.

    Returns:
      g (K,) int32 object (0 = table), evaluated (K,) bool, part (K,) int32 majority part.
    """
    k = cfg.episode.segments
    row = obs.index.reshape(-1)
    seg = jnp.where(row >= 0, labels[jnp.maximum(row, 0)], -1)
    seg = jnp.where(seg >= 0, seg, k)  # k collects points outside any segment
    objects = env.num_objects + 1
    point_object, point_part = env.point_truth(images)
    obj = jnp.clip(point_object, 0, objects - 1)
    hits = jax.ops.segment_sum(jax.nn.one_hot(obj, objects), seg, k + 1)[:k]  # (K, objects)
    total = hits.sum(1)
    g = jnp.argmax(hits, 1).astype(jnp.int32)
    pure = hits.max(1) >= cfg.purity * jnp.maximum(total, 1)
    evaluated = (total >= cfg.episode.min_points) & pure & (g > 0)
    part_hits = jax.ops.segment_sum(
        jax.nn.one_hot(point_part, env.num_parts) * (point_part >= 0)[:, None], seg, k + 1
    )
    part = jnp.argmax(part_hits[:k], 1).astype(jnp.int32)
    return g, evaluated, part


def candidate_pushes(env: PushEnv, cfg: LoopConfig, ep: episode.Episode, cloud: Cloud) -> Push:
    """The push of every segment (`episode.candidates`, aimed from `cloud` when `cfg.episode.aim`
    is set) with the arm's check added: every waypoint (approach, start, along) IK-reachable.
    `Push.reason` indexes this module's `REJECTIONS`."""
    push = episode.candidates(
        cfg.episode, ep, length=env.config.push_distance, approach=env.config.pre_distance, cloud=cloud
    )
    reachable = jax.vmap(lambda c, d: env.plan(c, d).reached)(push.contact, push.direction)
    reason = jnp.where((push.reason == 0) & ~reachable, REJECTIONS.index("unreachable"), push.reason)
    return push._replace(feasible=reason == 0, reason=reason)


def make_loop(env: PushEnv, cfg: LoopConfig):
    """Builds the traceable `init(key) -> Carry` and `act(carry, informed) -> (Carry, Record)`."""
    if cfg.movement not in ("perception", "truth"):
        raise ValueError(f"movement must be 'perception' or 'truth', got {cfg.movement!r}")
    if cfg.episode.segments < 2:
        raise ValueError(f"segments must be >= 2, got {cfg.episode.segments}")
    if not 0.0 <= cfg.flip <= 1.0:
        raise ValueError(f"flip must be in [0, 1], got {cfg.flip}")
    poses = env.camera_poses(cfg.views, cfg.look_at)
    threshold = cfg.episode.move_threshold

    def body_frames(state):
        return state.data.xpos, state.data.xmat

    def init(key, with_observation: bool = False):
        """The trial's first state; `with_observation` also returns the camera images and the
        merged cloud it was segmented from, `(carry, images, obs)`."""
        k_scene, k_obs, k_seg, k_loop = jax.random.split(key, 4)
        state = env.reset(k_scene)
        images, obs = _observe(env, cfg, state, poses, k_obs)
        ep = episode.begin(cfg.episode, obs, k_seg)
        seg = ep.segmentation
        g, evaluated, part = segment_truth(env, cfg, images, obs, seg.labels)
        body = env.part_body(part)
        xpos, xmat = body_frames(state)
        local = jnp.einsum("kji,kj->ki", xmat[body], seg.centers - xpos[body])
        normal_local = jnp.einsum("kji,kj->ki", xmat[body], seg.normals)
        carry = Carry(state, ep, g, evaluated & seg.reliable, body, local, normal_local, obs.cloud, k_loop)
        return (carry, images, obs) if with_observation else carry

    def error(carry):
        q = planner.posterior(carry.episode.planner)
        return model.average_edge_error(q, model.same_object(carry.g), carry.evaluated)

    def act(carry: Carry, informed):
        key, k_choose, k_obs, k_flip = jax.random.split(carry.key, 4)
        push = candidate_pushes(env, cfg, carry.episode, carry.cloud)
        feasible = push.feasible
        # If nothing is feasible (all segments lost), push any segment: the arm's IK then reports
        # the push as not reached and nothing moves; the trial goes on with an uninformative action.
        feasible = jnp.where(jnp.any(feasible), feasible, jnp.ones_like(feasible))
        pushed = episode.select(cfg.episode, carry.episode, k_choose, feasible, informed)
        action = jnp.concatenate([push.contact[pushed], push.direction[pushed]])
        state = env.step(carry.state, action)

        def anchors(s):
            xpos, xmat = body_frames(s)
            return xpos[carry.anchor_body] + jnp.einsum(
                "kij,kj->ki", xmat[carry.anchor_body], carry.anchor_local
            )

        world = anchors(state)
        # Ground-truth movement in both modes (perception mode reports its accuracy against it):
        # the point of the segment's part that carried its centre at the first observation.
        displacement_truth = jnp.linalg.norm(world - anchors(carry.state), axis=-1)
        moved_truth = displacement_truth > threshold
        if cfg.movement == "truth":
            moved = moved_truth ^ (jax.random.uniform(k_flip, moved_truth.shape) < cfg.flip)
            normals = jnp.einsum("kij,kj->ki", state.data.xmat[carry.anchor_body], carry.normal_local)
            seg = carry.episode.segmentation._replace(centers=world, normals=normals)
            ep = episode.learn(carry.episode, pushed, moved, seg)
            displacement, reliable = displacement_truth, jnp.ones_like(moved)
            # The next pushes are aimed from a new view of the scene (not needed otherwise).
            cloud = (
                carry.cloud if cfg.episode.aim is None else _observe(env, cfg, state, poses, k_obs)[1].cloud
            )
        else:
            _, obs = _observe(env, cfg, state, poses, k_obs)
            ep, seen = episode.update(cfg.episode, carry.episode, pushed, obs)
            moved, displacement, reliable = seen.moved, seen.displacement, seen.reliable
            cloud = obs.cloud
        carry = carry._replace(state=state, episode=ep, cloud=cloud, key=key)
        record = Record(
            error=error(carry),
            pushed=pushed,
            moved=moved,
            moved_truth=moved_truth,
            displacement=displacement,
            displacement_truth=displacement_truth,
            reliable=reliable,
            feasible=feasible,
            reason=push.reason,
            action=action,
            stopped=state.metrics["stopped"],
            unstable=state.metrics["unstable"],
            max_force=state.metrics["max_force"],
        )
        return carry, record

    full = arm.full_precision
    return full(init), full(act), full(error)
