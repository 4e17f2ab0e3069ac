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

The stages know no engine, and both engines call the same ones: `start` (the first look, the
segments and their truth), `choose` (the candidates, the planner's push) and `after_push` (the
look after the push, then `learn`). An engine brings its camera as `render(key) -> camera.Image`
of every view and its body frames as `frames(state) -> (xpos, xmat)`.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from miil_jax import episode, model, planner
from miil_jax.perception import REJECTIONS, Cloud, Push
from robots import kinematics
from sims.physics import camera
from sims.physics.env import PushEnv, PushSetup, State

__all__ = [
    "REJECTIONS", "Carry", "Chosen", "Keys", "LoopConfig", "Record", "after_push", "candidate_pushes",
    "check_config", "choose", "error", "learn", "look", "make_loop", "needs_look_after", "observe",
    "segment_truth", "start",
]  # fmt: skip

# Why a candidate push was rejected (`Record.reason`): perception's reasons, then the arm's.
REJECTIONS = (*REJECTIONS, "unreachable")


class LoopConfig(NamedTuple):
    """How a trial perceives, plans and judges movement (static; the environment's own settings
    are `env.EnvConfig`)."""

    episode: episode.EpisodeConfig = episode.EpisodeConfig()  # perception and planning
    movement: str = "perception"  # or "truth"
    flip: float = 0.0  # truth mode only: probability of flipping each observed bit
    purity: float = 0.8  # a segment is mixed when its majority object has fewer points than this
    views: tuple = ((0.3, 0.0, 0.6), (0.35, -0.3, 0.5), (0.35, 0.3, 0.5))  # camera positions, m
    look_at: tuple = (0.6, 0.0, 0.03)
    camera: camera.CameraConfig = camera.CameraConfig()


class Carry(NamedTuple):
    """The loop state of one trial between actions (a pytree; the study vmaps it over trials).

    K is `LoopConfig.episode.segments`. `state` is the engine's state of the scene: `env.State`
    on MJX, `native.Snapshot` on the native engine.
    """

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
    """What one action of one trial did and saw (`learn`'s second result; K segments)."""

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


def observe(cfg: LoopConfig, render, poses, key) -> tuple[camera.Image, episode.Observation]:
    """A look at the scene: `render(key) -> camera.Image` of every viewpoint at `poses` (V, 4, 4)
    (the engine's camera), then `look` of the images; `(images, obs)`."""
    k_cam, k_obs = jax.random.split(key)
    images = render(k_cam)
    return images, look(cfg, images, poses, k_obs)


def look(cfg: LoopConfig, images: camera.Image, poses, key) -> episode.Observation:
    """One table-free cloud of the images of every viewpoint (V, ...) taken at `poses` (V, 4, 4)."""
    views = episode.Views(images.points, images.colors, images.valid, poses)
    return episode.prepare(cfg.episode, views, key)


def needs_look_after(cfg: LoopConfig) -> bool:
    """Whether an action observes the scene after its push (perception movement, or aimed pushes
    in truth mode, which aim from a new view)."""
    return cfg.movement != "truth" or cfg.episode.aim is not None


def segment_truth(env: PushSetup, cfg: LoopConfig, images, obs, labels):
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


def candidate_pushes(env: PushSetup, cfg: LoopConfig, ep: episode.Episode, cloud: Cloud) -> Push:
    """The push of every segment (`episode.candidates`, aimed from `cloud` when `cfg.episode.aim`
    is set) with the arm's check added: every waypoint (approach, start, along) IK-reachable.
    `Push.reason` indexes this module's `REJECTIONS`."""
    push = episode.candidates(
        cfg.episode, ep, length=env.config.push_distance, approach=env.config.pre_distance, cloud=cloud
    )
    reachable = jax.vmap(lambda c, d: env.plan(c, d).reached)(push.contact, push.direction)
    reason = jnp.where((push.reason == 0) & ~reachable, REJECTIONS.index("unreachable"), push.reason)
    return push._replace(feasible=reason == 0, reason=reason)


