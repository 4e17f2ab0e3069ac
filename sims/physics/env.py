"""The push environment, shaped like mujoco_playground: `default_config()`, `reset`, `step`.

One environment = one scene (the arm, a table, `objects` objects). `reset(key)` draws a scene
(`sims.physics.scene.randomize`) and lets it settle; `step(state, action)` executes one push with
the arm and lets the scene settle again. An action is a (6,) array: the contact point (3,) and the
push direction (3,; its horizontal part is used), both in the robot (world) frame.

A push: IK (`kinematics.plan_push`) for the approach pose above the start, the start, and points along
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
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import mujoco

from robots import description, kinematics
from sims.physics import camera, control, scene
from sims.physics._mjx import mjx

__all__ = [
    "LEGACY_PUSH", "EnvConfig", "PushEnv", "PushSetup", "State", "configure_model", "default_config",
    "set_arm",
]  # fmt: skip


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """The push environment's settings: the scene's size, the physics step, the push's geometry,
    speeds and force stop, and the contact model (frozen and hashable: a static argument).

    Build it with `default_config(**overrides)`, which checks the values; every field is a plain
    Python number, string or bool (its unit in its comment). `phase_steps` and `push_steps` turn
    the lengths and speeds into static numbers of physics steps.
    """

    objects: int = 4
    timestep: float = 0.004  # s
    approach_height: float = 0.12  # m above the push start
    pre_distance: float = 0.03  # m of free travel before the contact
    push_distance: float = 0.05  # m past the contact
    min_height: float = 0.012  # lowest rod-tip height above the table, m
    descend_speed: float = 0.3  # m/s
    push_speed: float = 0.05  # m/s over the contact travel `push_distance`
    retract_time: float = 0.4  # s
    settle_time: float = 0.4  # s after the retract
    reset_settle_time: float = 0.0  # s after placing the objects (they are placed at rest)
    push_waypoints: int = 4  # IK points along the push
    force_limit: float = 60.0  # N, |F - F_tare| that stops a push (after `force_filter`)
    max_speed: float = 20.0  # |qvel| above this (m/s or rad/s) marks the scene as exploded
    # Compliance and contacts (docs/physics.md, "Pushes"); LEGACY_PUSH has the values before them.
    approach_speed: float | None = 0.15  # m/s over the free travel `pre_distance` (None: push_speed)
    force_filter: float = 0.075  # s, time constant of the low-pass on |F - F_tare| (0: raw, per step)
    max_lead: float | None = 0.05  # rad: the joint target leads the measured joints by at most this
    stiffness: float = 1.0  # factor on the arm's joint kp (kv by its square root: same damping ratio)
    contact_timeconst: float = 0.01  # s, solref[0] of the object geoms (MuJoCo: >= 2 timesteps)
    cone: str = "pyramidal"  # or "elliptic" friction cones
    impratio: float = 1.0  # frictional-to-normal impedance ratio (elliptic cones only)
    rod_friction: float = 0.3  # sliding friction of the rod (MuJoCo takes the pair's maximum)
    retreat: bool = True  # on a force stop, go back to the push's start (else hold)

    def phase_steps(self):
        """Static numbers of physics steps: descend, push, retract, settle.

        The push phase covers the free travel (`pre_distance` at `approach_speed`) and the
        contact travel (`push_distance` at `push_speed`)."""
        dt = self.timestep
        descend = math.ceil(self.approach_height / self.descend_speed / dt)
        return (
            descend,
            sum(self.push_steps()),
            math.ceil(self.retract_time / dt),
            math.ceil(self.settle_time / dt),
        )

    def push_steps(self) -> tuple[int, int]:
        """Steps of the free travel and of the contact travel (one phase at one speed when
        `approach_speed` is None: then the first number is 0)."""
        dt = self.timestep
        if self.approach_speed is None:
            return 0, math.ceil((self.pre_distance + self.push_distance) / self.push_speed / dt)
        pre = math.ceil(self.pre_distance / self.approach_speed / dt)
        return pre, math.ceil(self.push_distance / self.push_speed / dt)


# The push set-up before docs/physics.md's "Pushes" study: a stiff arm at 0.15 m/s, contacts
# stiffer than two steps, a single-step force stop. `default_config(**LEGACY_PUSH)` rebuilds it.
LEGACY_PUSH = {
    "pre_distance": 0.05, "push_distance": 0.06, "push_speed": 0.15, "approach_speed": None,
    "force_filter": 0.0, "max_lead": None, "stiffness": 1.0, "retreat": False,
    "contact_timeconst": 0.005, "cone": "pyramidal", "impratio": 1.0, "rod_friction": 0.3,
}  # fmt: skip


def default_config(**overrides) -> EnvConfig:
    """The default environment configuration; keyword arguments override fields."""
    cfg = EnvConfig(**overrides)
    if cfg.objects < 1:
        raise ValueError(f"objects must be >= 1, got {cfg.objects}")
    if cfg.timestep <= 0 or cfg.push_waypoints < 1:
        raise ValueError("timestep must be > 0 and push_waypoints >= 1")
    positive = {"push_speed": cfg.push_speed, "descend_speed": cfg.descend_speed, "stiffness": cfg.stiffness,
                "contact_timeconst": cfg.contact_timeconst, "impratio": cfg.impratio,
                "approach_speed": cfg.approach_speed, "max_lead": cfg.max_lead}  # fmt: skip
    for name, value in positive.items():
        if value is not None and not (math.isfinite(value) and value > 0):
            raise ValueError(f"{name} must be a positive number, got {value!r}")
    if not (math.isfinite(cfg.force_filter) and cfg.force_filter >= 0):
        raise ValueError(f"force_filter must be >= 0 seconds, got {cfg.force_filter!r}")
    if cfg.cone not in ("pyramidal", "elliptic"):
        raise ValueError(f"cone must be 'pyramidal' or 'elliptic', got {cfg.cone!r}")
    if not (math.isfinite(cfg.rod_friction) and cfg.rod_friction > 0):
        raise ValueError(f"rod_friction must be > 0, got {cfg.rod_friction!r}")
    return cfg


def configure_model(mj_model, info: scene.SceneInfo, cfg: EnvConfig) -> None:
    """Applies `cfg`'s timestep, contact parameters and arm stiffness to a compiled scene model
    (in place, before `mjx.put_model`)."""
    mj_model.opt.timestep = cfg.timestep
    mj_model.geom_solref[info.object_geoms, 0] = cfg.contact_timeconst
    mj_model.geom_friction[info.arm.rod_geom, 0] = cfg.rod_friction
    if cfg.cone == "elliptic":
        mj_model.opt.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    mj_model.opt.impratio = cfg.impratio
    if cfg.stiffness != 1.0:
        arm_actuators = slice(0, info.arm.num_joints)
        mj_model.actuator_gainprm[arm_actuators, 0] *= cfg.stiffness
        mj_model.actuator_biasprm[arm_actuators, 1] *= cfg.stiffness
        mj_model.actuator_biasprm[arm_actuators, 2] *= math.sqrt(cfg.stiffness)


@jax.tree_util.register_dataclass
@dataclasses.dataclass
class State:
    """One scene of the MJX environment after `reset` or `step` (a pytree; batch with `jax.vmap`).

    Attributes:
      data: the MJX physics state (`mjx.Data`) of the scene.
      params: the scene's randomised fields (`scene.SceneParams`), applied to the shared model
        at every step.
      obs: `{"part_pos": (parts, 3)}` world positions of the object geoms' centres.
      reward: `()` float32, always 0 (the playground interface has one; the study reads none).
      done: `()` bool, the scene is unstable (as `metrics["unstable"]`).
      metrics: the last push's `reached` `()` bool (IK reached every waypoint), `stopped` `()`
        bool (the force limit stopped it), `max_force` `()` N, `unstable` `()` bool (in this
        scene so far), `speed_ratio` `()` (commanded step over the joint speed limits) and
        `touched` `(objects + 1,)` bool (the rod touched the table, 0, or each object).
      info: `{"steps": ()}` int, physics steps simulated so far.
    """

    data: mjx.Data
    params: scene.SceneParams
    obs: dict[str, jax.Array]
    reward: jax.Array
    done: jax.Array
    metrics: dict[str, jax.Array]
    info: dict[str, Any]


def set_arm(data: mjx.Data, q: jax.Array, index: description.ArmIndex) -> mjx.Data:
    """Returns `data` with the arm's joint positions set to `q` (J,) and its velocities zeroed."""
    return data.replace(
        qpos=data.qpos.at[index.qpos].set(q),
        qvel=data.qvel.at[index.dof].set(0.0),
        ctrl=data.ctrl.at[: index.num_joints].set(q),
    )


