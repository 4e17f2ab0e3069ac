"""The rosbridge v2 wire codec: frames as JSON text or CBOR binary, and ``JointTrajectory`` to arrays.

    text = encode_json({"op": "publish", "topic": "/t", "msg": {...}})   # bytes as base64, NaN allowed
    data = encode_cbor(message)            # 1-D numeric arrays as RFC 8746 typed arrays (little endian)
    message = decode_cbor(data)            # typed arrays back as lists, ``uint8[]`` as bytes
    joints, times = parse_trajectory(msg, joint_names)   # (T, J), (T,); ProtocolError if it does not fit

Both ends use it: the bridge server (``hw.ros.protocol``, ``hw.ros.server``) encodes what it
publishes and decodes what clients send, and the roslibpy client (``hw.ros.client``) decodes the
CBOR frames that roslibpy itself drops. ``sensor_msgs/PointCloud2`` has its own module,
``hw.ros.pointcloud2``, which also holds the header and stamp helpers.

CBOR needs ``cbor2``, which arrives with roslibpy (autobahn depends on it); ``HAS_CBOR`` says whether
it imports, and without it ``encode_cbor`` and ``decode_cbor`` raise ``RuntimeError``.
"""

from __future__ import annotations

import base64
import json
import math
from typing import Any

import numpy as np

from hw.ros import pointcloud2

try:  # CBOR arrives with roslibpy (autobahn depends on cbor2); the bridge works without it
    import cbor2
except ImportError:  # pragma: no cover - exercised only without cbor2
    cbor2 = None

__all__ = [
    "ERROR_CODES",
    "GOAL_STATUS_ROS1",
    "GOAL_STATUS_ROS2",
    "HAS_CBOR",
    "ROS1_AS_ROS2",
    "ROS2_AS_ROS1",
    "TERMINAL_STATES",
    "JointNamesError",
    "ProtocolError",
    "decode_cbor",
    "encode_cbor",
    "encode_json",
    "error_name",
    "goal_message",
    "parse_goal",
    "parse_trajectory",
    "trajectory_message",
]

# control_msgs/FollowJointTrajectoryResult.error_code
ERROR_CODES = {
    0: "SUCCESSFUL",
    -1: "INVALID_GOAL",
    -2: "INVALID_JOINTS",
    -3: "OLD_HEADER_TIMESTAMP",
    -4: "PATH_TOLERANCE_VIOLATED",
    -5: "GOAL_TOLERANCE_VIOLATED",
}
# actionlib_msgs/GoalStatus (ROS 1) and action_msgs/GoalStatus (ROS 2) codes, by name.
GOAL_STATUS_ROS1 = {
    "PENDING": 0, "ACTIVE": 1, "PREEMPTED": 2, "SUCCEEDED": 3, "ABORTED": 4, "REJECTED": 5,
    "PREEMPTING": 6, "RECALLING": 7, "RECALLED": 8, "LOST": 9,
}  # fmt: skip
GOAL_STATUS_ROS2 = {"UNKNOWN": 0, "ACCEPTED": 1, "EXECUTING": 2, "CANCELING": 3, "SUCCEEDED": 4,
                    "CANCELED": 5, "ABORTED": 6}  # fmt: skip
# Goal states are named as in ROS 1 on both ends; a ROS 2 status is written and read through these.
ROS1_AS_ROS2 = {
    "PENDING": "ACCEPTED", "ACTIVE": "EXECUTING", "PREEMPTING": "CANCELING", "PREEMPTED": "CANCELED",
    "SUCCEEDED": "SUCCEEDED", "ABORTED": "ABORTED", "REJECTED": "ABORTED", "RECALLED": "CANCELED",
    "RECALLING": "CANCELING", "LOST": "UNKNOWN",
}  # fmt: skip
ROS2_AS_ROS1 = {"UNKNOWN": "PENDING", "ACCEPTED": "PENDING", "EXECUTING": "ACTIVE", "CANCELING": "PREEMPTING",
                "SUCCEEDED": "SUCCEEDED", "CANCELED": "PREEMPTED", "ABORTED": "ABORTED"}  # fmt: skip
TERMINAL_STATES = frozenset(("PREEMPTED", "SUCCEEDED", "ABORTED", "REJECTED", "RECALLED", "LOST"))


def error_name(code: int) -> str:
    """``PATH_TOLERANCE_VIOLATED (-4)`` for a FollowJointTrajectory error code (any int)."""
    return f"{ERROR_CODES.get(code, 'UNKNOWN_ERROR')} ({code})"


HAS_CBOR = cbor2 is not None  # cbor2 imports: CBOR frames can be written and read


def _json_default(o: Any) -> Any:
    if isinstance(o, bytes | bytearray | memoryview):  # uint8[]: base64, as rosbridge does
        return base64.b64encode(o).decode("ascii")
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(f"cannot encode {type(o).__name__} as JSON")


def encode_json(message: dict) -> str:
    """A protocol message as rosbridge JSON text (bytes as base64, arrays as lists, NaN allowed).

    Raises:
      TypeError: a value JSON cannot hold (other than bytes, NumPy arrays and scalars).
    """
    return json.dumps(message, default=_json_default, separators=(",", ":"))