def check_config(cfg: LoopConfig) -> None:
    """Raises `ValueError` for a loop configuration no engine can run."""
    if cfg.movement not in ("perception", "truth"):
        raise ValueError(f"movement must be 'perception' or 'truth', got {cfg.movement!r}")
    if cfg.episode.segments < 2:
        raise ValueError(f"segments must be >= 2, got {cfg.episode.segments}")
    if not 0.0 <= cfg.flip <= 1.0:
        raise ValueError(f"flip must be in [0, 1], got {cfg.flip}")


class Keys(NamedTuple):
    """The keys of one action, split from the trial's key before the push."""

    carry: jax.Array  # the trial's key after this action
    look: jax.Array  # the observation after the push
    flip: jax.Array  # truth mode's flipped bits


class Chosen(NamedTuple):
    """The push `choose` picked for one action, and what the stage after it needs."""

    pushed: jax.Array  # () int32 the pushed segment
    action: jax.Array  # (6,) its contact and direction
    push: Push  # every candidate (feasible as the planner saw it, the reasons)
    keys: Keys


def start(env: PushSetup, cfg: LoopConfig, state, frames, render, poses, k_obs, k_seg, k_loop):
    """The trial's first loop state from its first look (any engine): `(carry, images, obs)`.

    Args:
      state: the engine's state of the scene (kept in the carry); frames: the engine's
        `frames(state) -> (xpos (nbody, 3), xmat (nbody, 3, 3))` of its bodies; render, poses: the
        engine's camera (`observe`); k_obs, k_seg, k_loop: the keys of the look, the segmentation
        and the loop.
    """
    images, obs = observe(cfg, render, poses, k_obs)
    ep = episode.begin(cfg.episode, obs, k_seg)
    seg = ep.segmentation
    g, evaluated, part = segment_truth(env=env, cfg=cfg, images=images, obs=obs, labels=seg.labels)
    body = env.part_body(part)
    xpos, xmat = frames(state)
    local = jnp.einsum("kji,kj->ki", xmat[body], seg.centers - xpos[body])
    normal_local = jnp.einsum("kji,kj->ki", xmat[body], seg.normals)
    carry = Carry(
        state=state,
        episode=ep,
        g=g,
        evaluated=evaluated & seg.reliable,
        anchor_body=body,
        anchor_local=local,
        normal_local=normal_local,
        cloud=obs.cloud,
        key=k_loop,
    )
    return carry, images, obs


def choose(env: PushSetup, cfg: LoopConfig, carry: Carry, informed) -> Chosen:
    """The planner's push of this action (any engine)."""
    key, k_choose, k_obs, k_flip = jax.random.split(carry.key, 4)
    push = candidate_pushes(env, cfg, carry.episode, carry.cloud)
    feasible = push.feasible
    # If nothing is feasible (all segments lost), push any segment: the arm's IK then reports
    # the push as not reached and nothing moves; the trial goes on with an uninformative action.
    feasible = jnp.where(jnp.any(feasible), feasible, jnp.ones_like(feasible))
    push = push._replace(feasible=feasible)
    pushed = episode.select(
        cfg=cfg.episode, ep=carry.episode, key=k_choose, feasible=feasible, informed=informed
    )
    action = jnp.concatenate([push.contact[pushed], push.direction[pushed]])
    return Chosen(pushed=pushed, action=action, push=push, keys=Keys(key, k_obs, k_flip))


def after_push(cfg: LoopConfig, carry: Carry, chosen: Chosen, state, frames, metrics, render, poses):
    """The stage after the push, the same on every engine: a look at the scene when
    `needs_look_after` (`observe` with the engine's `render` and `poses`), then `learn` from the body
    frames before and after the push (the engine's `frames(state)`). `(Carry, Record)`."""
    obs = observe(cfg, render, poses, chosen.keys.look)[1] if needs_look_after(cfg) else None
    return learn(cfg, carry, chosen, state, frames(carry.state), frames(state), metrics, obs)