def _contacts(data: mjx.Data):
    """The contacts of `data` (`geom` (ncon, 2), `dist` (ncon,), ...). MJX keeps them in the
    private field `_impl` of its JAX implementation, whose layout it does not promise to keep; this
    is the one place that reads it, so a change of MJX is fixed here."""
    return data._impl.contact


class _PushCarry(NamedTuple):
    """What `PushEnv._execute`'s scan carries from one physics step to the next."""

    data: mjx.Data  # the scene
    controller: control.ControlState  # the push controller's memory
    touched: jax.Array  # (objects + 1,) bool: the rod touched the table (0) or each object so far


def _unstable(data: mjx.Data, max_speed: float) -> jax.Array:
    """() bool: NaN/inf anywhere in the state or a speed above `max_speed` (an exploding state)."""
    finite = jnp.all(jnp.isfinite(data.qpos)) & jnp.all(jnp.isfinite(data.qvel))
    return ~finite | (jnp.max(jnp.abs(data.qvel)) > max_speed)


class PushSetup:
    """What both engines share about a scene set-up: the configuration, the compiled nominal
    scene (`mj_model`, `info`), the arm's chain, push planning, camera poses and ground truth.
    `PushEnv` (MJX) and `sims.physics.native.NativeEnv` (CPU MuJoCo) add the simulation."""

    engine = "none"

    def __init__(self, config: EnvConfig | None = None):
        self.config = config or default_config()
        self.mj_model, self.info = scene.make_scene(self.config.objects)
        configure_model(self.mj_model, self.info, self.config)
        self.chain = description.arm_chain(self.mj_model)
        self.index = self.info.arm

    # -- what a loop needs from the scene ---------------------------------------------------
    @property
    def num_objects(self) -> int:
        """Objects on the table (the table itself is object 0 and not counted)."""
        return self.info.num_objects

    def plan(self, contact: jax.Array, direction: jax.Array) -> kinematics.PushPath:
        """Joint waypoints of the push at `contact` (3,) along `direction` (3,) (`kinematics.plan_push`
        from the rest posture, with this environment's push lengths and heights)."""
        cfg = self.config
        return kinematics.plan_push(
            chain=self.chain,
            q0=jnp.asarray(self.index.rest, jnp.float32),
            contact=contact,
            direction=direction,
            index=self.index,
            pre_distance=cfg.pre_distance,
            push_distance=cfg.push_distance,
            approach_height=cfg.approach_height,
            min_height=cfg.min_height,
            steps=cfg.push_waypoints,
        )

    def camera_poses(self, positions, look_at) -> jax.Array:
        """(V, 4, 4) poses of the wrist camera at `positions` (V, 3) looking at `look_at` (3,);
        raises `ValueError` naming the positions the arm cannot reach."""
        view_q, reached = kinematics.viewpoint_joints(self.chain, self.index, positions, look_at)
        if not reached.all():
            missing = [v for v, r in zip(positions, reached, strict=True) if not r]
            raise ValueError(f"camera viewpoints {missing} are not reachable")
        return jax.vmap(lambda q: kinematics.camera_pose(self.chain, q))(jnp.asarray(view_q))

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
        """Parts (rigid bodies) of all the objects together."""
        return len(self.info.part_body)


