"""The safety envelope: what a push may ask of the arm, checked before anything moves.

Pure functions over NumPy (nothing traced, no threads); this module needs only NumPy and the
standard library, so importing it never pulls in JAX or MuJoCo.

    limits = default_limits()                      # the PA-10's (robots/assets/pa10.xml), or Limits()
    limits = default_limits(arm="ur5e")           # another arm's joint ranges and speeds (robots.description)
    verdict = check(push, plan, limits)            # Verdict(ok, rule, reason)
    verdict.require()                              # raises SafetyViolation when not ok

While the arm moves, three monitors with pure update methods watch it: ``ForceFilter`` (moving
average of the force magnitude), ``Watchdog`` (the state stream is fresh) and ``Deadline`` (the
push takes no longer than planned, with slack; ``push_deadline`` gives the seconds).

Rules (``RULES``, each a stable ``Verdict.rule`` name). ``check`` runs ``check_push`` (shape, finite,
unit_direction, push_length, approach_length, speed, workspace), then ``check_plan`` (shape, finite,
times, ik, joint_position, joint_speed, workspace, table, speed; also ``check_motion``, for a plan
without a push) and answers the first rule broken:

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
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import math
import os
import xml.etree.ElementTree as ET
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from robots import description
from robots.interface import Plan, PushCommand, SafetyViolation

__all__ = [
    "DEFAULT_MJCF",
    "JOINT_MARGIN",
    "JOINT_NAMES",
    "JOINT_SPEED",
    "RULES",
    "Deadline",
    "ForceFilter",
    "Limits",
    "Verdict",
    "Watchdog",
    "check",
    "check_motion",
    "check_plan",
    "check_push",
    "default_limits",
    "joint_ranges",
    "limits_from_toml",
    "override",
    "push_deadline",
]

# The PA-10's description (`robots.description`: its MJCF, joint names and the published joint
# speed limits in rad/s), the default arm. Any other arm: `default_limits(arm=...)`; the envelope's
# joint arrays have the arm's J entries (`Limits.num_joints`).
DEFAULT_MJCF = description.ASSET
JOINT_NAMES = description.JOINT_NAMES
JOINT_SPEED = tuple(float(v) for v in description.SPEED_LIMITS)
# Joint ranges are the model's minus this much at each end (1 degree): IK clips to the model's
# exact range, so a plan that rests on a hard limit is refused rather than driven into the stop.
JOINT_MARGIN = math.radians(1.0)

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


@functools.lru_cache(maxsize=8)
def _joint_ranges_cached(path: str) -> tuple[tuple[float, ...], tuple[float, ...]]:
    root = ET.parse(path).getroot()
    compiler = root.find("compiler")
    angle = compiler.get("angle", "degree") if compiler is not None else "degree"
    if angle not in ("degree", "radian"):
        raise ValueError(f"{path}: unknown <compiler angle={angle!r}>")
    scale = math.pi / 180.0 if angle == "degree" else 1.0
    joints = {j.get("name"): j for j in root.iter("joint")}
    lower, upper = [], []
    for name in JOINT_NAMES:
        if name not in joints:
            raise ValueError(f"{path}: no <joint name={name!r}>")
        lo, hi = description.joint_range(path, name, joints[name].get("range"), scale)  # the arms' rules
        lower.append(lo)
        upper.append(hi)
    return tuple(lower), tuple(upper)


def joint_ranges(mjcf_path: str | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The PA-10's joints' ranges ``(lower (7,), upper (7,))`` in rad, read from an MJCF file
    (``<joint name="joint1".."joint7" range=...>``, degrees or radians per ``<compiler angle>``).
    Any arm's ranges: ``robots.description.load(name_or_path).lower`` / ``.upper``."""
    lower, upper = _joint_ranges_cached(os.path.abspath(mjcf_path or DEFAULT_MJCF))
    return np.array(lower), np.array(upper)


def _default_joint_lower() -> np.ndarray:
    return joint_ranges()[0] + JOINT_MARGIN


def _default_joint_upper() -> np.ndarray:
    return joint_ranges()[1] - JOINT_MARGIN


