"""The push environment, shaped like mujoco_playground: `default_config()`, `reset`, `step`.

One environment = one scene (the arm, a table, `objects` objects). `reset(key)` draws a scene
(`sims.physics.scene.randomize`) and lets it settle; `step(state, action)` executes one push with
the arm and lets the scene settle again. An action is a (6,) array: the contact point (3,) and the
push direction (3,; its horizontal part is used), both in the robot (world) frame.

A push: IK (`arm.plan_push`) for the approach pose above the start, the start, and points along
the push; the arm is placed at the approach pose kinematically (transfer motions between
viewpoints and pushes are not simulated: the arm is above all objects there), then descends,
pushes and retracts under position control, and the scene settles with the arm clear. The force-
torque sensor is tared at the approach pose; a force above `force_limit` stops the motion and the
arm retracts. Batch with `jax.vmap` over states; the randomised scene fields live in
`State.params`, so one compiled model serves every scene.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
from mujoco import mjx

from sims.physics import arm, camera, scene

__all__ = ["EnvConfig", "PushEnv", "State", "default_config"]


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    objects: int = 4
    timestep: float = 0.004  # s
    approach_height: float = 0.12  # m above the push start
    pre_distance: float = 0.05  # m of free travel before the contact
    push_distance: float = 0.06  # m past the contact
    min_height: float = 0.012  # lowest rod-tip height above the table, m
    descend_speed: float = 0.3  # m/s
    push_speed: float = 0.15  # m/s
    retract_time: float = 0.4  # s
    settle_time: float = 0.4  # s after the retract
    reset_settle_time: float = 0.0  # s after placing the objects (they are placed at rest)
    push_waypoints: int = 4  # IK points along the push
    force_limit: float = 60.0  # N, |F - F_tare| that stops a push
    max_speed: float = 20.0  # |qvel| above this (m/s or rad/s) marks the scene as exploded

    def phase_steps(self):
        """Static numbers of physics steps: descend, push, retract, settle."""
        dt = self.timestep
        descend = math.ceil(self.approach_height / self.descend_speed / dt)
        push = math.ceil((self.pre_distance + self.push_distance) / self.push_speed / dt)
        return descend, push, math.ceil(self.retract_time / dt), math.ceil(self.settle_time / dt)


def default_config(**overrides) -> EnvConfig:
    """The default environment configuration; keyword arguments override fields."""
    cfg = EnvConfig(**overrides)
    if cfg.objects < 1:
        raise ValueError(f"objects must be >= 1, got {cfg.objects}")
    if cfg.timestep <= 0 or cfg.push_waypoints < 1:
        raise ValueError("timestep must be > 0 and push_waypoints >= 1")
    return cfg


@jax.tree_util.register_dataclass
@dataclasses.dataclass
class State:
    data: mjx.Data
    params: scene.SceneParams
    obs: dict[str, jax.Array]
    reward: jax.Array
    done: jax.Array
    metrics: dict[str, jax.Array]
    info: dict[str, Any]


def _unstable(data: mjx.Data, max_speed: float) -> jax.Array:
    """() bool: NaN/inf anywhere in the state or a speed above `max_speed` (an exploding state)."""
    finite = jnp.all(jnp.isfinite(data.qpos)) & jnp.all(jnp.isfinite(data.qvel))
    return ~finite | (jnp.max(jnp.abs(data.qvel)) > max_speed)


class PushEnv:
    """PA-10 pushing multi-part objects on a table (see the module docstring)."""

    def __init__(self, config: EnvConfig | None = None):
        self.config = config or default_config()
        self.mj_model, self.info = scene.make_scene(self.config.objects)
        self.mj_model.opt.timestep = self.config.timestep
        self.model = mjx.put_model(self.mj_model)
        self.chain = arm.arm_chain(self.mj_model)
        self.index = self.info.arm

    # -- what a loop needs from the scene ---------------------------------------------------
    @property
    def num_objects(self) -> int:
        return self.info.num_objects

    def plan(self, contact: jax.Array, direction: jax.Array) -> arm.PushPath:
        """Joint waypoints of the push at `contact` (3,) along `direction` (3,) (`arm.plan_push`
        from the rest posture, with this environment's push lengths and heights)."""
        cfg = self.config
        return arm.plan_push(
            self.chain, jnp.asarray(arm.REST_POSTURE, jnp.float32), contact, direction, self.index,
            pre_distance=cfg.pre_distance, push_distance=cfg.push_distance,
            approach_height=cfg.approach_height, min_height=cfg.min_height, steps=cfg.push_waypoints,
        )  # fmt: skip

    def camera_poses(self, positions, look_at) -> jax.Array:
        """(V, 4, 4) poses of the wrist camera at `positions` (V, 3) looking at `look_at` (3,);
        raises `ValueError` naming the positions the arm cannot reach."""
        view_q, reached = camera.viewpoint_joints(self.chain, self.index, positions, look_at)
        if not reached.all():
            missing = [v for v, r in zip(positions, reached, strict=True) if not r]
            raise ValueError(f"camera viewpoints {missing} are not reachable")
        return jax.vmap(lambda q: camera.camera_pose(self.chain, q))(jnp.asarray(view_q))

    def render(self, state: State, poses: jax.Array, key: jax.Array, config: camera.CameraConfig):
        """`camera.Image` of every pose (V, 4, 4) of the scene in `state` (ray casting)."""
        model = scene.apply_params(self.model, state.params)
        return camera.render_views(model, state.data, poses, key, self.info.geom_object, config)

    def point_truth(self, images) -> tuple[jax.Array, jax.Array]:
        """Ground truth of every pixel of `images` (flattened): its object (0 table, -1 none or arm)
        and its part (-1 none), from the geom its ray hit."""
        part = jnp.asarray(self.info.geom_part)[jnp.maximum(images.geom.reshape(-1), 0)]
        return images.object.reshape(-1), part

    def part_body(self, part: jax.Array) -> jax.Array:
        """Body id carrying each part index in `part`."""
        return jnp.asarray(self.info.part_body)[part]

    @property
    def num_parts(self) -> int:
        return len(self.info.part_body)

    # -- playground interface ---------------------------------------------------------------
    @arm.full_precision
    def reset(self, key: jax.Array) -> State:
        """Draws a scene from `key`, places it and lets it settle `reset_settle_time` seconds."""
        params = scene.randomize(key, self.mj_model, self.info)
        model = scene.apply_params(self.model, params)
        data = mjx.make_data(model).replace(qpos=params.qpos)
        data = arm.set_arm(data, params.qpos[self.index.qpos], self.index)
        steps = math.ceil(self.config.reset_settle_time / self.config.timestep)
        if steps > 0:
            data = jax.lax.fori_loop(0, steps, lambda _, d: mjx.step(model, d), data)
        else:
            data = mjx.forward(model, data)
        zero = jnp.zeros((), jnp.float32)
        metrics = {
            "reached": jnp.ones((), bool),
            "stopped": jnp.zeros((), bool),
            "max_force": zero,
            "unstable": _unstable(data, self.config.max_speed),
            "speed_ratio": zero,
        }
        obs = {"part_pos": data.geom_xpos[self.info.object_geoms]}  # (parts,) geom centres
        return State(data, params, obs, zero, metrics["unstable"], metrics, {"steps": jnp.asarray(steps)})

    @arm.full_precision
    def step(self, state: State, action: jax.Array) -> State:
        """Executes the push `action` = [contact (3,), direction (3,)] and lets the scene settle."""
        cfg = self.config
        model = scene.apply_params(self.model, state.params)
        path = self.plan(action[:3], action[3:6])
        data, metrics = self._execute(model, state.data, path)
        metrics["reached"] = path.reached
        metrics["unstable"] = metrics["unstable"] | state.metrics["unstable"]
        obs = {"part_pos": data.geom_xpos[self.info.object_geoms]}  # (parts,) geom centres
        info = dict(state.info, steps=state.info["steps"] + sum(cfg.phase_steps()))
        return State(data, state.params, obs, state.reward, metrics["unstable"], metrics, info)

    # -- push execution ---------------------------------------------------------------------
    def _execute(self, model: mjx.Model, data: mjx.Data, path: arm.PushPath):
        """Simulates descend, push, retract and settle along the joint waypoints of `path`."""
        cfg = self.config
        n_descend, n_push, n_retract, n_settle = cfg.phase_steps()
        total = n_descend + n_push + n_retract + n_settle
        way = path.waypoints  # (W, 7): above, start, along...
        segments = way.shape[0] - 2
        dt = cfg.timestep
        idx = self.index
        data = arm.set_arm(data, way[0], idx)
        data = mjx.forward(model, data)
        tare = data.sensordata[idx.force_adr : idx.force_adr + 3]

        def target_at(t, stopped, held):
            s_descend = jnp.clip((t + 1) / n_descend, 0.0, 1.0)
            descend = way[0] + s_descend * (way[1] - way[0])
            progress = jnp.clip((t - n_descend + 1) / n_push, 0.0, 1.0) * segments
            k = jnp.clip(jnp.floor(progress).astype(jnp.int32), 0, segments - 1)
            push = way[1 + k] + (progress - k) * (way[2 + k] - way[1 + k])
            moving = jnp.where(t < n_descend, descend, push)
            return jnp.where(stopped, held, moving)

        def body(carry, t):
            d, stopped, held, retract_from, max_force, previous = carry
            in_motion = t < n_descend + n_push
            wanted = target_at(t, stopped, held)
            s_retract = jnp.clip((t - n_descend - n_push + 1) / n_retract, 0.0, 1.0)
            retract = retract_from + s_retract * (way[0] - retract_from)
            target = jnp.where(in_motion, wanted, retract)
            # Joint speed limits: the commanded step may not exceed them (ratio reported).
            speed_ratio = jnp.max(
                jnp.abs(target - previous) / (jnp.asarray(arm.SPEED_LIMITS, target.dtype) * dt)
            )
            d = d.replace(ctrl=d.ctrl.at[:7].set(target))
            d = mjx.step(model, d)
            force = jnp.linalg.norm(d.sensordata[idx.force_adr : idx.force_adr + 3] - tare)
            over = in_motion & (force > cfg.force_limit)
            newly = over & ~stopped
            held = jnp.where(newly, wanted, held)
            stopped = stopped | over
            retract_from = jnp.where(in_motion, jnp.where(stopped, held, wanted), retract_from)
            max_force = jnp.maximum(max_force, jnp.where(in_motion, force, 0.0))
            return (d, stopped, held, retract_from, max_force, target), (
                speed_ratio,
                _unstable(d, cfg.max_speed),
            )

        carry = (data, jnp.zeros((), bool), way[0], way[0], jnp.zeros((), jnp.float32), way[0])
        (data, stopped, _, _, max_force, _), (ratio, unstable) = jax.lax.scan(body, carry, jnp.arange(total))
        metrics = {
            "stopped": stopped,
            "max_force": max_force,
            "unstable": jnp.any(unstable),
            "speed_ratio": jnp.max(ratio),
        }
        return data, metrics