class PushEnv(PushSetup):
    """PA-10 pushing multi-part objects on a table in MJX (see the module docstring)."""

    engine = "mjx"

    def __init__(self, config: EnvConfig | None = None):
        super().__init__(config)
        self.model = mjx.put_model(self.mj_model)

    def render(self, state: State, poses: jax.Array, key: jax.Array, config: camera.CameraConfig):
        """`camera.Image` of every pose (V, 4, 4) of the scene in `state` (ray casting)."""
        model = scene.apply_params(self.model, state.params)
        return camera.render_views(
            model=model,
            data=state.data,
            poses=poses,
            key=key,
            geom_object=self.info.geom_object,
            config=config,
        )

    @staticmethod
    def frames(state: State):
        """World positions (nbody, 3) and rotation matrices (nbody, 3, 3) of every body."""
        return state.data.xpos, state.data.xmat

    # -- playground interface ---------------------------------------------------------------
    @kinematics.full_precision
    def reset(self, key: jax.Array) -> State:
        """Draws a scene from `key`, places it and lets it settle `reset_settle_time` seconds."""
        params = scene.randomize(key, self.mj_model, self.info)
        model = scene.apply_params(self.model, params)
        data = mjx.make_data(model).replace(qpos=params.qpos)
        data = set_arm(data, params.qpos[self.index.qpos], self.index)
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
            "touched": jnp.zeros(self.info.num_objects + 1, bool),
        }
        obs = {"part_pos": data.geom_xpos[self.info.object_geoms]}  # (parts,) geom centres
        return State(
            data=data,
            params=params,
            obs=obs,
            reward=zero,
            done=metrics["unstable"],
            metrics=metrics,
            info={"steps": jnp.asarray(steps)},
        )

    @kinematics.full_precision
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
        return State(
            data=data,
            params=state.params,
            obs=obs,
            reward=state.reward,
            done=metrics["unstable"],
            metrics=metrics,
            info=info,
        )

    # -- push execution ---------------------------------------------------------------------
    def _execute(self, model: mjx.Model, data: mjx.Data, path: kinematics.PushPath):
        """Simulates descend, push, retract and settle along the joint waypoints of `path`, under
        the push controller of `sims.physics.control` (the native engine runs the same law)."""
        cfg = self.config
        tm = control.timing(cfg)
        way = path.waypoints  # (W, J): above, start, along...
        idx = self.index
        rod, geom_object = idx.rod_geom, jnp.asarray(self.info.geom_object)
        objects = self.info.num_objects + 1
        limits = jnp.asarray(idx.speed_limits, way.dtype)
        data = set_arm(data, way[0], idx)
        data = mjx.forward(model, data)
        tare = data.sensordata[idx.force_adr : idx.force_adr + 3]

        def touching(d):
            """(objects,) bool: the rod is in contact with each object (0: the table) now."""
            con = _contacts(d)
            g0, g1 = con.geom[:, 0], con.geom[:, 1]
            on_rod = ((g0 == rod) | (g1 == rod)) & (con.dist < 0)
            other = geom_object[jnp.where(g0 == rod, g1, g0)]
            hit = jax.nn.one_hot(jnp.where(on_rod & (other >= 0), other, objects), objects + 1)
            return jnp.any(hit[:, :objects] > 0, axis=0)

        def body(carry: _PushCarry, t):
            d, cs = carry.data, carry.controller
            target, wanted, ratio = control.command(
                cfg=cfg, tm=tm, way=way, cs=cs, t=t, q=d.qpos[idx.qpos], speed_limits=limits, xp=jnp
            )
            d = mjx.step(model, d.replace(ctrl=d.ctrl.at[: idx.num_joints].set(target)))
            force = jnp.linalg.norm(d.sensordata[idx.force_adr : idx.force_adr + 3] - tare)
            cs = control.sense(
                cfg=cfg, tm=tm, way=way, cs=cs, t=t, target=target, wanted=wanted, force=force, xp=jnp
            )
            touched = carry.touched | (touching(d) & (t < tm.descend + tm.push))
            return _PushCarry(d, cs, touched), (ratio, _unstable(d, cfg.max_speed))

        carry = _PushCarry(data, control.initial_state(way, jnp), jnp.zeros(objects, bool))
        carry, (ratio, unstable) = jax.lax.scan(body, carry, jnp.arange(tm.total))
        metrics = {
            "stopped": carry.controller.stopped,
            "max_force": carry.controller.max_force,
            "unstable": jnp.any(unstable),
            "speed_ratio": jnp.max(ratio),
            "touched": carry.touched,
        }
        return carry.data, metrics