def _frozen(value, shape, name) -> np.ndarray:
    try:
        a = np.array(value, dtype=float)
    except (TypeError, ValueError) as e:
        raise ValueError(f"Limits.{name}: not numbers ({value!r})") from e
    if a.shape != shape:
        raise ValueError(f"Limits.{name}: shape {a.shape}, expected {shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"Limits.{name}: not finite ({a})")
    a.setflags(write=False)
    return a


_ARRAY_FIELDS = (
    "workspace_lower", "workspace_upper", "motion_lower", "motion_upper", "joint_lower", "joint_upper",
    "joint_speed",
)  # fmt: skip


@dataclass(frozen=True, eq=False)
class Limits:
    """The envelope's numbers (metres, seconds, radians, newtons; robot base frame).

    ``Limits()`` is the default envelope, the same as ``default_limits()`` (the PA-10's joints).
    Arrays are stored as read-only float arrays (so two Limits compare by identity);
    ``joint_lower``, ``joint_upper`` and ``joint_speed`` have one entry per joint of the arm (J,
    ``num_joints``, from ``joint_lower``); the constructor raises ``ValueError`` naming a bad field.
    """

    # The episode's workspace box (miil_jax.episode.EpisodeConfig.workspace_lower/upper).
    workspace_lower: np.ndarray = field(default_factory=lambda: np.array([0.3, -0.45, -0.05]))
    workspace_upper: np.ndarray = field(default_factory=lambda: np.array([0.95, 0.45, 0.4]))
    table_height: float = 0.0  # the table plane z (EpisodeConfig.table_height)
    # The rod tip (pa10.xml's rod_tip site, the rod capsule's lowest surface point: 0.2 m + its
    # 0.01 m radius below the tool frame) never comes closer to the table than this.
    tip_margin: float = 0.01
    max_push_length: float = 0.15  # push.length, travel past the contact
    max_approach: float = 0.10  # push.approach, free travel before the contact
    max_cartesian_speed: float = 0.10  # m/s: push.speed and the rod tip between pushing waypoints
    max_transfer_speed: float = 1.0  # m/s: the rod tip between waypoints of a free motion
    # Free motions (camera viewpoints, transfers between pushes) stay in this larger box; only the
    # push itself (plan.pushing) must stay in the workspace box.
    motion_lower: np.ndarray = field(default_factory=lambda: np.array([-0.2, -0.9, -0.05]))
    motion_upper: np.ndarray = field(default_factory=lambda: np.array([1.1, 0.9, 1.2]))
    min_horizontal: float = 0.5  # smallest horizontal norm of the unit push direction
    joint_lower: np.ndarray = field(default_factory=_default_joint_lower)  # the arm's + JOINT_MARGIN
    joint_upper: np.ndarray = field(default_factory=_default_joint_upper)  # the arm's - JOINT_MARGIN
    joint_speed: np.ndarray = field(default_factory=lambda: np.array(JOINT_SPEED))  # rad/s
    force_limit: float = 40.0  # N, on the filtered force magnitude (ForceFilter)
    force_filter_s: float = 0.08  # s, the ForceFilter window
    watchdog_s: float = 0.1  # s, the longest gap in the state stream
    deadline_factor: float = 1.5  # a push may take its planned duration times this ...
    deadline_margin_s: float = 1.0  # ... plus this many seconds (push_deadline)

    @property
    def num_joints(self) -> int:
        """J, the arm's joints: the length of ``joint_lower`` (``joint_upper``, ``joint_speed`` match)."""
        return int(self.joint_lower.shape[0])

    def __post_init__(self):
        joints = np.shape(self.joint_lower)
        if len(joints) != 1 or joints[0] < 1:
            raise ValueError(f"Limits.joint_lower: shape {joints}, expected (J,) with J >= 1 joints")
        for name, shape in (
            ("workspace_lower", (3,)),
            ("workspace_upper", (3,)),
            ("motion_lower", (3,)),
            ("motion_upper", (3,)),
            ("joint_lower", joints),
            ("joint_upper", joints),
            ("joint_speed", joints),
        ):
            object.__setattr__(self, name, _frozen(getattr(self, name), shape, name))
        for f in dataclasses.fields(self):
            if f.name in _ARRAY_FIELDS:
                continue
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, int | float | np.floating | np.integer):
                raise ValueError(f"Limits.{f.name}: expected a number, got {value!r}")
            if not math.isfinite(value):
                raise ValueError(f"Limits.{f.name}: not finite ({value})")
            object.__setattr__(self, f.name, float(value))
        for lo, hi in (
            ("workspace_lower", "workspace_upper"),
            ("motion_lower", "motion_upper"),
            ("joint_lower", "joint_upper"),
        ):
            bad = np.flatnonzero(getattr(self, lo) >= getattr(self, hi))
            if bad.size:
                raise ValueError(f"Limits.{lo} must be below Limits.{hi} (index {bad.tolist()})")
        # The physical bounds of an arm joint (robots.description), re-checked here so that no arm file
        # and no [safety] table can switch the joint checks off with a limit no arm has.
        reach = np.maximum(np.abs(self.joint_lower), np.abs(self.joint_upper))
        bad = np.flatnonzero(reach > description.MAX_ANGLE)
        if bad.size:
            raise ValueError(
                f"Limits.joint_lower/joint_upper: joint {bad.tolist()} reaches past {description.MAX_TURNS} "
                f"turns (|limit| <= robots.description.MAX_ANGLE = {description.MAX_ANGLE:.4g} rad): "
                f"lower {self.joint_lower[bad].tolist()}, upper {self.joint_upper[bad].tolist()}"
            )
        if np.any(self.joint_speed <= 0):
            raise ValueError(f"Limits.joint_speed must be positive ({self.joint_speed})")
        description.check_joint_bounds(self.joint_speed, where="Limits.joint_speed")
        for name in (
            "max_push_length",
            "max_cartesian_speed",
            "max_transfer_speed",
            "force_limit",
            "force_filter_s",
            "watchdog_s",
        ):
            if getattr(self, name) <= 0:
                raise ValueError(f"Limits.{name} must be positive ({getattr(self, name)})")
        for name in ("tip_margin", "max_approach", "deadline_margin_s"):
            if getattr(self, name) < 0:
                raise ValueError(f"Limits.{name} must be >= 0 ({getattr(self, name)})")
        if not 0.0 < self.min_horizontal <= 1.0:
            raise ValueError(f"Limits.min_horizontal must be in (0, 1] ({self.min_horizontal})")
        if self.deadline_factor < 1.0:
            raise ValueError(f"Limits.deadline_factor must be >= 1 ({self.deadline_factor})")