# RFC 8746 typed-array tags, the ones rosbridge's CBOR uses (little endian) and their big-endian twins
_TAG_DTYPES = {
    64: "u1", 65: ">u2", 66: ">u4", 67: ">u8", 68: "u1", 69: "<u2", 70: "<u4", 71: "<u8",
    72: "i1", 73: ">i2", 74: ">i4", 75: ">i8", 77: "<i2", 78: "<i4", 79: "<i8",
    80: ">f2", 81: ">f4", 82: ">f8", 84: "<f2", 85: "<f4", 86: "<f8",
}  # fmt: skip
_DTYPE_TAGS = {
    "<f8": 86,
    "<f4": 85,
    "<i4": 78,
    "<i8": 79,
    "<i2": 77,
    "|i1": 72,
    "<u4": 70,
    "<u8": 71,
    "<u2": 69,
}


def _cbor_default(encoder, o: Any) -> None:
    if isinstance(o, np.ndarray):
        if o.dtype == np.uint8:
            encoder.encode(o.tobytes())
            return
        little = o.dtype.newbyteorder("<") if o.dtype.kind in "fiu" else o.dtype
        tag = _DTYPE_TAGS.get(little.str)
        if tag is None or o.ndim != 1:
            encoder.encode(o.tolist())
        else:
            encoder.encode(cbor2.CBORTag(tag, np.ascontiguousarray(o, dtype=little).tobytes()))
        return
    if isinstance(o, np.generic):
        encoder.encode(o.item())
        return
    if isinstance(o, memoryview | bytearray):
        encoder.encode(bytes(o))
        return
    raise TypeError(f"cannot encode {type(o).__name__} as CBOR")


def encode_cbor(message: dict) -> bytes:
    """A protocol message as one rosbridge CBOR frame: 1-D numeric arrays as RFC 8746 typed-array
    tags (little endian), ``uint8`` arrays as byte strings, other arrays as lists.

    Raises:
      RuntimeError: without ``cbor2`` (``HAS_CBOR`` false).
      TypeError: a value CBOR cannot hold.
    """
    if cbor2 is None:
        raise RuntimeError("CBOR needs the cbor2 package")
    return cbor2.dumps(message, default=_cbor_default)


def _tag_hook(*args):
    # cbor2 >= 6 calls tag_hook(tag, immutable); cbor2 5 calls tag_hook(decoder, tag)
    tag = next(a for a in args if isinstance(a, cbor2.CBORTag))
    kind = _TAG_DTYPES.get(tag.tag)
    if kind is None or not isinstance(tag.value, bytes):
        return tag
    if kind == "u1":
        return tag.value  # uint8[] stays bytes, as in rosbridge's CBOR
    return np.frombuffer(tag.value, kind).tolist()


def decode_cbor(data: bytes) -> Any:
    """A rosbridge CBOR frame as plain Python (typed arrays as lists, ``uint8[]`` as bytes).

    Raises:
      RuntimeError: without ``cbor2`` (``HAS_CBOR`` false).
      cbor2.CBORDecodeError: ``data`` is not CBOR.
    """
    if cbor2 is None:
        raise RuntimeError("CBOR needs the cbor2 package")
    return cbor2.loads(data, tag_hook=_tag_hook)


class ProtocolError(ValueError):
    """A message that is malformed or does not fit the protocol or its topic's type.

    The bridge answers it with an error ``status`` carrying the message's ``id`` and goes on.
    """


class JointNamesError(ProtocolError):
    """A trajectory of other joints than the arm's (a goal's ``INVALID_JOINTS``)."""


def _seconds(d: Any, what: str) -> float:
    """A stamp or duration dict as seconds; ``ProtocolError`` naming ``what`` if it is not one."""
    try:
        return pointcloud2.stamp_to_seconds(d)
    except ValueError as e:
        raise ProtocolError(f"{what}: {e}") from None


