"""``RosConfig``: the ``[ros]`` table of the live system's config file (names, types, rates, timeouts).

    ros = RosConfig.from_toml("live.toml")            # or RosConfig.from_table(load_config(path)["ros"])
    ros = RosConfig(port=9091, compression="none")    # or by keyword
    ros = RosConfig.from_profile("ur_robot_driver", overrides={"port": 9091})   # a driver profile

A *profile* is a TOML file with a ``[ros]`` table that makes the names, types and joints those of a
vendor's ROS driver: ``hw/ros/profiles/<name>.toml`` by name (``PROFILES``), or any path. A config
file's own ``[ros]`` keys override the profile's (``RosConfig.from_profile(name, overrides=table)``).

Every ``[ros]`` key is a field of ``RosConfig`` with the same name; an unknown key, or a value of
the wrong type, is a ``ValueError`` that names it. The file itself (its three tables) is read by
``hw.config.load_config``.

    [ros]
    port = 9090
    joint_names = ["j1", "j2", "j3", "j4", "j5", "j6", "j7"]
    state_rate = 50.0
    compression = "cbor"
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hw.config import load_config

__all__ = ["PROFILE_DIR", "PROFILES", "RosConfig", "profile_path", "profile_table"]

PROFILE_DIR = Path(__file__).parent / "profiles"
PROFILES = ("ur_robot_driver", "franka_ros")  # the profiles shipped in PROFILE_DIR

_COMPRESSIONS = ("auto", "cbor", "none")
_INTERFACES = ("topic", "action")
_CAMERA_POSES = ("kinematics", "tf")
# Tuple fields and the type of their items.
_TUPLES = {"joint_names": str, "protective_stop_ok": int, "camera_transform": float, "recover_then": str}
# Names that may be empty ("": not used).
_OPTIONAL_NAMES = ("stop_service", "recover_service", "recover_action")
_CLOCKS = ("driver", "wall")
_TRANSPORTS = ("default", "twisted", "asyncio")


@dataclass(frozen=True)
class RosConfig:
    """Names, types, rates and timeouts of the ROS side (``hw.ros.server`` serves them,
    ``hw.ros.client`` uses them).

    Times are seconds, rates are Hz. Types are rosbridge type strings (ROS 1 spelling, which
    rosbridge for ROS 2 also accepts).
    """

    # Where the client connects (``hw.ros.client.RosDriver``); ``hw.ros.server.serve`` takes its own.
    host: str = "127.0.0.1"
    port: int = 9090

    # Topics and their message types.
    joint_states_topic: str = "/joint_states"
    joint_states_type: str = "sensor_msgs/JointState"
    wrench_topic: str = "/ft_sensor/wrench"
    wrench_type: str = "geometry_msgs/WrenchStamped"
    cloud_topic: str = "/camera/depth/points"
    cloud_type: str = "sensor_msgs/PointCloud2"
    trajectory_topic: str = "/arm_controller/joint_trajectory"
    trajectory_type: str = "trajectory_msgs/JointTrajectory"
    protective_stop_topic: str = "/robot/protective_stop"
    protective_stop_type: str = "std_msgs/Bool"
    # How the protective stop is read from that message: the field (dotted path, e.g. "mode" of
    # ur_dashboard_msgs/SafetyMode, "robot_mode" of franka_msgs/FrankaState) and, if non-empty, the
    # integer values that mean "not stopped" (anything else is a stop); empty: the field is a bool,
    # true = stopped (std_msgs/Bool "data").
    protective_stop_field: str = "data"
    protective_stop_ok: tuple[int, ...] = ()
    protective_stop_code: int = 3  # what the bridge writes for a stop when protective_stop_ok is set

    # Trajectories: "topic" publishes trajectory_msgs/JointTrajectory on trajectory_topic (no answer
    # from a plain rosbridge); "action" sends control_msgs/FollowJointTrajectory goals to
    # trajectory_action (ROS 1: the actionlib topics <action>/goal, /cancel, /status, /feedback,
    # /result; ROS 2: rosbridge's send_action_goal / cancel_action_goal), waits on the result and
    # cancels the goal on stop().
    trajectory_interface: str = "topic"
    trajectory_action: str = "/arm_controller/follow_joint_trajectory"
    trajectory_action_type: str = "control_msgs/FollowJointTrajectory"  # ROS 1 topics add Action*
    goal_time_tolerance: float = 0.5  # s past the last point the controller allows to arrive
    path_tolerance: float = 0.0  # rad, every joint, sent with each goal; 0: the controller's own
    goal_tolerance: float = 0.0  # rad, every joint, sent with each goal; 0: the controller's own

    # Services (std_srvs/Trigger). stop_service "" (e.g. ur_robot_driver, franka_ros): stop() is the
    # cancel of the goal (action) or an empty JointTrajectory (topic), the controllers' own halt.
    stop_service: str = "/robot/stop"
    recover_service: str = "/robot/recover"
    service_type: str = "std_srvs/Trigger"
    recover_then: tuple[str, ...] = ()  # Trigger services called in order after a recovery (UR: play)
    # Recovery by an action instead of recover_service (franka_ros: /franka_control/error_recovery,
    # franka_msgs/ErrorRecovery, an empty goal); "" : recover_service.
    recover_action: str = ""
    recover_action_type: str = "franka_msgs/ErrorRecovery"
    recover_timeout: float = 5.0  # s for the recovery (services and action) to answer

    # The camera's pose of each cloud: "kinematics" (the arm's forward kinematics at the joints,
    # hw.executor) or "tf": the chain base_frame -> camera_frame composed from tf_topic and
    # tf_static_topic (tf2_msgs/TFMessage), each moving link the sample nearest the cloud's stamp
    # within tf_tolerance s; camera_transform (x, y, z m, qx, qy, qz, qw: base -> camera) if the
    # chain is not there; neither: an error that says which link is missing.
    camera_pose: str = "kinematics"
    tf_topic: str = "/tf"
    tf_static_topic: str = "/tf_static"
    tf_type: str = "tf2_msgs/TFMessage"
    tf_tolerance: float = 0.2
    camera_transform: tuple[float, ...] = ()

    # The arm and its frames.
    joint_names: tuple[str, ...] = ("joint1", "joint2", "joint3", "joint4", "joint5", "joint6", "joint7")
    base_frame: str = "base_link"
    camera_frame: str = "camera_link"  # the frame the cloud's points are in (a camera's optical frame)
    wrench_frame: str = "ft_sensor_link"  # frame_id of /ft_sensor/wrench

    # Client timeouts.
    connect_timeout: float = 5.0  # websocket up and a first joint state
    service_timeout: float = 2.0  # /robot/stop, /robot/recover round trip
    cloud_timeout: float = 5.0  # RosDriver.cloud(after) waits at most this long
    stale_after: float = 0.5  # RosDriver.connected needs a joint state younger than this
    cloud_idle: float = 2.0  # RosDriver drops its camera subscription this long after the last cloud() call
    reconnect_initial_delay: float = 0.5  # first retry after a dropped link
    reconnect_max_delay: float = 2.0  # retries back off up to this
    compression: str = "auto"  # subscriptions: "cbor", "none", or "auto" (cbor when cbor2 imports)
    transport: str = "default"  # roslibpy transport: "default" (roslibpy's choice), "twisted", "asyncio"

    # Bridge (server) side.
    state_rate: float = 50.0  # /joint_states, /ft_sensor/wrench, /robot/protective_stop; 50 Hz fits 2 cores
    cloud_rate: float = 5.0  # at most this many camera frames a second, each new frame once
    ros_version: int = 1  # header stamps the bridge writes: 1 -> secs/nsecs (+ seq), 2 -> sec/nanosec
    stamp_clock: str = (
        "wall"  # "wall": time.time() of the reading less its age; "driver": driver.now() seconds
    )
    # Largest client message the bridge reads (a larger one gets an error status): 4 MiB of JSON parse
    # in about 0.2 s, well inside the keepalive (command_watchdog / 2); a 25,000-point trajectory.
    max_message_bytes: int = 4 * 1024 * 1024
    command_watchdog: float = 2.0  # s: the commanding client silent (no pong) this long -> arm stopped
    # The commander's application-level heartbeat (RosDriver.heartbeat, sent by hw.executor.Executor's
    # watch loop from the planner's own thread): once a client has sent one, the bridge stops the arm
    # when that client commands a motion and its last heartbeat (or trajectory) is command_watchdog
    # old. "": none.
    heartbeat_topic: str = "/miil/heartbeat"
    heartbeat_type: str = "std_msgs/UInt64"
    action_status_rate: float = 5.0  # Hz: <action>/status (ROS 1) and goal feedback, as actionlib's default
    tf_rate: float = 20.0  # Hz: tf_topic while subscribed; tf_static_topic once per subscription
    default_goal_tolerance: float = 0.02  # rad: the bridge's goal tolerance when a goal sends none

    def __post_init__(self):
        for name in ("connect_timeout", "service_timeout", "cloud_timeout", "stale_after", "cloud_idle"):
            _positive(name, getattr(self, name))
        for name in ("reconnect_initial_delay", "reconnect_max_delay", "state_rate", "cloud_rate"):
            _positive(name, getattr(self, name))
        for name in ("command_watchdog", "action_status_rate", "tf_rate", "tf_tolerance"):
            _positive(name, getattr(self, name))
        for name in ("recover_timeout", "goal_time_tolerance", "default_goal_tolerance"):
            _positive(name, getattr(self, name))
        for name in ("path_tolerance", "goal_tolerance"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"ros.{name} must be >= 0 (0: the controller's own), got {v!r}")
        if self.reconnect_max_delay < self.reconnect_initial_delay:
            raise ValueError("ros.reconnect_max_delay must be >= ros.reconnect_initial_delay")
        if not 0 <= self.port <= 65535:
            raise ValueError(f"ros.port must be in 0..65535, got {self.port}")
        if self.max_message_bytes <= 0:
            raise ValueError("ros.max_message_bytes must be positive")
        if not self.joint_names or len(set(self.joint_names)) != len(self.joint_names):
            raise ValueError(f"ros.joint_names must be non-empty and distinct, got {self.joint_names}")
        _one_of("compression", self.compression, _COMPRESSIONS)
        _one_of("stamp_clock", self.stamp_clock, _CLOCKS)
        _one_of("transport", self.transport, _TRANSPORTS)
        _one_of("ros_version", self.ros_version, (1, 2))
        _one_of("trajectory_interface", self.trajectory_interface, _INTERFACES)
        _one_of("camera_pose", self.camera_pose, _CAMERA_POSES)
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name in _OPTIONAL_NAMES and v == "":
                continue
            if f.name.endswith(("_topic", "_service", "_action")) and not str(v).startswith("/"):
                raise ValueError(f"ros.{f.name} must be an absolute name (start with '/'), got {v!r}")
        for name in self.recover_then:
            if not name.startswith("/"):
                raise ValueError(f"ros.recover_then: {name!r} must be an absolute service name")
        if not self.recover_service and not self.recover_action:
            raise ValueError("ros: recover_service or recover_action must be set (how a stop is cleared)")
        if not self.protective_stop_field or any(not p for p in self.protective_stop_field.split(".")):
            raise ValueError(f"ros.protective_stop_field must be a dotted field name, got "
                             f"{self.protective_stop_field!r}")  # fmt: skip
        if self.camera_transform:
            t = self.camera_transform
            if len(t) != 7 or not all(math.isfinite(x) for x in t):
                raise ValueError(
                    f"ros.camera_transform must be 7 finite numbers (x, y, z, qx, qy, qz, qw), got {list(t)}"
                )
            if not 0.5 < math.sqrt(sum(x * x for x in t[3:])) < 2.0:
                raise ValueError(
                    f"ros.camera_transform: the quaternion {list(t[3:])} is not near unit length"
                )
        if not self.base_frame or not self.camera_frame:
            raise ValueError("ros.base_frame and ros.camera_frame must be set")

    @classmethod
    def from_table(cls, table: dict[str, Any]) -> RosConfig:
        """A config from a ``[ros]`` table: the defaults, overridden by its keys."""
        if not isinstance(table, dict):
            raise ValueError(f"[ros] must be a table, got {type(table).__name__}")
        fields = {f.name: f for f in dataclasses.fields(cls)}
        unknown = sorted(set(table) - set(fields))
        if unknown:
            raise ValueError(
                f"unknown key(s) in [ros]: {', '.join(unknown)}; known keys: {', '.join(sorted(fields))}"
            )
        values = {}
        for key, value in table.items():
            values[key] = _coerce(key, value, tuple if key in _TUPLES else type(getattr(cls, key)))
        return cls(**values)

    @classmethod
    def from_profile(cls, profile: str | Path, overrides: dict[str, Any] | None = None) -> RosConfig:
        """A driver profile (a name of ``PROFILES`` or a TOML path) with ``overrides`` (a ``[ros]``
        table) on top. Raises ``ValueError`` for an unknown profile or a bad key of either."""
        table = profile_table(profile)
        return cls.from_table({**table, **(overrides or {})})

    @classmethod
    def from_toml(cls, path: str | Path) -> RosConfig:
        """The ``[ros]`` table of a TOML file (the defaults if the file has none)."""
        return cls.from_table(load_config(path)["ros"])


def profile_path(profile: str | Path) -> Path:
    """The file of ``profile``: a shipped name (``PROFILES``) or a path to a TOML file.

    Raises:
      ValueError: neither a shipped profile nor an existing file.
    """
    p = Path(profile)
    if str(profile) in PROFILES:
        return PROFILE_DIR / f"{profile}.toml"
    if p.suffix == ".toml" and p.is_file():
        return p
    raise ValueError(
        f"unknown ROS driver profile {str(profile)!r}: one of {', '.join(PROFILES)}, or a .toml file"
    )


def profile_table(profile: str | Path) -> dict[str, Any]:
    """The ``[ros]`` table of a profile (``profile_path``); a profile holds only a ``[ros]`` table."""
    path = profile_path(profile)
    tables = load_config(path)
    extra = [k for k in ("safety", "live") if tables[k]]
    if extra:
        raise ValueError(f"{path}: a driver profile holds only [ros], not [{'], ['.join(extra)}]")
    return tables["ros"]


def _coerce(key: str, value: Any, kind: type) -> Any:
    """``value`` as ``kind``, the type of the field's default; a clear error if it cannot be."""
    bad = ValueError(f"ros.{key} must be {kind.__name__}, got {value!r} ({type(value).__name__})")
    if kind is tuple:
        item = _TUPLES[key]
        ok = isinstance(value, list | tuple) and all(
            isinstance(v, item) and not isinstance(v, bool) or (item is float and isinstance(v, int)
                                                                and not isinstance(v, bool))
            for v in value
        )  # fmt: skip
        if not ok:
            raise ValueError(f"ros.{key} must be a list of {item.__name__}s, got {value!r}")
        return tuple(item(v) for v in value)
    if isinstance(value, bool) and kind is not bool:
        raise bad
    if kind is float:
        if not isinstance(value, int | float):
            raise bad
        return float(value)
    if not isinstance(value, kind):
        raise bad
    return value


def _positive(name: str, value: float) -> None:
    if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
        raise ValueError(f"ros.{name} must be a positive number, got {value!r}")


def _one_of(name: str, value: Any, allowed: tuple) -> None:
    if value not in allowed:
        raise ValueError(f"ros.{name} must be one of {allowed}, got {value!r}")