_FIELDS = tuple(f.name for f in dataclasses.fields(Limits))


def override(limits: Limits, **overrides) -> Limits:
    """``limits`` with some fields replaced; an unknown name is a ``ValueError`` that lists the known."""
    unknown = sorted(set(overrides) - set(_FIELDS))
    if unknown:
        raise ValueError(f"unknown safety limit(s) {unknown}; known: {', '.join(_FIELDS)}")
    return dataclasses.replace(limits, **overrides)


def default_limits(
    mjcf_path: str | None = None, *, arm=None, joint_margin: float = JOINT_MARGIN, **overrides
) -> Limits:
    """The default envelope for an arm, then ``overrides`` (field names).

    ``arm`` (a ``robots.description.Arm``, a known name such as ``"ur5e"``, or a path to an arm's
    MJCF): its joint ranges shrunk by ``joint_margin`` rad at each end and its speed limits (one
    entry per joint). Without ``arm``: the PA-10's, with the joint ranges of ``mjcf_path`` (default
    ``DEFAULT_MJCF``; its joints ``joint1`` .. ``joint7``, see ``joint_ranges``).
    """
    if not (math.isfinite(joint_margin) and joint_margin >= 0):
        raise ValueError(f"joint_margin must be finite and >= 0 ({joint_margin})")
    if arm is not None:
        if mjcf_path is not None:
            raise ValueError("default_limits: pass arm= or mjcf_path, not both")
        described = description.load(arm)
        lower, upper, speed = described.lower, described.upper, described.speed_limits
    else:
        lower, upper = joint_ranges(mjcf_path)
        speed = np.array(JOINT_SPEED)
    base = Limits(joint_lower=lower + joint_margin, joint_upper=upper - joint_margin, joint_speed=speed)
    return override(base, **overrides)


