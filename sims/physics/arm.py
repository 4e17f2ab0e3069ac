"""The PA-10 arm: model loading, forward kinematics, differential IK and the push path.

The arm occupies the first seven joints (and degrees of freedom) of every model built by
`sims.physics.scene`, so the functions here work on the arm-only model and on a full scene.
All functions are traceable (no jit inside); callers jit and vmap.
"""

from __future__ import annotations

import os
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

ASSET = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "assets", "pa10.xml")
NUM_JOINTS = 7
JOINT_NAMES = tuple(f"joint{i}" for i in range(1, NUM_JOINTS + 1))
# Published PA-10 joint speed limits (rad/s); the trajectory generator scales motions to respect them.
SPEED_LIMITS = np.array([1.0, 1.0, 2.0, 2.0, 2.0, 6.28, 6.28])
# A posture with the rod pointing down in front of the robot (q2 + q4 + q6 = pi); IK starts here
# and its null-space term pulls towards it, which keeps the elbow up.
REST_POSTURE = np.array([0.0, 0.45, 0.0, 1.45, 0.0, 1.2416, 0.0])


def load_arm_model() -> mujoco.MjModel:
    """Loads `sims/assets/pa10.xml` (the arm alone) as a MuJoCo model."""
    return mujoco.MjModel.from_xml_path(ASSET)


class ArmIndex(NamedTuple):
    """Static indices of the arm in a compiled model (plain Python ints / numpy arrays)."""

    qpos: np.ndarray  # (7,) qpos addresses of joint1..joint7
    dof: np.ndarray  # (7,) dof addresses
    lower: np.ndarray  # (7,) joint lower limits, rad
    upper: np.ndarray  # (7,) joint upper limits, rad
    flange: int  # site ids
    rod_tip: int
    camera: int
    tool_body: int  # body carrying rod, F/T site and camera
    force_adr: int  # sensordata address of the 3 force components
    rod_geom: int


def arm_index(model: mujoco.MjModel) -> ArmIndex:
    """Looks up the arm's joints, sites and sensors in a compiled MuJoCo model."""
    joints = [model.joint(n) for n in JOINT_NAMES]
    force = model.sensor("ft_force")
    return ArmIndex(
        qpos=np.array([int(j.qposadr[0]) for j in joints]),
        dof=np.array([int(j.dofadr[0]) for j in joints]),
        lower=np.array([float(j.range[0]) for j in joints]),
        upper=np.array([float(j.range[1]) for j in joints]),
        flange=model.site("flange").id,
        rod_tip=model.site("rod_tip").id,
        camera=model.site("camera_site").id,
        tool_body=model.body("tool").id,
        force_adr=int(force.adr[0]),
        rod_geom=model.geom("rod_geom").id,
    )


def set_arm(data: mjx.Data, q: jax.Array, index: ArmIndex) -> mjx.Data:
    """Returns `data` with the arm's joint positions set to `q` (7,) and its velocities zeroed."""
    return data.replace(
        qpos=data.qpos.at[index.qpos].set(q),
        qvel=data.qvel.at[index.dof].set(0.0),
        ctrl=data.ctrl.at[:NUM_JOINTS].set(q),
    )


def forward_kinematics(model: mjx.Model, data: mjx.Data, q: jax.Array, index: ArmIndex):
    """Site poses of the arm at joint angles `q`.

    Args:
      model, data: an MJX model containing the arm and any data for it (objects are left as they are).
      q: (7,) joint angles in radians.
      index: from `arm_index`.

    Returns:
      dict with `flange`, `rod_tip`, `camera`: (3,) world positions, and `tool_axis` (3,), the
      world direction of the rod (the flange z axis, also the camera's optical axis).
    """
    d = mjx.kinematics(model, set_arm(data, q, index))
    return {
        "flange": d.site_xpos[index.flange],
        "rod_tip": d.site_xpos[index.rod_tip],
        "camera": d.site_xpos[index.camera],
        "tool_axis": d.site_xmat[index.flange][:, 2],
        "camera_xmat": d.site_xmat[index.camera],
    }


class IKResult(NamedTuple):
    q: jax.Array  # (7,) joint angles
    position_error: jax.Array  # () metres
    axis_error: jax.Array  # () radians between the tool axis and the target axis
    reached: jax.Array  # () bool: both errors below tolerance