def learn(cfg: LoopConfig, carry: Carry, chosen: Chosen, state, before, after, metrics, obs):
    """The loop state and record after the push (any engine; `after_push` looks, then calls it).

    Args:
      chosen: the push (`choose`); state: the engine's state after the push; before, after: body
        frames `(xpos, xmat)` before and after it; metrics: the push's `stopped`, `unstable` (so
        far in the trial) and `max_force`; obs: `look` after the push (None when
        `needs_look_after` is False).

    Returns:
      `(Carry, Record)`.
    """
    pushed, action, push, keys = chosen
    threshold = cfg.episode.move_threshold

    def anchors(frames):
        xpos, xmat = frames
        return xpos[carry.anchor_body] + jnp.einsum("kij,kj->ki", xmat[carry.anchor_body], carry.anchor_local)

    world = anchors(after)
    # Ground-truth movement in both modes (perception mode reports its accuracy against it):
    # the point of the segment's part that carried its centre at the first observation.
    displacement_truth = jnp.linalg.norm(world - anchors(before), axis=-1)
    moved_truth = displacement_truth > threshold
    if cfg.movement == "truth":
        moved = moved_truth ^ (jax.random.uniform(keys.flip, moved_truth.shape) < cfg.flip)
        normals = jnp.einsum("kij,kj->ki", after[1][carry.anchor_body], carry.normal_local)
        seg = carry.episode.segmentation._replace(centers=world, normals=normals)
        ep = episode.learn(cfg.episode, carry.episode, pushed, moved, seg)
        displacement, reliable = displacement_truth, jnp.ones_like(moved)
        # The next pushes are aimed from a new view of the scene (not needed otherwise).
        cloud = carry.cloud if obs is None else obs.cloud
    else:
        ep, seen = episode.after_push(cfg.episode, carry.episode, pushed, obs)
        moved, displacement, reliable = seen.moved, seen.displacement, seen.reliable
        cloud = obs.cloud
    carry = carry._replace(state=state, episode=ep, cloud=cloud, key=keys.carry)
    record = Record(
        error=error(carry),
        pushed=pushed,
        moved=moved,
        moved_truth=moved_truth,
        displacement=displacement,
        displacement_truth=displacement_truth,
        reliable=reliable,
        feasible=push.feasible,
        reason=push.reason,
        action=action,
        stopped=metrics["stopped"],
        unstable=metrics["unstable"],
        max_force=metrics["max_force"],
    )
    return carry, record


def error(carry: Carry):
    """() average error per edge of the planner's posterior against the truth."""
    q = planner.posterior(carry.episode.planner)
    return model.average_edge_error(q, model.same_object(carry.g), carry.evaluated)


def make_loop(env: PushEnv, cfg: LoopConfig):
    """Builds the traceable `init(key) -> Carry` and `act(carry, informed) -> (Carry, Record)` of
    the MJX engine (`sims.physics.native` composes the same stages around CPU MuJoCo)."""
    check_config(cfg)
    poses = env.camera_poses(cfg.views, cfg.look_at)

    def render(state: State):  # MJX's camera: ray casting in the scene of `state`
        return lambda key: env.render(state, poses, key, cfg.camera)

    def init(key, with_observation: bool = False):
        """The trial's first state; `with_observation` also returns the camera images and the
        merged cloud it was segmented from, `(carry, images, obs)`."""
        k_scene, k_obs, k_seg, k_loop = jax.random.split(key, 4)
        state = env.reset(k_scene)
        carry, images, obs = start(env, cfg, state, env.frames, render(state), poses, k_obs, k_seg, k_loop)
        return (carry, images, obs) if with_observation else carry

    def act(carry: Carry, informed):
        chosen = choose(env, cfg, carry, informed)
        state = env.step(carry.state, chosen.action)
        return after_push(cfg, carry, chosen, state, env.frames, state.metrics, render(state), poses)

    full = kinematics.full_precision
    return full(init), full(act), full(error)
