"""A push or a view as joint motion of an arm: inverse kinematics and timing, before anything moves.

The arm's kinematics are the study's (`robots.kinematics`, from the arm's description,
`robots.description`: the PA-10's `robots/assets/pa10.xml` unless told otherwise), evaluated on
the host; `Kinematics` compiles them once. Joint arrays have the arm's J entries. A push plan goes

    current pose --transfer--> above the start --descend--> start --push--> end --lift--> above the end

with the rod pointing down. The transfer is a joint-space move timed by the joint speed limits;
the other legs are straight lines of the rod tip (IK every centimetre) at their speeds. Every
waypoint's rod tip comes from forward kinematics of the planned joints, so that the safety
envelope (`hw.safety`) checks what the arm will do, not what was asked.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from robots import description, kinematics
from robots.interface import Plan, PushCommand

__all__ = ["Kinematics", "MotionConfig"]


class MotionConfig:
    """Heights and speeds of the motion around a push (metres, m/s, rad/s)."""

    def __init__(
        self, *, approach_height=0.15, min_height=0.012, vertical_speed=0.08, transfer_speed_fraction=0.5,
        step=0.01, settle=0.3,
    ):  # fmt: skip
        if not (approach_height > 0 and step > 0 and vertical_speed > 0 and 0 < transfer_speed_fraction <= 1):
            raise ValueError(
                "approach_height, step and vertical_speed must be > 0, transfer_speed_fraction in (0, 1]"
            )
        self.approach_height = approach_height  # above the push start (clears every object)
        self.min_height = min_height  # lowest rod-tip height above the table
        self.vertical_speed = vertical_speed  # descend and lift
        self.transfer_speed_fraction = transfer_speed_fraction  # of the joint speed limits
        self.vertical_steps = math.ceil(approach_height / step)  # IK waypoints of a vertical leg
        self.push_steps = 20  # IK waypoints along the push, whatever its length (one compilation)
        self.settle = settle  # s held at the end of every motion


class Kinematics:
    """Inverse and forward kinematics of an arm on the host (jitted once per shape).

    ``arm``: a ``robots.description.Arm``, a known name (``"pa10"``, ``"ur5e"``) or a path to an
    arm's MJCF; default the PA-10.
    """

    def __init__(self, config: MotionConfig | None = None, arm=None):
        self.config = config or MotionConfig()
        self.arm = description.load(arm if arm is not None else "pa10")
        model = self.arm.model()
        self.chain = description.arm_chain(model)
        self.index = description.arm_index(model)
        self.num_joints = self.index.num_joints
        self.lower, self.upper = np.asarray(self.index.lower), np.asarray(self.index.upper)
        self.speed_limits = np.asarray(self.arm.speed_limits, float)
        self.rest = np.asarray(self.arm.rest_posture, float)
        self._views = {}
        chain, index = self.chain, self.index
        down = jnp.array([0.0, 0.0, -1.0], jnp.float32)

        @jax.jit
        def solve_path(q0, tips):
            def body(q, tip):
                result = kinematics.solve_ik(chain=chain, q0=q, target_pos=tip, target_axis=down, index=index)
                return result.q, (result.q, result.reached)

            _, (qs, reached) = jax.lax.scan(body, q0, tips)
            return qs, reached

        self._solve_path = kinematics.full_precision(solve_path)
        self._tips = jax.jit(jax.vmap(lambda q: kinematics.forward_kinematics(chain, q)["rod_tip"]))
        self._camera_pose = jax.jit(lambda q: kinematics.camera_pose(chain, q))

    def tips(self, joints: np.ndarray) -> np.ndarray:
        """(T, 3) rod tip positions of joint rows (T, J)."""
        return np.asarray(self._tips(jnp.asarray(joints, jnp.float32)), float)

    def camera_pose(self, joints: np.ndarray) -> np.ndarray:
        """(4, 4) camera-to-base transform at ``joints`` (J,)."""
        return np.asarray(self._camera_pose(jnp.asarray(joints, jnp.float32)), float)

    def view_joints(self, position: tuple, look_at: tuple) -> tuple[np.ndarray, bool]:
        """Joints that put the camera at ``position`` (3,) looking at ``look_at`` (3,) (cached)."""
        key = (tuple(map(float, position)), tuple(map(float, look_at)))
        if key not in self._views:
            q, reached = kinematics.viewpoint_joints(self.chain, self.index, [key[0]], key[1])
            self._views[key] = (q[0].astype(float), bool(reached[0]))
        return self._views[key]

    def transfer_time(self, q0, q1) -> float:
        """Seconds of a joint-space move at a fraction of the speed limits (at least 0.5 s)."""
        fraction = self.config.transfer_speed_fraction
        return max(0.5, float(np.max(np.abs(np.asarray(q1) - q0) / (fraction * self.speed_limits))))

    def move_to(self, q0: np.ndarray, q1: np.ndarray) -> Plan:
        """A joint-space move from ``q0`` to ``q1`` (10 waypoints), then ``settle`` s held.

        A rod tip below ``approach_height`` (an arm stopped during a push) is first lifted
        straight up, so that the joint-space move never sweeps the rod through the objects.
        """
        lift = None
        if self.tips(np.asarray(q0, float)[None])[0, 2] < 0.95 * self.config.approach_height:
            lift = self.lift(q0)
            q0 = lift.joints[-1]
        t = self.transfer_time(q0, q1)
        s = np.linspace(0.0, 1.0, 10)
        joints = np.asarray(q0)[None] + s[:, None] * (np.asarray(q1) - q0)[None]
        joints = np.concatenate([joints, joints[-1:]])
        times = np.concatenate([s * t, [t + self.config.settle]])
        reached = True
        if lift is not None:
            joints = np.concatenate([lift.joints, joints[1:]])
            times = np.concatenate([lift.times, lift.times[-1] + times[1:]])
            reached = lift.reached
        return Plan(
            joints=joints,
            times=times,
            tips=self.tips(joints),
            reached=reached,
            pushing=np.zeros(len(times), bool),
        )

    def _line(self, a, b, count):
        fractions = np.linspace(0.0, 1.0, count + 1)[1:]
        return a[None] + fractions[:, None] * (b - a)[None]

    def plan_push(self, push: PushCommand, q0: np.ndarray) -> Plan:
        """The joint motion of ``push`` from the current joints ``q0`` (module docstring)."""
        cfg = self.config
        u = np.asarray(push.direction, float) * np.array([1.0, 1.0, 0.0])
        norm = np.linalg.norm(u)
        u = u / norm if norm > 0 and np.isfinite(norm) else np.array([np.nan, np.nan, 0.0])
        contact = np.asarray(push.contact, float).copy()
        contact[2] = max(contact[2], cfg.min_height) if np.isfinite(contact[2]) else contact[2]
        start = contact - push.approach * u
        end = contact + push.length * u
        up = np.array([0.0, 0.0, cfg.approach_height])
        legs = [  # (from, to, speed, pushing, waypoints)
            (start + up, start, cfg.vertical_speed, False, cfg.vertical_steps),
            (start, end, push.speed, True, cfg.push_steps),
            (end, end + up, cfg.vertical_speed, False, cfg.vertical_steps),
        ]
        tips, times, pushing = [start + up], [0.0], [False]
        for a, b, speed, contact_phase, count in legs:
            length = float(np.linalg.norm(b - a)) if np.all(np.isfinite(b - a)) else 0.0
            for p in self._line(a, b, count):
                tips.append(p)
                times.append(times[-1] + (length / count) / max(speed, 1e-9))
                pushing.append(contact_phase)
        tips = np.asarray(tips)
        if not np.all(np.isfinite(tips)):
            n = len(tips)
            joints = np.full((n, self.num_joints), np.nan)
            return Plan(
                joints=joints, times=np.asarray(times), tips=tips, reached=False, pushing=np.asarray(pushing)
            )
        qs, reached = self._solve_path(jnp.asarray(self.rest, jnp.float32), jnp.asarray(tips, jnp.float32))
        qs = np.asarray(qs, float)
        transfer = self.move_to(q0, qs[0])
        joints = np.concatenate([transfer.joints, qs[1:], qs[-1:]])
        t0 = transfer.times[-1]
        times = np.concatenate([transfer.times, t0 + np.asarray(times[1:]), [t0 + times[-1] + cfg.settle]])
        flags = np.concatenate([transfer.pushing, np.asarray(pushing[1:]), [False]])
        return Plan(
            joints=joints,
            times=times,
            tips=self.tips(joints),
            reached=bool(np.all(reached)),
            pushing=flags,
            tare_at=float(t0),
        )

    def lift(self, q0: np.ndarray) -> Plan:
        """Straight up by ``approach_height`` from the rod tip at ``q0`` (the retreat after a force stop)."""
        cfg = self.config
        tip = self.tips(np.asarray(q0)[None])[0]
        tips = self._line(tip, tip + np.array([0.0, 0.0, cfg.approach_height]), cfg.vertical_steps)
        qs, reached = self._solve_path(jnp.asarray(q0, jnp.float32), jnp.asarray(tips, jnp.float32))
        joints = np.concatenate([np.asarray(q0)[None], np.asarray(qs, float)])
        step = cfg.approach_height / cfg.vertical_steps / cfg.vertical_speed
        times = np.arange(len(joints)) * step
        return Plan(
            joints=joints,
            times=times,
            tips=self.tips(joints),
            reached=bool(np.all(reached)),
            pushing=np.zeros(len(times), bool),
        )
