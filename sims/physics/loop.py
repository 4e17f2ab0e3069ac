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

`make_loop` returns `init(key) -> Carry` and `act(carry, informed) -> (Carry, Record)` for one trial;
the study vmaps them over trials and jits them.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from miil_jax import model as core
from miil_jax import planner
from miil_jax.perception import Segmentation, motion, observe_cloud, segment
from sims.physics import arm, camera
from sims.physics.env import PushEnv, State


class LoopConfig(NamedTuple):
    segments: int = 30
    movement: str = "perception"  # or "truth"
    flip: float = 0.0  # truth mode only: probability of flipping each observed bit
    move_threshold: float = 0.02  # m
    purity: float = 0.8  # a segment is mixed when its majority object has fewer points than this
    voxel_size: float = 0.008  # m
    max_points: int = 2048
    compactness: float = 10.0
    spacing: float = 0.04  # m
    kmeans_iterations: int = 10
    min_points: int = 5
    views: tuple = ((0.3, 0.0, 0.6), (0.35, -0.3, 0.5), (0.35, 0.3, 0.5))  # camera positions, m
    look_at: tuple = (0.6, 0.0, 0.03)
    workspace_lower: tuple = (0.3, -0.45, -0.05)
    workspace_upper: tuple = (0.95, 0.45, 0.4)
    camera: camera.CameraConfig = camera.CameraConfig()
    success_weighted: bool = False  # informed: weight the gain by the push's estimated success


class Carry(NamedTuple):
    state: State
    segmentation: Segmentation
    planner: planner.PlannerState
    g: jax.Array  # (K,) int32 ground-truth object of each segment
    evaluated: jax.Array  # (K,) bool segments counted in the error
    anchor_body: jax.Array  # (K,) int32 body carrying each segment (truth mode)
    anchor_local: jax.Array  # (K, 3) segment centre in that body's frame
    normal_local: jax.Array  # (K, 3) segment normal in that body's frame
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
    action: jax.Array  # (6,)
    stopped: jax.Array  # () bool: the force limit stopped the push
    unstable: jax.Array  # () bool: NaN or exploding state in this trial so far
    max_force: jax.Array  # ()


def _observe(env: PushEnv, cfg: LoopConfig, state: State, poses, key):
    """Renders every viewpoint and reduces them to one table-free cloud."""
    k_cam, k_obs = jax.random.split(key)
    model = _scene_model(env, state)
    images = camera.render_views(model, state.data, poses, k_cam, env.info.geom_object, cfg.camera)
    obs = observe_cloud(
        images.points, images.colors, images.valid, poses,
        jnp.asarray(cfg.workspace_lower), jnp.asarray(cfg.workspace_upper),
        cfg.voxel_size, 0.0, 0.01, k_obs,
        max_points=cfg.max_points, num_hypotheses=1, sample_size=1, known_table=True,
    )  # fmt: skip
    return images, obs


def _scene_model(env, state):
    from sims.physics import scene

    return scene.apply_params(env.model, state.params)


def segment_truth(env: PushEnv, cfg: LoopConfig, images, obs, labels):
    """Majority object and part of every segment from the points' hit geoms.

    Returns:
      g (K,) int32 object (0 = table), evaluated (K,) bool, part (K,) int32 majority part.
    """
    k = cfg.segments
    row = obs.index.reshape(-1)
    seg = jnp.where(row >= 0, labels[jnp.maximum(row, 0)], -1)
    seg = jnp.where(seg >= 0, seg, k)  # k collects points outside any segment
    objects = env.info.num_objects + 1
    obj = jnp.clip(images.object.reshape(-1), 0, objects - 1)
    hits = jax.ops.segment_sum(jax.nn.one_hot(obj, objects), seg, k + 1)[:k]  # (K, objects)
    total = hits.sum(1)
    g = jnp.argmax(hits, 1).astype(jnp.int32)
    pure = hits.max(1) >= cfg.purity * jnp.maximum(total, 1)
    evaluated = (total >= cfg.min_points) & pure & (g > 0)
    parts = len(env.info.part_body)
    part_of_geom = jnp.asarray(env.info.geom_part)[jnp.maximum(images.geom.reshape(-1), 0)]
    part_hits = jax.ops.segment_sum(
        jax.nn.one_hot(part_of_geom, parts) * (part_of_geom >= 0)[:, None], seg, k + 1
    )
    part = jnp.argmax(part_hits[:k], 1).astype(jnp.int32)
    return g, evaluated, part


def push_reachable(env: PushEnv, push: motion.Push) -> jax.Array:
    """(K,) bool: IK reaches every waypoint (approach, start, along the push) of each push."""
    cfg = env.config
    rest = jnp.asarray(arm.REST_POSTURE, jnp.float32)

    def one(contact, direction):
        return arm.plan_push(
            env.chain, rest, contact, direction, env.index,
            pre_distance=cfg.pre_distance, push_distance=cfg.push_distance,
            approach_height=cfg.approach_height, min_height=cfg.min_height, steps=cfg.push_waypoints,
        ).reached  # fmt: skip

    return jax.vmap(one)(push.contact, push.direction)


def candidate_pushes(env: PushEnv, cfg: LoopConfig, seg: Segmentation) -> tuple[motion.Push, jax.Array]:
    """The push of every segment and its (K,) feasibility: inside the workspace and IK-reachable."""
    push = motion.push_geometry(
        seg, cfg.workspace_lower, cfg.workspace_upper,
        length=env.config.push_distance, approach=env.config.pre_distance,
    )  # fmt: skip
    return push, push.feasible & push_reachable(env, push)