def limits_from_toml(section: Mapping, base: Limits | None = None) -> Limits:
    """Limits from one config file section (the ``[safety]`` table, as ``tomllib`` parses it).

    Keys are ``Limits`` field names; arrays are lists (``joint_speed = [1, 1, 2, 2, 2, 6.28,
    6.28]``). Missing keys keep ``base`` (default ``default_limits()``); unknown keys and bad values
    raise ``ValueError``.
    """
    if not isinstance(section, Mapping):
        raise ValueError(f"the [safety] section must be a table, got {type(section).__name__}")
    bad = [k for k in section if not isinstance(k, str)]
    if bad:
        raise ValueError(f"[safety] keys must be strings: {bad}")
    unknown = sorted(set(section) - set(_FIELDS))
    if unknown:
        raise ValueError(f"unknown key(s) {unknown} in [safety]; known: {', '.join(_FIELDS)}")
    try:
        return override(base if base is not None else default_limits(), **dict(section))
    except ValueError as e:
        raise ValueError(f"[safety]: {e}") from e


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


def check_motion(plan: Plan, limits: Limits | None = None, *, start: np.ndarray | None = None) -> Verdict:
    """The plan rules of ``check_plan`` for a motion without a push (a camera move, a retreat):
    shape, finite, times, ik, joint_position, joint_speed, workspace, table and speed of the tips."""
    limits = limits if limits is not None else default_limits()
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

    for name, a in (("joints", joints), ("times", times), ("tips", tips)):
        bad = np.argwhere(~np.isfinite(a))
        if bad.size:
            return _reject(
                "finite", f"plan.{name}{tuple(bad[0].tolist())} = {a[tuple(bad[0])]} is not finite"
            )
    if q0 is not None and not np.all(np.isfinite(q0)):
        return _reject("finite", f"start = {_fmt(q0)} is not finite")

    n = times.shape[0]
    if n < 1:
        return _reject("times", "plan has no waypoints")
    if joints.shape[0] != n or tips.shape[0] != n:
        return _reject(
            "times",
            f"plan has {n} times but {joints.shape[0]} joint rows and {tips.shape[0]} tips (must be equal)",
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

    if not bool(np.all(np.asarray(plan.reached))):
        return _reject("ik", "plan.reached is False: inverse kinematics missed a waypoint")

    for i in range(nj):
        lo, hi = limits.joint_lower[i], limits.joint_upper[i]
        col = joints[:, i]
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
    if n > 1:
        rate = np.abs(np.diff(joints, axis=0)) / dt[:, None]  # (T-1, J)
        over = np.argwhere(rate > limits.joint_speed[None, :])
        if over.size:
            k, i = (int(v) for v in over[0])
            return _reject(
                "joint_speed",
                f"waypoint {k} to {k + 1}: joint{i + 1} at {rate[k, i]:.4f} rad/s > joint_speed "
                f"{limits.joint_speed[i]:.4f} rad/s",
            )

    # Without a pushing mask every waypoint counts as pushing (the strict reading).
    in_contact = pushing.astype(bool) if pushing.size else np.ones(n, bool)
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
        tip_speed = np.linalg.norm(np.diff(tips, axis=0), axis=1) / dt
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


def check(
    push: PushCommand, plan: Plan, limits: Limits | None = None, *, start: np.ndarray | None = None
) -> Verdict:
    """``check_push``, then ``check_plan``: the first rule broken, or ``Verdict(True)``."""
    limits = limits if limits is not None else default_limits()
    v = check_push(push, limits)
    return v if not v.ok else check_plan(push, plan, limits, start=start)


def push_deadline(plan: Plan, limits: Limits | None = None) -> float:
    """Seconds a push may take from its first command: the plan's last time (its duration from
    the start) times ``deadline_factor`` plus ``deadline_margin_s``."""
    limits = limits if limits is not None else default_limits()
    times = np.asarray(plan.times, dtype=float)
    duration = float(times[-1]) if times.size else 0.0
    if not math.isfinite(duration) or duration < 0:
        raise ValueError(f"plan duration {duration} s is not a finite time >= 0")
    return duration * limits.deadline_factor + limits.deadline_margin_s


class ForceFilter:
    """Moving average of the force magnitude over the last ``window_s`` seconds of readings.

    ``update(force, stamp)`` adds the reading ``|force - tare|`` (force (3,) N, or the first three
    entries of a wrench (6,)) stamped ``stamp`` s and returns the mean of every reading with
    ``stamp > latest - window_s`` (so a window always holds the latest reading). Stamps must not
    go backwards (``ValueError``). ``exceeded(limit)`` is True when that mean is over ``limit``: a
    single spike trips it only if it is above ``limit`` times the number of readings in the window
    (with a 1 kHz sensor and an 80 ms window, 80 readings); a sustained excess trips it within about
    one window. The first reading of a push is a window of one: a push that starts over the limit
    stops at once. A non-finite reading makes the mean non-finite for one window, and
    ``exceeded`` treats a non-finite mean as over any limit (fail safe). ``peak`` is the largest
    filtered value so far (``PushReport.peak_force``).
    """

    def __init__(self, window_s: float, tare: np.ndarray | None = None):
        if not (math.isfinite(window_s) and window_s > 0):
            raise ValueError(f"ForceFilter window_s must be positive and finite ({window_s})")
        self.window_s = float(window_s)
        self.tare = np.zeros(3) if tare is None else np.asarray(tare, dtype=float)[:3].copy()
        if self.tare.shape != (3,):
            raise ValueError(f"ForceFilter tare must be 3 numbers, got {np.shape(tare)}")
        self._readings: collections.deque[tuple[float, float]] = collections.deque()
        self.value = 0.0  # the filtered magnitude after the last update, N
        self.peak = 0.0

    def update(self, force: np.ndarray, stamp: float) -> float:
        """Adds one reading; returns the filtered magnitude (N)."""
        f = np.asarray(force, dtype=float).reshape(-1)
        if f.shape[0] not in (3, 6):
            raise ValueError(f"force must be (3,) or (6,), got {np.shape(force)}")
        stamp = float(stamp)
        if not math.isfinite(stamp):
            raise ValueError(f"reading stamp {stamp} is not finite")
        if self._readings and stamp < self._readings[-1][0]:
            raise ValueError(f"reading stamp {stamp} is before the previous one {self._readings[-1][0]}")
        self._readings.append((stamp, float(np.linalg.norm(f[:3] - self.tare))))
        while self._readings[0][0] <= stamp - self.window_s:
            self._readings.popleft()
        # A plain sum (no running total to drift); the window holds tens of readings.
        self.value = sum(m for _, m in self._readings) / len(self._readings)
        if math.isfinite(self.value):
            self.peak = max(self.peak, self.value)
        return self.value

    def exceeded(self, limit: float) -> bool:
        """Whether the filtered magnitude is over ``limit`` N (or not finite)."""
        return not self.value <= limit

    def reset(self) -> None:
        """Forgets every reading (a new push)."""
        self._readings.clear()
        self.value, self.peak = 0.0, 0.0


class Watchdog:
    """Is the stream fresh? ``feed(stamp)`` on every reading, ``expired(now)`` when the newest
    stamp fed (or ``start``) is more than ``timeout_s`` before ``now``.

    A watchdog never fed and given no ``start`` is expired (no data is not fresh data). A stamp
    older than the newest one fed does not make it younger.
    """

    def __init__(self, timeout_s: float, start: float | None = None):
        if not (math.isfinite(timeout_s) and timeout_s > 0):
            raise ValueError(f"Watchdog timeout_s must be positive and finite ({timeout_s})")
        self.timeout_s = float(timeout_s)
        self.last = None if start is None else float(start)

    def feed(self, stamp: float) -> None:
        """Records a reading stamped ``stamp`` s; a non-finite or older stamp than the newest is ignored."""
        stamp = float(stamp)
        if math.isfinite(stamp) and (self.last is None or stamp > self.last):
            self.last = stamp

    def expired(self, now: float) -> bool:
        """Whether the newest stamp (or ``start``) is more than ``timeout_s`` before ``now`` s, or
        nothing was ever fed and no ``start`` given.
        """
        return self.last is None or not (float(now) - self.last <= self.timeout_s)


class Deadline:
    """A push's time budget: ``passed(now)`` once more than ``seconds`` have gone since ``start``
    (same clock; ``push_deadline`` gives the seconds of a plan)."""

    def __init__(self, seconds: float, start: float):
        if not (math.isfinite(seconds) and seconds >= 0):
            raise ValueError(f"Deadline seconds must be finite and >= 0 ({seconds})")
        if not math.isfinite(start):
            raise ValueError(f"Deadline start {start} is not finite")
        self.seconds, self.start = float(seconds), float(start)

    def remaining(self, now: float) -> float:
        """Seconds left at ``now`` (same clock as ``start``); negative once the deadline has passed."""
        return self.start + self.seconds - float(now)

    def passed(self, now: float) -> bool:
        """Whether more than ``seconds`` have gone since ``start`` at ``now`` (or ``now`` is NaN)."""
        return not self.remaining(now) >= 0.0
