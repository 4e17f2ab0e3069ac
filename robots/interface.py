"""The one interface between the planner and an arm: ``Robot``, its messages and its errors.

Nothing here is traced: arrays are NumPy, times are seconds of ``time.monotonic()`` unless a
field says otherwise, lengths are metres and frames are the robot base frame. The shapes follow
LeRobot's ``Robot`` (connect, observe, act, disconnect), ur_rtde (explicit stop and protective
stop) and frankapy (a report per motion).

    with SimRobot(seed=0) as robot:            # connect(); stop() on any exception; close()
        cloud = robot.observe(views)           # PointCloud in the base frame
        report = robot.execute(push)           # PushReport: done, force_stop, rejected, ...
        robot.stop()                           # always allowed, idempotent
        robot.recover()                        # explicit, never automatic
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

__all__ = [
    "CameraPoseSource",
    "CommandTimeout",
    "Driver",
    "GroundTruth",
    "Heartbeat",
    "LinkStatus",
    "NamedJoints",
    "NotConnected",
    "Plan",
    "PointCloud",
    "PushCommand",
    "PushReport",
    "PushStatus",
    "Reconnecting",
    "Robot",
    "RobotError",
    "RobotState",
    "SafetyViolation",
    "StaleData",
    "TrajectoryRefusal",
    "WorldSnapshot",
]


class RobotError(RuntimeError):
    """Anything that went wrong between the planner and the arm."""


class NotConnected(RobotError):
    """The robot is not connected (or the link dropped and has not come back)."""


class CommandTimeout(RobotError):
    """The robot did not answer a command in time."""


class SafetyViolation(RobotError):
    """A command was refused by the safety envelope, or the arm is in a protective stop."""


class StaleData(RobotError):
    """A reading (joint state, wrench, cloud) is older than allowed."""


class PushStatus(enum.StrEnum):
    """How a push ended."""

    DONE = "done"  # the whole push was executed
    FORCE_STOP = "force_stop"  # the filtered force exceeded the limit; the arm retracted
    REJECTED = "rejected"  # the safety envelope refused it before anything moved
    TIMEOUT = "timeout"  # the push ran past its deadline; the arm was stopped
    COMMS_LOST = "comms_lost"  # the link (or the state stream) dropped mid-push; the arm was told to stop
    PROTECTIVE_STOP = "protective_stop"  # the arm stopped itself; only recover() clears it


@dataclass(frozen=True)
class PushCommand:
    """A straight push, base frame: the planner's ``perception.Push`` of one segment."""

    contact: np.ndarray  # (3,) where the rod meets the segment
    direction: np.ndarray  # (3,) unit push direction (its horizontal part is used)
    length: float = 0.06  # travel past the contact
    approach: float = 0.05  # free travel before the contact
    speed: float = 0.05  # rod speed along the push, m/s


@dataclass(frozen=True)
class PushReport:
    """What happened to one push."""

    status: PushStatus
    reason: str = ""  # why it was rejected or stopped, in words
    peak_force: float = 0.0  # N, the filtered force magnitude's maximum
    duration: float = 0.0  # s from the first command to the end
    trajectory: np.ndarray = field(default_factory=lambda: np.zeros((0, 7)))  # (T, J) joints executed
    times: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (T,) s since the start
    forces: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (T,) N, filtered magnitude

    @property
    def moved_arm(self) -> bool:
        """The arm executed some of the push (a rejected push never moves it)."""
        return self.trajectory.shape[0] > 0


@dataclass(frozen=True)
class PointCloud:
    """One observation of ``V`` views, ``P`` points each, in the robot base frame."""

    points: np.ndarray  # (V, P, 3) base frame; rows with valid False are holes
    colors: np.ndarray  # (V, P, 3) sRGB in [0, 1]
    valid: np.ndarray  # (V, P) bool
    camera_poses: np.ndarray  # (V, 4, 4) camera-to-base transform of each view
    stamp: float  # s, when the last view was taken

    def in_camera_frames(self) -> np.ndarray:
        """(V, P, 3) the points in their own camera's frame, ``R^T (p - t)`` (NaN where invalid)."""
        rot, trans = self.camera_poses[:, :3, :3], self.camera_poses[:, :3, 3]
        local = np.einsum("vpj,vji->vpi", self.points - trans[:, None, :], rot)
        return np.where(self.valid[..., None], local, np.nan)


