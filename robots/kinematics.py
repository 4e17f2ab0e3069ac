"""An arm's kinematics in JAX (any number of joints J, from `robots.description`): forward
kinematics, differential IK, the push path and the wrist camera's pose. All functions are
traceable (no jit inside); callers jit and vmap.

Precision: on GPUs JAX runs float32 matrix products in TF32 unless told otherwise (about three
decimal digits), which is too coarse for millimetre IK, the kinematic chain and MJX's solver. Every
entry point that traces arithmetic is wrapped in `full_precision`, so whoever jits it gets full
float32 products (on CPUs this changes nothing).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from robots.description import ArmIndex, Chain

__all__ = [
    "TOOL_TO_CAMERA",
    "WARM_ITERATIONS",
    "IKResult",
    "PushPath",
    "camera_mount",
    "camera_pose",
    "forward_kinematics",
    "full_precision",
    "plan_push",
    "push_waypoints",
    "site_jacobian",
    "solve_ik",
    "tool_pose",
    "viewpoint_joints",
]

# Tool frame -> OpenCV camera frame: x_cam = tool y, y_cam = -tool x, z_cam = tool z.
TOOL_TO_CAMERA = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])


def full_precision(fn):
    """Traces `fn` with `jax.default_matmul_precision("highest")` (full float32 products)."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        with jax.default_matmul_precision("highest"):
            return fn(*args, **kwargs)

    return wrapper


def _axis_rotation(axis, angle):
    """Rodrigues' rotation matrix about a unit `axis` (3,) by `angle` ()."""
    k = jnp.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    return jnp.eye(3) + jnp.sin(angle) * k + (1.0 - jnp.cos(angle)) * (k @ k)


def _chain_pass(chain: Chain, q: jax.Array):
    """One pass down the chain at joints `q` (J,): the tool frame's world position (3,) and rotation
    (3, 3), and every joint's world origin and unit axis ((3, J) each)."""
    pos = jnp.asarray(chain.base_pos, q.dtype)
    rot = jnp.asarray(chain.base_rot, q.dtype)
    joints = len(chain.axes)
    origins, axes = [], []
    for k in range(joints + 1):
        pos = pos + rot @ jnp.asarray(chain.offsets[k], q.dtype)
        rot = rot @ jnp.asarray(chain.rotations[k], q.dtype)
        if k < joints:
            axis = jnp.asarray(chain.axes[k], q.dtype)
            origins.append(pos)
            axes.append(rot @ axis)  # a rotation about the axis leaves it where it is
            rot = rot @ _axis_rotation(axis, q[k])
    return pos, rot, jnp.stack(origins, 1), jnp.stack(axes, 1)


@full_precision
def tool_pose(chain: Chain, q: jax.Array):
    """Forward kinematics of the tool frame: world position (3,) and rotation (3, 3).

    The same chain as MuJoCo's kinematics (tests compare the two), written out so that IK's
    Jacobian comes from the same pass (`solve_ik`) instead of a whole-model pass.
    """
    pos, rot, _, _ = _chain_pass(chain, q)
    return pos, rot


@full_precision
def site_jacobian(chain: Chain, q: jax.Array, site: str = "rod_tip"):
    """A site's world position p (3,) and the tool axis a (3,) at joints `q` (J,), with their
    Jacobians d p / d q and d a / d q ((3, J) each), from one pass down the chain.

    Joint k (world origin o_k, unit axis w_k) moves p by w_k x (p - o_k) and turns a by w_k x a: the
    numbers `jax.jacfwd` of `forward_kinematics` gives (tests compare them), at about a third of its
    time inside IK (benchmarks/bench_study_parts.py).
    """
    tool_pos, rot, origins, axes = _chain_pass(chain, q)
    pos = tool_pos + rot @ jnp.asarray(chain.sites[site], q.dtype)
    axis = rot[:, 2]
    return pos, axis, jnp.cross(axes, pos[:, None] - origins, axis=0), jnp.cross(axes, axis[:, None], axis=0)