def parse_trajectory(msg: Any, joint_names: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray]:
    """A ``trajectory_msgs/JointTrajectory`` dict -> ``(joints (T, J), times (T,))`` (``joint_names`` order).

    Args:
      msg: the message as decoded from JSON or CBOR; ``time_from_start`` in ROS 1
        (``secs``/``nsecs``) or ROS 2 (``sec``/``nanosec``) spelling; ``header`` is not read.
      joint_names: the arm's joints, in the order of the columns returned.

    Returns:
      ``joints`` (T, J) float64 rad, columns in ``joint_names`` order, and ``times`` (T,) float64
      s from the start of the motion.

    Raises:
      ProtocolError (a ``ValueError``): it does not fit: other joints, an empty or ragged
      ``points``, a non-number or non-finite position, or ``time_from_start`` missing, negative
      or decreasing.
    """
    if not isinstance(msg, dict):
        raise ProtocolError("JointTrajectory must be an object")
    names = msg.get("joint_names")
    if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
        raise ProtocolError("JointTrajectory.joint_names must be a list of strings")
    if sorted(names) != sorted(joint_names):
        raise JointNamesError(
            f"JointTrajectory.joint_names must be {list(joint_names)} (any order), got {names}"
        )
    order = [names.index(n) for n in joint_names]
    points = msg.get("points")
    if not isinstance(points, list) or not points:
        raise ProtocolError("JointTrajectory.points must be a non-empty list")
    rows, times = [], []
    for i, p in enumerate(points):
        if not isinstance(p, dict):
            raise ProtocolError(f"JointTrajectory.points[{i}] must be an object")
        pos = p.get("positions")
        if not isinstance(pos, list) or len(pos) != len(names):
            raise ProtocolError(
                f"JointTrajectory.points[{i}].positions must be a list of {len(names)} numbers"
            )
        if not all(isinstance(x, int | float) and not isinstance(x, bool) for x in pos):
            raise ProtocolError(f"JointTrajectory.points[{i}].positions must be numbers")
        rows.append(pos)
        times.append(_seconds(p.get("time_from_start"), f"JointTrajectory.points[{i}].time_from_start"))
    joints = np.asarray(rows, np.float64)[:, order]
    t = np.asarray(times, np.float64)
    if not np.all(np.isfinite(joints)) or not np.all(np.isfinite(t)):
        raise ProtocolError("JointTrajectory has non-finite positions or times")
    if t[0] < 0 or np.any(np.diff(t) < 0):
        raise ProtocolError("JointTrajectory.time_from_start must be >= 0 and non-decreasing")
    return joints, t


def trajectory_message(joints: np.ndarray, times: np.ndarray, joint_names, ros_version: int = 1) -> dict:
    """A ``trajectory_msgs/JointTrajectory`` dict of ``joints`` (T, J) rad at ``times`` (T,) s from
    the start, header stamp 0 (the motion starts when it arrives)."""
    points = [
        {
            "positions": [float(x) for x in row],
            "velocities": [],
            "accelerations": [],
            "effort": [],
            "time_from_start": pointcloud2.stamp_from_seconds(float(ti), ros_version),
        }
        for row, ti in zip(np.asarray(joints, float), np.asarray(times, float), strict=True)
    ]
    return {
        "header": pointcloud2.make_header("", 0.0, ros_version),
        "joint_names": list(joint_names),
        "points": points,
    }


def goal_message(joints, times, joint_names, ros_version: int = 1, *, path_tolerance: float = 0.0,
                 goal_tolerance: float = 0.0, goal_time_tolerance: float = 0.0) -> dict:  # fmt: skip
    """A ``control_msgs/FollowJointTrajectory`` goal dict: the trajectory and, for tolerances > 0,
    a ``JointTolerance`` of that position tolerance (rad) per joint (none: the controller's own)."""

    def tolerances(value):
        if value <= 0:
            return []
        return [
            {"name": n, "position": float(value), "velocity": 0.0, "acceleration": 0.0} for n in joint_names
        ]

    return {
        "trajectory": trajectory_message(joints, times, joint_names, ros_version),
        "path_tolerance": tolerances(path_tolerance),
        "goal_tolerance": tolerances(goal_tolerance),
        "goal_time_tolerance": pointcloud2.stamp_from_seconds(float(goal_time_tolerance), ros_version),
    }


def parse_goal(goal: Any, joint_names: tuple[str, ...]):
    """A FollowJointTrajectory goal dict -> ``(joints (T, J), times (T,), path (J,), goal (J,),
    goal_time s)``: the trajectory by ``parse_trajectory``, the position tolerances per joint in
    ``joint_names`` order (0 where none is given) and ``goal_time_tolerance`` (0 if absent).

    Raises:
      JointNamesError: the trajectory (or a tolerance) names other joints (``INVALID_JOINTS``).
      ProtocolError: anything else that does not fit (``INVALID_GOAL``).
    """
    if not isinstance(goal, dict):
        raise ProtocolError("FollowJointTrajectory goal must be an object")
    joints, times = parse_trajectory(goal.get("trajectory"), joint_names)

    def tolerances(key):
        out = np.zeros(len(joint_names))
        items = goal.get(key) or []
        if not isinstance(items, list):
            raise ProtocolError(f"goal.{key} must be a list of JointTolerance")
        for item in items:
            if not isinstance(item, dict) or not isinstance(item.get("name"), str):
                raise ProtocolError(f"goal.{key} items must be JointTolerance objects with a name")
            if item["name"] not in joint_names:
                raise JointNamesError(
                    f"goal.{key} names joint {item['name']!r}, not one of {list(joint_names)}"
                )
            v = item.get("position", 0.0)
            if not isinstance(v, int | float) or isinstance(v, bool) or not math.isfinite(v):
                raise ProtocolError(f"goal.{key}[{item['name']}].position must be a finite number")
            out[joint_names.index(item["name"])] = max(0.0, float(v))  # <= 0: none, as in control_msgs
        return out

    gtt = goal.get("goal_time_tolerance")
    goal_time = 0.0 if gtt is None else _seconds(gtt, "goal.goal_time_tolerance")
    return joints, times, tolerances("path_tolerance"), tolerances("goal_tolerance"), max(0.0, goal_time)