@dataclass(frozen=True)
class RobotState:
    """The arm now."""

    joints: np.ndarray  # (J,) rad
    wrench: np.ndarray  # (6,) force (N) and torque (N m) at the flange sensor
    ok: bool  # connected, fresh data, no protective stop
    stamp: float  # s of the reading
    protective_stop: bool = False


@dataclass(frozen=True)
class Plan:
    """A push as joint motion, before anything moves (``hw.arm_motion.Kinematics.plan_push``)."""

    joints: np.ndarray  # (T, J) rad: approach above the start, descend, push, retract
    times: np.ndarray  # (T,) s from the start, increasing
    tips: np.ndarray  # (T, 3) rod tip position of each waypoint (forward kinematics), base frame
    reached: bool  # inverse kinematics reached every waypoint within tolerance
    pushing: np.ndarray = field(
        default_factory=lambda: np.zeros(0, bool)
    )  # (T,) waypoint is in contact phase
    tare_at: float = 0.0  # s: from here on the force is watched, relative to its reading here


@runtime_checkable
class Driver(Protocol):
    """What an arm's controller offers: the simulator (``sims.physics.driver``) or ROS (``hw.ros.client``).

    ``Executor`` (``hw.executor``) turns a driver into a ``Robot``: it checks, plans, sends and
    watches. Times are the driver's clock (``now()``): wall time for a real arm, simulated time for
    the simulator. What only some drivers can do is not here but in the small protocols below it
    (``Heartbeat``, ``LinkStatus``, ``TrajectoryRefusal``, ``CameraPoseSource``, ``NamedJoints``,
    ``Reconnecting``, ``WorldSnapshot``, ``GroundTruth``): a driver declares one by subclassing it,
    a caller asks with ``isinstance(driver, Ability)``, never with ``hasattr``.
    """

    def connect(self) -> None:
        """Opens the link to the controller (the simulator started, the websocket connected)."""
        ...

    def close(self) -> None:
        """Closes the link; idempotent."""
        ...

    def now(self) -> float:
        """The driver's clock, s (wall time for a real arm, simulated time for the simulator)."""
        ...

    def joint_state(self) -> tuple[np.ndarray, float]:
        """Latest ``(joints (J,) rad, stamp)`` (J: the arm's joints, in its description's order)."""
        ...

    def wrench(self) -> tuple[np.ndarray, float]:
        """Latest ``(force and torque (6,), stamp)`` of the flange sensor."""
        ...

    def wrenches(self, after: float) -> tuple[np.ndarray, np.ndarray]:
        """Every reading stamped after ``after`` that the driver still holds, oldest first:
        ``(W (N, 6), stamps (N,))`` (the force filter needs all of them, not the latest)."""
        ...

    def protective_stop(self) -> bool:
        """Whether the controller is in a protective stop (cleared only by ``recover``)."""
        ...

    def send_trajectory(self, joints: np.ndarray, times: np.ndarray) -> None:
        """Starts following ``joints`` (T, J) at ``times`` (T,) s from now; returns at once."""
        ...

    def stop(self) -> None:
        """Holds the arm where it is (``/robot/stop``)."""
        ...

    def recover(self) -> None:
        """Clears a protective stop (``/robot/recover``)."""
        ...

    def cloud(self, after: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        """The first camera frame stamped after ``after``: ``(points (P, 3) camera frame,
        colors (P, 3), valid (P,), stamp)``; raises ``StaleData`` if none comes in time."""
        ...


@runtime_checkable
class Heartbeat(Protocol):
    """An optional ability of a ``Driver`` (``hw.ros.client.RosDriver`` has it): the commander's
    application-level heartbeat, sent from the planner's own thread (``hw.executor.Executor``'s
    watch loop), which the far end watches beside its transport's keepalive, so that a planner that
    hangs while its network thread still answers stops the arm (``miil bridge``: within
    ``command_watchdog``)."""

    def heartbeat(self) -> None:
        """Says "the planner is alive" (rate-limited by the driver; never raises)."""
        ...


@runtime_checkable
class LinkStatus(Protocol):
    """An optional ability of a ``Driver`` (``RosDriver``): it knows whether its link is up. The
    executor treats a driver without it (the simulator, in process) as always linked."""

    @property
    def connected(self) -> bool:
        """The link is up and the joint state fresh (``RosDriver``: the websocket is open and the
        last joint state younger than ``stale_after``)."""
        ...


@runtime_checkable
class TrajectoryRefusal(Protocol):
    """An optional ability of a ``Driver`` (``RosDriver``): the controller may refuse a trajectory
    after ``send_trajectory`` returned (over ROS: an action's status or a ``status`` reply), and the
    driver says so; the executor asks at every poll and ends the motion ``rejected``."""

    def trajectory_refused(self) -> str:
        """Why the controller refused (or aborted) the last trajectory, in words; ``""`` while it runs
        or once it succeeded."""
        ...


@runtime_checkable
class CameraPoseSource(Protocol):
    """An optional ability of a ``Driver`` (``RosDriver``, from /tf): where its camera was when a
    frame was taken. The executor uses it for every ``cloud``; without it (or where it returns
    ``None``) the pose comes from the arm's kinematics at the joints read."""

    def camera_pose(self, stamp: float | None = None) -> np.ndarray | None:
        """(4, 4) camera-to-base transform of a frame stamped ``stamp`` (the driver's clock; None: the
        newest), or ``None``: let the kinematics decide. Raises ``StaleData`` when it cannot know."""
        ...


@runtime_checkable
class NamedJoints(Protocol):
    """An optional ability of a ``Driver`` (``SimDriver``): the names of its joints, in the order of
    every joint array (``miil bridge`` publishes them unless ``[ros] joint_names`` names them)."""

    @property
    def joint_names(self) -> tuple[str, ...]:
        """The arm's joints, in the order of ``joint_state``'s and ``send_trajectory``'s arrays."""
        ...


@runtime_checkable
class Reconnecting(Protocol):
    """An optional ability of a ``Driver`` (``RosDriver``): it can rebuild its link from scratch
    (``miil live`` calls it while it waits for a dropped link to come back)."""

    def reconnect(self) -> None:
        """Closes the link and opens a new one; raises ``NotConnected`` if it does not come up."""
        ...


@runtime_checkable
class WorldSnapshot(Protocol):
    """An optional ability of a ``Driver`` (``SimDriver``): the whole world's state, exactly, as plain
    JSON values, and a way back to it (``miil live --resume`` continues in the world it left)."""

    def world_state(self) -> dict:
        """The world now (plain JSON values)."""
        ...

    def restore_world(self, saved: dict) -> None:
        """Sets the world back to ``saved`` (from ``world_state`` of a driver of the same scene);
        ``ValueError`` for another scene's state."""
        ...


@runtime_checkable
class GroundTruth(Protocol):
    """An optional ability of a ``Driver`` (``SimDriver``): the simulator's truth, which no real arm
    knows. ``miil live`` logs and scores it where the driver has it."""

    def object_positions(self) -> np.ndarray:
        """(objects, 3) where every object is now (its first part), base frame."""
        ...

    def segment_truth(self, obs, labels, cfg) -> tuple[np.ndarray, np.ndarray]:
        """The object under every segment of the latest look (``obs``: an ``episode.Observation``,
        ``labels`` (N,) its points' segments, ``cfg`` the ``episode.EpisodeConfig``): ``(g (K,) int,
        0 for the table; evaluated (K,) bool)``."""
        ...


@runtime_checkable
class Robot(Protocol):
    """An arm with a camera that the live planner can drive (``sim`` and ``ros`` backends)."""

    def connect(self) -> None:
        """Connects to the arm and checks that it is the arm described (its joints)."""
        ...

    def close(self) -> None:
        """Stops the arm if it was connected and closes the connection; idempotent."""
        ...

    def __enter__(self) -> Robot: ...

    def __exit__(self, *exc) -> None: ...

    def observe(self, views: np.ndarray) -> PointCloud:
        """Looks from each camera position of ``views`` (V, 3) at the table."""
        ...

    def check(self, push: PushCommand) -> str:
        """Why ``execute`` would refuse ``push`` now (``"rule: reason"``), or ``""``; moves nothing."""
        ...

    def execute(self, push: PushCommand) -> PushReport:
        """Checks ``push`` against the safety envelope, then executes it (or rejects it)."""
        ...

    def stop(self) -> None:
        """Stops the arm now. Always allowed, idempotent, never raises for a stopped arm."""
        ...

    def recover(self) -> None:
        """Clears a protective stop; never called automatically."""
        ...

    def state(self) -> RobotState:
        """The arm now: joints, wrench, whether all is well, and whether it is protectively stopped."""
        ...