def solve_ik(
    model: mjx.Model,
    data: mjx.Data,
    q0: jax.Array,
    target_pos: jax.Array,
    target_axis: jax.Array,
    index: ArmIndex,
    *,
    site: str = "rod_tip",
    iterations: int = 60,
    damping: float = 1e-2,
    null_gain: float = 0.05,
    position_tol: float = 1e-3,
    axis_tol: float = 1e-2,
) -> IKResult:
    """Damped least-squares IK for a site position and the tool axis direction (5 task dimensions).

    Each iteration: kinematics at q, MJX Jacobians (`mjx.jac`) of the site, the step
    `dq = J^T (J J^T + damping^2 I)^-1 e` with `e = [p* - p, a x a*]`, a null-space pull towards
    `REST_POSTURE`, and clipping to the joint limits. The roll about the tool axis is free.

    Args:
      q0: (7,) start; target_pos: (3,) world position of the site; target_axis: (3,) unit direction
        the tool axis should point along.
      site: "rod_tip", "flange" or "camera".

    Returns:
      IKResult; `reached` is False for targets outside the workspace or the joint limits.
    """
    site_id = getattr(index, site)
    target_axis = target_axis / jnp.linalg.norm(target_axis)
    rest = jnp.asarray(REST_POSTURE, q0.dtype)
    lower, upper = jnp.asarray(index.lower, q0.dtype), jnp.asarray(index.upper, q0.dtype)

    def errors(q):
        d = mjx.kinematics(model, set_arm(data, q, index))
        pos = d.site_xpos[site_id]
        axis = d.site_xmat[index.flange][:, 2]
        return d, pos, axis

    def body(_, q):
        d, pos, axis = errors(q)
        jacp, jacr = mjx.jac(model, d, pos, jnp.asarray(index.tool_body))
        jac = jnp.concatenate([jacp[index.dof].T, jacr[index.dof].T], axis=0)  # (6, 7)
        err = jnp.concatenate([target_pos - pos, jnp.cross(axis, target_axis)])
        jjt = jac @ jac.T + damping**2 * jnp.eye(6, dtype=q.dtype)
        dq = jac.T @ jnp.linalg.solve(jjt, err)
        pinv = jac.T @ jnp.linalg.solve(jjt, jac)
        dq = dq + null_gain * (jnp.eye(NUM_JOINTS, dtype=q.dtype) - pinv) @ (rest - q)
        # Limit the step so that linearisation holds far from the solution.
        dq = dq * jnp.minimum(1.0, 0.5 / (jnp.max(jnp.abs(dq)) + 1e-9))
        return jnp.clip(q + dq, lower, upper)

    q = jax.lax.fori_loop(0, iterations, body, jnp.clip(q0, lower, upper))
    _, pos, axis = errors(q)
    position_error = jnp.linalg.norm(target_pos - pos)
    axis_error = jnp.arccos(jnp.clip(jnp.dot(axis, target_axis), -1.0, 1.0))
    reached = (position_error < position_tol) & (axis_error < axis_tol)
    return IKResult(q, position_error, axis_error, reached)


class PushPath(NamedTuple):
    """Joint waypoints of one push: above the start, start, along the push, end."""

    waypoints: jax.Array  # (W, 7) joint angles; row 0 is the approach pose above the start
    tip: jax.Array  # (W, 3) rod tip targets
    reached: jax.Array  # () bool: every waypoint reached by IK


def push_waypoints(contact, direction, *, pre_distance, push_distance, approach_height, min_height, steps):
    """Rod-tip positions of a straight push (pure geometry).

    Args:
      contact: (3,) point to push; direction: (3,) push direction (its horizontal part is used).
      pre_distance: start this far before the contact; push_distance: end this far beyond it.
      approach_height: the approach pose is this far above the start.
      min_height: lowest rod-tip height (table clearance).
      steps: number of waypoints along the push (>= 1).

    Returns:
      (steps + 2, 3): approach point, start, then `steps` points up to the end.
    """
    u = direction * jnp.array([1.0, 1.0, 0.0], direction.dtype)
    u = u / (jnp.linalg.norm(u) + 1e-9)
    c = contact.at[2].set(jnp.maximum(contact[2], min_height))
    start = c - pre_distance * u
    fractions = jnp.arange(1, steps + 1, dtype=contact.dtype) / steps
    along = start + (pre_distance + push_distance) * fractions[:, None] * u
    above = start + jnp.array([0.0, 0.0, approach_height], contact.dtype)
    return jnp.concatenate([above[None], start[None], along], axis=0)


def plan_push(model, data, q0, contact, direction, index, **options) -> PushPath:
    """IK for every waypoint of a push, each warm-started from the previous one.

    Args: as `push_waypoints` (options `pre_distance`, `push_distance`, `approach_height`,
    `min_height`, `steps`) plus `q0` (7,), the IK start for the first waypoint.
    """
    tips = push_waypoints(contact, direction, **options)
    down = jnp.array([0.0, 0.0, -1.0], contact.dtype)

    def solve(q, tip):
        result = solve_ik(model, data, q, tip, down, index)
        return result.q, (result.q, result.reached)

    _, (qs, reached) = jax.lax.scan(solve, q0, tips)
    return PushPath(qs, tips, jnp.all(reached))