@full_precision
def forward_kinematics(chain: Chain, q: jax.Array):
    """Site poses of the arm at joint angles `q` (J,).

    Returns:
      dict with `flange`, `rod_tip`, `camera`, `ft`: (3,) world positions; `tool_axis` (3,), the
      world direction of the rod (also the camera's optical axis); `tool_rot` (3, 3).
    """
    pos, rot = tool_pose(chain, q)
    out = {name: pos + rot @ jnp.asarray(p, q.dtype) for name, p in chain.sites.items()}
    out["tool_axis"] = rot[:, 2]
    out["tool_rot"] = rot
    return out


class IKResult(NamedTuple):
    """What `solve_ik` found: the joints, how far the tool is from the target, and whether it is there."""

    q: jax.Array  # (J,) joint angles
    position_error: jax.Array  # () metres
    axis_error: jax.Array  # () radians between the tool axis and the target axis
    reached: jax.Array  # () bool: both errors below tolerance


@full_precision
def solve_ik(
    chain: Chain,
    q0: jax.Array,
    target_pos: jax.Array,
    target_axis: jax.Array,
    index: ArmIndex,
    *,
    site: str = "rod_tip",
    iterations: int = 40,
    damping: float = 1e-2,
    null_gain: float = 0.05,
    position_tol: float = 1e-3,
    axis_tol: float = 1e-2,
    rest=None,
) -> IKResult:
    """Damped least-squares IK for a site position and the tool axis direction (5 task dimensions).

    Each iteration: the task error `e = [p* - p, a x a*]`, its Jacobian `J` (6, J) (from the joint
    axes and origins of one pass down the chain), the step
    `dq = J^T (J J^T + damping^2 I)^-1 e`, a null-space pull towards the rest posture, and clipping to
    the joint limits. The roll about the tool axis is left free.

    Args:
      chain: from `arm_chain`; q0: (J,) start; target_pos: (3,) world position of the site;
        target_axis: (3,) direction the tool axis should point along.
      index: from `arm_index` (joint limits, rest posture).
      site: "rod_tip", "flange" or "camera".
      rest: (J,) the null-space target (default `index.rest`, the arm's rest posture).

    Returns:
      IKResult; `reached` is False for targets outside the workspace or the joint limits.
    """
    target_axis = target_axis / jnp.linalg.norm(target_axis)
    rest = jnp.asarray(index.rest if rest is None else rest, q0.dtype)
    lower, upper = jnp.asarray(index.lower, q0.dtype), jnp.asarray(index.upper, q0.dtype)
    eye6, eye_j = jnp.eye(6, dtype=q0.dtype), jnp.eye(len(chain.axes), dtype=q0.dtype)

    def task(q):
        fk = forward_kinematics(chain, q)
        return jnp.concatenate([fk[site], fk["tool_axis"]])

    def body(_, q):
        pos, axis, jac_pos, jac_axis = site_jacobian(chain, q, site)
        # The angular velocity part of a x a* is -[a]x d(axis)/dq.
        jac_rot = jnp.cross(axis[:, None], jac_axis, axis=0)
        jac = jnp.concatenate([jac_pos, jac_rot], axis=0)  # (6, J)
        err = jnp.concatenate([target_pos - pos, jnp.cross(axis, target_axis)])
        jjt = jac @ jac.T + damping**2 * eye6
        dq = jac.T @ jnp.linalg.solve(jjt, err)
        pinv = jac.T @ jnp.linalg.solve(jjt, jac)
        dq = dq + null_gain * (eye_j - pinv) @ (rest - q)
        # Limit the step so that the linearisation holds far from the solution.
        dq = dq * jnp.minimum(1.0, 0.5 / (jnp.max(jnp.abs(dq)) + 1e-9))
        return jnp.clip(q + dq, lower, upper)

    q = jax.lax.fori_loop(0, iterations, body, jnp.clip(q0, lower, upper))
    y = task(q)
    position_error = jnp.linalg.norm(target_pos - y[:3])
    axis_error = jnp.arccos(jnp.clip(jnp.dot(y[3:], target_axis), -1.0, 1.0))
    reached = (position_error < position_tol) & (axis_error < axis_tol)
    return IKResult(q, position_error, axis_error, reached)


