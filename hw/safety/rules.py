"""The envelope's rules: what a push and its plan may ask of the arm, checked before anything moves.

Pure functions over NumPy (nothing traced, no threads). Each rule has a stable name (``RULES``,
``Verdict.rule``). ``check`` runs ``check_push`` (shape, finite, unit_direction, push_length,
approach_length, speed, workspace), then ``check_plan`` (shape, finite, times, ik, joint_position,
joint_speed, workspace, table, speed; also ``check_motion``, for a plan without a push) and
answers the first rule broken:

    shape            contact and direction (3,); plan joints (T, J), tips (T, 3), times (T,),
                     pushing empty or (T,); every number converts to float
    finite           every number of the push and the plan is finite
    unit_direction   |direction| within 1e-3 of 1, and its horizontal part at least
                     ``min_horizontal`` (0.5: at most 60 degrees from the table plane)
    push_length      0 < push.length <= max_push_length
    approach_length  0 <= push.approach <= max_approach
    speed            0 < push.speed <= max_cartesian_speed, and the rod tip's speed between
                     consecutive plan waypoints <= max_cartesian_speed where either is a pushing
                     waypoint (plan.pushing), <= max_transfer_speed elsewhere
    workspace        contact, push start (contact - approach u) and end (contact + length u),
                     u the unit horizontal direction, and every pushing plan tip inside the
                     workspace box; every other tip (free motion) inside the motion box
    times            T >= 1, times[0] >= 0, strictly increasing, one per joint row and tip
    ik               plan.reached
    joint_position   every plan joint row within [joint_lower, joint_upper]
    joint_speed      |finite difference of plan.joints over plan.times| <= joint_speed, and from
                     ``start`` (the arm's joints now, if given) to the first waypoint at times[0]
    table            every plan tip z >= table_height + tip_margin

Every comparison is plain ``value <= limit`` (no hidden tolerance): a planner plans inside the
limits with its own slack. The push's geometry (start, end) follows
``robots.kinematics.push_waypoints``: the horizontal part of ``direction``, normalised.
``check_motion`` is one check per group of rules (``_MOTION_CHECKS``), run in that order.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from hw.safety.limits import Limits, default_limits
from robots.interface import Plan, PushCommand, SafetyViolation

__all__ = ["RULES", "Verdict", "check", "check_motion", "check_plan", "check_push"]

RULES = (
    "shape",
    "finite",
    "unit_direction",
    "push_length",
    "approach_length",
    "speed",
    "workspace",
    "times",
    "ik",
    "joint_position",
    "joint_speed",
    "table",
)

_UNIT_TOL = 1e-3  # |direction| may differ from 1 by this much (float32 normalisation)


@dataclass(frozen=True)
class Verdict:
    """The envelope's answer: ``ok``, and when not, the ``rule`` (one of ``RULES``) and why."""

    ok: bool
    rule: str = ""
    reason: str = ""

    def __bool__(self) -> bool:
        return self.ok

    def require(self) -> None:
        """Raises ``SafetyViolation("rule: reason")`` unless ok."""
        if not self.ok:
            raise SafetyViolation(f"{self.rule}: {self.reason}")


_OK = Verdict(True)


def _reject(rule: str, reason: str) -> Verdict:
    return Verdict(False, rule, reason)


def _vec(x, n):
    """``x`` as a float array of shape (n,), or None."""
    try:
        a = np.asarray(x, dtype=float)
    except (TypeError, ValueError):
        return None
    return a if a.shape == (n,) else None


def _num(x):
    try:
        a = np.asarray(x, dtype=float)
    except (TypeError, ValueError):
        return None
    return float(a) if a.shape == () else None


def _fmt(v) -> str:
    return np.array2string(np.asarray(v, dtype=float), precision=4, separator=", ", suppress_small=True)


def _outside_box(p: np.ndarray, limits: Limits, box=None) -> str:
    """Why point ``p`` (3,) is outside ``box`` (default the workspace box), or ""."""
    lower, upper = box if box is not None else (limits.workspace_lower, limits.workspace_upper)
    name = "workspace" if box is None or lower is limits.workspace_lower else "motion"
    for i, axis in enumerate("xyz"):
        if p[i] < lower[i]:
            return f"{axis}={p[i]:.4f} m < {name}_lower {lower[i]:.4f} m"
        if p[i] > upper[i]:
            return f"{axis}={p[i]:.4f} m > {name}_upper {upper[i]:.4f} m"
    return ""