def view_poses(env: PushEnv, cfg: LoopConfig) -> jax.Array:
    """(V, 4, 4) camera poses of `cfg.views` looking at `cfg.look_at`; unreachable ones raise."""
    view_q, reached = camera.viewpoint_joints(env.chain, env.index, cfg.views, cfg.look_at)
    if not reached.all():
        missing = [v for v, r in zip(cfg.views, reached, strict=True) if not r]
        raise ValueError(f"camera viewpoints {missing} are not reachable")
    return jax.vmap(lambda q: camera.camera_pose(env.chain, q))(jnp.asarray(view_q))


def make_loop(env: PushEnv, cfg: LoopConfig):
    """Builds the traceable `init(key) -> Carry` and `act(carry, informed) -> (Carry, Record)`."""
    if cfg.movement not in ("perception", "truth"):
        raise ValueError(f"movement must be 'perception' or 'truth', got {cfg.movement!r}")
    if cfg.segments < 2:
        raise ValueError(f"segments must be >= 2, got {cfg.segments}")
    if not 0.0 <= cfg.flip <= 1.0:
        raise ValueError(f"flip must be in [0, 1], got {cfg.flip}")
    poses = view_poses(env, cfg)
    viewpoint = jnp.mean(poses[:, :3, 3], 0)
    up = jnp.array([0.0, 0.0, 1.0])
    weight = cfg.compactness / cfg.spacing
    k = cfg.segments

    def body_frames(state):
        return state.data.xpos, state.data.xmat

    def init(key):
        k_scene, k_obs, k_seg, k_loop = jax.random.split(key, 4)
        state = env.reset(k_scene)
        images, obs = _observe(env, cfg, state, poses, k_obs)
        seg = segment.oversegment_cloud(
            obs.cloud,
            k_seg,
            weight,
            cfg.min_points,
            up,
            viewpoint,
            num_segments=k,
            iterations=cfg.kmeans_iterations,
        )
        g, evaluated, part = segment_truth(env, cfg, images, obs, seg.labels)
        body = jnp.asarray(env.info.part_body)[part]
        xpos, xmat = body_frames(state)
        local = jnp.einsum("kji,kj->ki", xmat[body], seg.centers - xpos[body])
        normal_local = jnp.einsum("kji,kj->ki", xmat[body], seg.normals)
        plan = planner.init(k)
        return Carry(state, seg, plan, g, evaluated & seg.reliable, body, local, normal_local, k_loop)

    def error(carry):
        q = planner.posterior(carry.planner)
        return core.average_edge_error(q, core.same_object(carry.g), carry.evaluated)

    def act(carry: Carry, informed):
        key, k_choose, k_obs, k_flip = jax.random.split(carry.key, 4)
        seg = carry.segmentation
        push, feasible = candidate_pushes(env, cfg, seg)
        # If nothing is feasible (all segments lost), push any segment: the arm's IK then reports
        # the push as not reached and nothing moves; the trial goes on with an uninformative action.
        feasible = jnp.where(jnp.any(feasible), feasible, jnp.ones_like(feasible))
        pick_informed = planner.select_traced(
            carry.planner, k_choose, feasible, "informed", success_weighted=cfg.success_weighted
        )
        pick_random = planner.select_traced(carry.planner, k_choose, feasible, "random")
        pushed = jnp.where(informed, pick_informed, pick_random).astype(jnp.int32)
        action = jnp.concatenate([push.contact[pushed], push.direction[pushed]])
        state = env.step(carry.state, action)

        def anchors(s):
            xpos, xmat = body_frames(s)
            return xpos[carry.anchor_body] + jnp.einsum(
                "kij,kj->ki", xmat[carry.anchor_body], carry.anchor_local
            )

        world = anchors(state)
        xmat = state.data.xmat
        # Ground-truth movement in both modes (perception mode reports its accuracy against it):
        # the point of the segment's part that carried its centre at the first observation.
        displacement_truth = jnp.linalg.norm(world - anchors(carry.state), axis=-1)
        moved_truth = displacement_truth > cfg.move_threshold
        if cfg.movement == "truth":
            moved = moved_truth
            flips = jax.random.uniform(k_flip, moved.shape) < cfg.flip
            moved = moved ^ flips
            normals = jnp.einsum("kij,kj->ki", xmat[carry.anchor_body], carry.normal_local)
            new_seg = seg._replace(centers=world, normals=normals)
            displacement, reliable = displacement_truth, jnp.ones_like(moved)
        else:
            _, obs = _observe(env, cfg, state, poses, k_obs)
            new_seg = segment.track_cloud(
                obs.cloud, seg, cfg.min_points, up, viewpoint, iterations=cfg.kmeans_iterations
            )
            observed = motion.movement(seg, new_seg, cfg.move_threshold)
            moved, displacement, reliable = observed.moved, observed.displacement, observed.reliable
        plan = planner.observe_traced(carry.planner, pushed, moved)
        carry = carry._replace(state=state, segmentation=new_seg, planner=plan, key=key)
        record = Record(
            error=error(carry),
            pushed=pushed,
            moved=moved,
            moved_truth=moved_truth,
            displacement=displacement,
            displacement_truth=displacement_truth,
            reliable=reliable,
            feasible=feasible,
            action=action,
            stopped=state.metrics["stopped"],
            unstable=state.metrics["unstable"],
            max_force=state.metrics["max_force"],
        )
        return carry, record

    full = arm.full_precision
    return full(init), full(act), full(error)