class PushPath(NamedTuple):
    """Joint waypoints of one push: above the start, start, along the push, end."""

    waypoints: jax.Array  # (W, J) joint angles; row 0 is the approach pose above the start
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


# IK iterations of a waypoint warm-started from the previous one (at most a few cm away): it
# converges in far fewer than the 40 from the rest posture (measured on 2,000 random pushes: every
# waypoint reached either way, the rod tip within IK's 1 mm tolerance; 3-6x less time).
WARM_ITERATIONS = 10


@full_precision
def plan_push(chain, q0, contact, direction, index, **options) -> PushPath:
    """IK for every waypoint of a push, each warm-started from the previous one (the first from
    `q0` with `solve_ik`'s iterations, the others with `WARM_ITERATIONS`).

    Args: as `push_waypoints` (options `pre_distance`, `push_distance`, `approach_height`,
    `min_height`, `steps`) plus `q0` (J,), the IK start for the first waypoint.
    """
    tips = push_waypoints(contact, direction, **options)
    down = jnp.array([0.0, 0.0, -1.0], contact.dtype)
    first = solve_ik(chain=chain, q0=q0, target_pos=tips[0], target_axis=down, index=index)

    def solve(q, tip):
        result = solve_ik(
            chain=chain, q0=q, target_pos=tip, target_axis=down, index=index, iterations=WARM_ITERATIONS
        )
        return result.q, (result.q, result.reached)

    _, (qs, reached) = jax.lax.scan(solve, first.q, tips[1:])
    qs = jnp.concatenate([first.q[None], qs])
    return PushPath(qs, tips, first.reached & jnp.all(reached))


@full_precision
def camera_pose(chain: Chain, q: jax.Array) -> jax.Array:
    """(4, 4) world-from-camera transform of the end-effector camera at arm joints `q` (J,)."""
    fk = forward_kinematics(chain, q)
    rot = fk["tool_rot"] @ jnp.asarray(TOOL_TO_CAMERA, q.dtype)
    top = jnp.concatenate([rot, fk["camera"][:, None]], axis=1)
    return jnp.concatenate([top, jnp.array([[0.0, 0.0, 0.0, 1.0]], q.dtype)], axis=0)


def camera_mount(chain: Chain) -> np.ndarray:
    """(4, 4) tool-from-camera transform: where the wrist camera sits on the tool (NumPy).

    The static half of ``camera_pose``: ``camera_pose(chain, q) = T(tool_pose(chain, q)) @
    camera_mount(chain)``, the split a lab publishes on ``/tf`` (the arm's links at its joint state)
    and ``/tf_static`` (the hand-eye calibration).
    """
    m = np.eye(4)
    m[:3, :3] = TOOL_TO_CAMERA
    m[:3, 3] = chain.sites["camera"]
    return m


@full_precision
def viewpoint_joints(chain: Chain, index: ArmIndex, cameras, target) -> tuple[np.ndarray, np.ndarray]:
    """IK for camera viewpoints: the camera at each position of `cameras` (V, 3) looking at `target`.

    Returns:
      (V, J) joint angles and (V,) bool reached. Computed once per environment (numpy out).
    """
    cameras = jnp.asarray(cameras, jnp.float32)
    target = jnp.asarray(target, jnp.float32)

    def solve(c):
        return solve_ik(
            chain=chain,
            q0=jnp.asarray(index.rest, jnp.float32),
            target_pos=c,
            target_axis=target - c,
            index=index,
            site="camera",
            iterations=80,
        )

    result = jax.jit(jax.vmap(solve))(cameras)
    return np.asarray(result.q), np.asarray(result.reached)