def _push_arrays(push: PushCommand):
    """(contact, direction, length, approach, speed) as floats, or a shape Verdict."""
    contact, direction = _vec(push.contact, 3), _vec(push.direction, 3)
    if contact is None:
        return _reject("shape", f"push.contact must be 3 numbers, got {np.shape(push.contact)}")
    if direction is None:
        return _reject("shape", f"push.direction must be 3 numbers, got {np.shape(push.direction)}")
    scalars = {}
    for name in ("length", "approach", "speed"):
        v = _num(getattr(push, name))
        if v is None:
            return _reject("shape", f"push.{name} must be a number, got {getattr(push, name)!r}")
        scalars[name] = v
    return contact, direction, scalars["length"], scalars["approach"], scalars["speed"]


def _push_finite(contact, direction, length, approach, speed) -> Verdict:
    for name, v in (("contact", contact), ("direction", direction)):
        if not np.all(np.isfinite(v)):
            return _reject("finite", f"push.{name} = {_fmt(v)} is not finite")
    for name, v in (("length", length), ("approach", approach), ("speed", speed)):
        if not math.isfinite(v):
            return _reject("finite", f"push.{name} = {v} is not finite")
    return _OK


def check_push(push: PushCommand, limits: Limits | None = None) -> Verdict:
    """Checks a push command alone (rules shape, finite, unit_direction, push_length,
    approach_length, speed and workspace of the push; see the module docstring)."""
    limits = limits if limits is not None else default_limits()
    parsed = _push_arrays(push)
    if isinstance(parsed, Verdict):
        return parsed
    contact, direction, length, approach, speed = parsed
    v = _push_finite(*parsed)
    if not v.ok:
        return v

    norm = float(np.linalg.norm(direction))
    if abs(norm - 1.0) > _UNIT_TOL:
        return _reject("unit_direction", f"|push.direction| = {norm:.6f}, not 1 (tolerance {_UNIT_TOL})")
    horizontal = float(np.linalg.norm(direction[:2])) / norm
    if horizontal < limits.min_horizontal:
        return _reject(
            "unit_direction",
            f"push.direction {_fmt(direction)} has horizontal part {horizontal:.4f} "
            f"< min_horizontal {limits.min_horizontal:.4f}",
        )

    if not 0.0 < length <= limits.max_push_length:
        return _reject(
            "push_length", f"push.length = {length:.4f} m, not in (0, {limits.max_push_length:.4f}] m"
        )
    if not 0.0 <= approach <= limits.max_approach:
        return _reject(
            "approach_length", f"push.approach = {approach:.4f} m, not in [0, {limits.max_approach:.4f}] m"
        )
    if not 0.0 < speed <= limits.max_cartesian_speed:
        return _reject(
            "speed",
            f"push.speed = {speed:.4f} m/s, not in (0, max_cartesian_speed "
            f"{limits.max_cartesian_speed:.4f}] m/s",
        )

    u = np.array([direction[0], direction[1], 0.0])
    u = u / np.linalg.norm(u)
    for name, p in (("contact", contact), ("start", contact - approach * u), ("end", contact + length * u)):
        why = _outside_box(p, limits)
        if why:
            return _reject("workspace", f"push {name} {_fmt(p)}: {why}")
    return _OK


def check_plan(
    push: PushCommand, plan: Plan, limits: Limits | None = None, *, start: np.ndarray | None = None
) -> Verdict:
    """Checks a plan (rules shape, finite, times, ik, joint_position, joint_speed, workspace of
    the tips, table, speed of the tip; see the module docstring).

    ``push`` is checked for shape and finiteness too, so that ``check_plan`` alone never reasons
    about numbers it has not checked; its other rules are ``check_push``'s. ``start`` (J,), the
    arm's joints now, adds the move from there to the first waypoint (reached at ``times[0]``)
    to the joint_speed rule; a plan whose first waypoint is at ``times[0] = 0`` must then begin
    exactly at ``start``.
    """
    limits = limits if limits is not None else default_limits()
    parsed = _push_arrays(push)
    if isinstance(parsed, Verdict):
        return parsed
    v = _push_finite(*parsed)
    if not v.ok:
        return v
    return check_motion(plan, limits, start=start)


