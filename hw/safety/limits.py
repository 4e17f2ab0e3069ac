"""The envelope's numbers: ``Limits``, the defaults of an arm, and the ``[safety]`` table.

An arm's joint ranges and speed limits are its description's (``robots.description.load``: the one
rule for which joints an MJCF has and what their ranges are), the ranges shrunk by
``JOINT_MARGIN`` at each end; every other number is the envelope's own default (docs/hw.md, "Safety
envelope"). NumPy and the standard library only.

    limits = default_limits()                      # the PA-10's (robots/assets/pa10.xml), or Limits()
    limits = default_limits(arm="ur5e")           # another arm's joint ranges and speeds
    limits = limits_from_toml(table, base=limits)  # a config file's [safety] table over it
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from robots import description

__all__ = ["JOINT_MARGIN", "Limits", "default_limits", "joint_ranges", "limits_from_toml", "override"]

# Joint ranges are the model's minus this much at each end (1 degree): IK clips to the model's
# exact range, so a plan that rests on a hard limit is refused rather than driven into the stop.
JOINT_MARGIN = math.radians(1.0)


def joint_ranges(mjcf_path: str | None = None) -> tuple[np.ndarray, np.ndarray]:
    """An arm's joint ranges ``(lower (J,), upper (J,))`` in rad, as its description reads them
    (``robots.description.load(mjcf_path)``: the hinges from body ``base`` to body ``tool``,
    degrees or radians per ``<compiler angle>``; default the PA-10's). Raises ``ValueError``
    naming the file, the joint and the attribute for a file that breaks the arms' rules."""
    arm = description.load(mjcf_path if mjcf_path is not None else "pa10")
    return np.array(arm.lower), np.array(arm.upper)


def _default_joint_lower() -> np.ndarray:
    return description.PA10.lower + JOINT_MARGIN


def _default_joint_upper() -> np.ndarray:
    return description.PA10.upper - JOINT_MARGIN


def _default_joint_speed() -> np.ndarray:
    return np.array(description.PA10.speed_limits)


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
    joint_lower: np.ndarray = field(default_factory=_default_joint_lower)  # the PA-10's + JOINT_MARGIN
    joint_upper: np.ndarray = field(default_factory=_default_joint_upper)  # the PA-10's - JOINT_MARGIN
    joint_speed: np.ndarray = field(default_factory=_default_joint_speed)  # rad/s, the PA-10's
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
    MJCF; ``mjcf_path`` is the same as a path given as ``arm``; default the PA-10): its joint ranges
    shrunk by ``joint_margin`` rad at each end and its speed limits (one entry per joint), both
    from ``robots.description.load``.
    """
    if not (math.isfinite(joint_margin) and joint_margin >= 0):
        raise ValueError(f"joint_margin must be finite and >= 0 ({joint_margin})")
    if arm is not None and mjcf_path is not None:
        raise ValueError("default_limits: pass arm= or mjcf_path, not both")
    described = description.load(next((a for a in (arm, mjcf_path) if a is not None), "pa10"))
    base = Limits(
        joint_lower=described.lower + joint_margin,
        joint_upper=described.upper - joint_margin,
        joint_speed=np.array(described.speed_limits),
    )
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