class _Motion(NamedTuple):
    """A plan's arrays, parsed (shapes checked), for the checks of ``check_motion``."""

    joints: np.ndarray  # (T, J)
    times: np.ndarray  # (T,)
    tips: np.ndarray  # (T, 3)
    in_contact: np.ndarray  # (T,) bool; without a pushing mask every waypoint counts (the strict reading)
    reached: object  # plan.reached, read by the ik rule
    start: np.ndarray | None  # (J,), the arm's joints now


def _parse_motion(plan: Plan, limits: Limits, start) -> _Motion | Verdict:
    """Rule shape: the plan's arrays (and ``start``) as floats of the arm's shapes."""
    try:
        joints = np.asarray(plan.joints, dtype=float)
        times = np.asarray(plan.times, dtype=float)
        tips = np.asarray(plan.tips, dtype=float)
        pushing = np.asarray(plan.pushing)
    except (TypeError, ValueError) as e:
        return _reject("shape", f"plan arrays must be numbers ({e})")
    nj = limits.num_joints
    if joints.ndim != 2 or joints.shape[1] != nj:
        return _reject("shape", f"plan.joints must be (T, {nj}) (the arm's joints), got {joints.shape}")
    if tips.ndim != 2 or tips.shape[1] != 3:
        return _reject("shape", f"plan.tips must be (T, 3), got {tips.shape}")
    if times.ndim != 1:
        return _reject("shape", f"plan.times must be (T,), got {times.shape}")
    if pushing.ndim != 1 or pushing.size not in (0, joints.shape[0]):
        return _reject("shape", f"plan.pushing must be empty or ({joints.shape[0]},), got {pushing.shape}")
    q0 = None
    if start is not None:
        q0 = _vec(start, nj)
        if q0 is None:
            return _reject("shape", f"start must be {nj} joint angles, got {np.shape(start)}")
    in_contact = pushing.astype(bool) if pushing.size else np.ones(joints.shape[0], bool)
    return _Motion(joints, times, tips, in_contact, plan.reached, q0)


def _finite(m: _Motion, limits: Limits) -> Verdict:
    """Rule finite: every number of the plan (and ``start``)."""
    for name, a in (("joints", m.joints), ("times", m.times), ("tips", m.tips)):
        bad = np.argwhere(~np.isfinite(a))
        if bad.size:
            return _reject(
                "finite", f"plan.{name}{tuple(bad[0].tolist())} = {a[tuple(bad[0])]} is not finite"
            )
    if m.start is not None and not np.all(np.isfinite(m.start)):
        return _reject("finite", f"start = {_fmt(m.start)} is not finite")
    return _OK


def _times(m: _Motion, limits: Limits) -> Verdict:
    """Rules times and ik: one time per joint row and tip, from >= 0, strictly increasing; reached."""
    times, n = m.times, m.times.shape[0]
    if n < 1:
        return _reject("times", "plan has no waypoints")
    if m.joints.shape[0] != n or m.tips.shape[0] != n:
        return _reject(
            "times",
            f"plan has {n} times but {m.joints.shape[0]} joint rows and {m.tips.shape[0]} tips "
            "(must be equal)",
        )
    if times[0] < 0:
        return _reject("times", f"plan.times[0] = {times[0]:.4f} s < 0")
    dt = np.diff(times)
    if np.any(dt <= 0):
        i = int(np.flatnonzero(dt <= 0)[0])
        return _reject(
            "times",
            f"plan.times not strictly increasing: times[{i}] = {times[i]:.6f} s, "
            f"times[{i + 1}] = {times[i + 1]:.6f} s",
        )
    if not bool(np.all(np.asarray(m.reached))):
        return _reject("ik", "plan.reached is False: inverse kinematics missed a waypoint")
    return _OK


def _joint_positions(m: _Motion, limits: Limits) -> Verdict:
    """Rule joint_position: every joint row within [joint_lower, joint_upper]."""
    for i in range(limits.num_joints):
        lo, hi = limits.joint_lower[i], limits.joint_upper[i]
        col = m.joints[:, i]
        below, above = np.flatnonzero(col < lo), np.flatnonzero(col > hi)
        if below.size:
            k = int(below[0])
            return _reject(
                "joint_position", f"waypoint {k} joint{i + 1} = {col[k]:.4f} rad < joint_lower {lo:.4f} rad"
            )
        if above.size:
            k = int(above[0])
            return _reject(
                "joint_position", f"waypoint {k} joint{i + 1} = {col[k]:.4f} rad > joint_upper {hi:.4f} rad"
            )
    return _OK


def _joint_speeds(m: _Motion, limits: Limits) -> Verdict:
    """Rule joint_speed: from ``start`` to the first waypoint, then between waypoints."""
    joints, times, q0 = m.joints, m.times, m.start
    if q0 is not None:
        # The move from the arm's joints now to the first waypoint; positions of `start` itself
        # are not the plan's to refuse (a stopped arm may rest anywhere), only its speed.
        if times[0] == 0.0:
            if np.any(q0 != joints[0]):
                return _reject(
                    "joint_speed",
                    f"plan starts at times[0] = 0 at {_fmt(joints[0])}, but the arm is at {_fmt(q0)}",
                )
        else:
            rate = np.abs(joints[0] - q0) / times[0]
            over = np.flatnonzero(rate > limits.joint_speed)
            if over.size:
                i = int(over[0])
                return _reject(
                    "joint_speed",
                    f"start to waypoint 0: joint{i + 1} at {rate[i]:.4f} rad/s > joint_speed "
                    f"{limits.joint_speed[i]:.4f} rad/s",
                )
    if times.shape[0] > 1:
        rate = np.abs(np.diff(joints, axis=0)) / np.diff(times)[:, None]  # (T-1, J)
        over = np.argwhere(rate > limits.joint_speed[None, :])
        if over.size:
            k, i = (int(v) for v in over[0])
            return _reject(
                "joint_speed",
                f"waypoint {k} to {k + 1}: joint{i + 1} at {rate[k, i]:.4f} rad/s > joint_speed "
                f"{limits.joint_speed[i]:.4f} rad/s",
            )
    return _OK


def _tips(m: _Motion, limits: Limits) -> Verdict:
    """Rules workspace, table and speed of the rod tips (the pushing ones in the workspace box)."""
    tips, in_contact, n = m.tips, m.in_contact, m.tips.shape[0]
    for k in range(n):
        box = (limits.workspace_lower, limits.workspace_upper) if in_contact[k] else None
        why = _outside_box(tips[k], limits, box or (limits.motion_lower, limits.motion_upper))
        if why:
            phase = "push" if box else "free motion"
            return _reject("workspace", f"plan tip {k} ({phase}) {_fmt(tips[k])}: {why}")
    floor = limits.table_height + limits.tip_margin
    low = np.flatnonzero(tips[:, 2] < floor)
    if low.size:
        k = int(low[0])
        return _reject(
            "table",
            f"plan tip {k} z = {tips[k, 2]:.4f} m < table_height + tip_margin = {floor:.4f} m",
        )
    if n > 1:
        tip_speed = np.linalg.norm(np.diff(tips, axis=0), axis=1) / np.diff(m.times)
        pushing_leg = in_contact[1:] | in_contact[:-1]
        cap = np.where(pushing_leg, limits.max_cartesian_speed, limits.max_transfer_speed)
        over = np.flatnonzero(tip_speed > cap)
        if over.size:
            k = int(over[0])
            name = "max_cartesian_speed" if pushing_leg[k] else "max_transfer_speed"
            return _reject(
                "speed",
                f"waypoint {k} to {k + 1}: rod tip at {tip_speed[k]:.4f} m/s > {name} {cap[k]:.4f} m/s",
            )
    return _OK


# check_motion's checks after the shape rule, in the order of the module docstring's plan rules.
_MOTION_CHECKS = (_finite, _times, _joint_positions, _joint_speeds, _tips)


def check_motion(plan: Plan, limits: Limits | None = None, *, start: np.ndarray | None = None) -> Verdict:
    """The plan rules of ``check_plan`` for a motion without a push (a camera move, a retreat):
    shape, finite, times, ik, joint_position, joint_speed, workspace, table and speed of the tips."""
    limits = limits if limits is not None else default_limits()
    motion = _parse_motion(plan, limits, start)
    if isinstance(motion, Verdict):
        return motion
    for rule in _MOTION_CHECKS:
        verdict = rule(motion, limits)
        if not verdict.ok:
            return verdict
    return _OK


def check(
    push: PushCommand, plan: Plan, limits: Limits | None = None, *, start: np.ndarray | None = None
) -> Verdict:
    """``check_push``, then ``check_plan``: the first rule broken, or ``Verdict(True)``."""
    limits = limits if limits is not None else default_limits()
    v = check_push(push, limits)
    return v if not v.ok else check_plan(push, plan, limits, start=start)
