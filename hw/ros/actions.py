"""The bridge's action servers: ``control_msgs/FollowJointTrajectory`` on the driver, and a recovery action.

Used by ``hw.ros.action_server`` (which serves the goals on the bridge's loop and arm thread, for
ROS 1 as actionlib over topics: ``<action>/goal`` and ``/cancel`` in, ``/status``, ``/feedback``
and ``/result`` out; for ROS 2 as rosbridge's ``send_action_goal`` and ``cancel_action_goal`` in,
``action_feedback`` and ``action_result`` out); this module holds the goal state machine and the
message bodies, the same for both versions (the spelling is ``hw.ros.dialect``'s).

FollowJointTrajectory, as a joint trajectory controller does it:

- a goal whose trajectory (or a tolerance) names other joints is rejected ``INVALID_JOINTS`` (-2);
  one that does not parse, or that the driver's ``send_trajectory`` refuses (its own limits), is
  rejected ``INVALID_GOAL`` (-1) with the reason in ``error_string``;
- an accepted goal preempts the active one and goes to the driver; while it runs, feedback
  (desired, actual, error) is published at ``action_status_rate``; a joint farther than its path
  tolerance from the trajectory (linear between waypoints) aborts it ``PATH_TOLERANCE_VIOLATED``
  (-4) and stops the arm;
- at the trajectory's end it succeeds once every joint is within its goal tolerance
  (``default_goal_tolerance`` where the goal gives none), or is aborted
  ``GOAL_TOLERANCE_VIOLATED`` (-5) once ``goal_time_tolerance`` (the goal's, else the config's) has
  passed, and the arm stopped;
- a cancel stops the arm and ends the goal preempted (ROS 1) / canceled (ROS 2), error code 0;
- a protective stop of the arm, or ``/robot/stop``, aborts the active goal (-4, saying which);
- ``Bridge.abort_goal`` (a test hook) aborts it with any code and text, as a controller that gives up.

The recovery action (``recover_action``, e.g. franka_ros's ``/franka_control/error_recovery``) runs
``driver.recover()`` for each goal: succeeded, or aborted with the driver's refusal as status text.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import numpy as np

from hw.ros.codec import TERMINAL_STATES, JointNamesError, error_name, parse_goal
from hw.ros.dialect import Dialect
from hw.ros.settings import RosConfig

__all__ = [
    "Goal",
    "check_progress",
    "end",
    "feedback_values",
    "goal_status_msg",
    "parse_trajectory_goal",
    "rejection_code",
    "result_values",
]

TERMINAL_KEEP_S = 5.0  # a finished goal stays in the ROS 1 status list this long (actionlib's default)


@dataclasses.dataclass
class Goal:
    """One goal of one client: its trajectory, tolerances and state (``status`` a ROS 1 name)."""

    action: str
    kind: str  # "trajectory" or "recover"
    goal_id: str  # ROS 1 goal_id.id, ROS 2 the send_action_goal id
    client: Any
    stamp: dict  # ROS 1 goal_id.stamp as received
    joints: np.ndarray | None = None
    times: np.ndarray | None = None
    path_tol: np.ndarray | None = None
    goal_tol: np.ndarray | None = None
    goal_time: float = 0.0
    start: float = 0.0  # driver clock at acceptance
    status: str = "PENDING"
    text: str = ""
    error_code: int = 0
    error_string: str = ""
    feedback: bool = True  # ROS 2: the client asked for feedback
    ended_at: float = 0.0  # time.monotonic() when it reached a terminal state
    last_feedback: float = -1.0

    @property
    def done(self) -> bool:
        """The goal reached a terminal state (preempted, succeeded, aborted, rejected, recalled, lost)."""
        return self.status in TERMINAL_STATES

    def desired(self, t: float) -> np.ndarray:
        """The trajectory's joints at ``t`` s since the start, linear between waypoints."""
        return np.array([np.interp(t, self.times, self.joints[:, j]) for j in range(self.joints.shape[1])])


def parse_trajectory_goal(goal: Goal, body: Any, config: RosConfig) -> None:
    """Fills ``goal`` from a FollowJointTrajectory goal body (``codec.parse_goal``).

    Raises:
      JointNamesError / ProtocolError: as ``parse_goal`` (``INVALID_JOINTS`` / ``INVALID_GOAL``).
    """
    joints, times, path_tol, goal_tol, goal_time = parse_goal(body, tuple(config.joint_names))
    goal.joints, goal.times = joints, times
    goal.path_tol = path_tol
    goal.goal_tol = np.where(goal_tol > 0, goal_tol, config.default_goal_tolerance)
    goal.goal_time = goal_time if goal_time > 0 else config.goal_time_tolerance


def rejection_code(e: Exception) -> int:
    """The error code of a goal refused with ``e``: -2 for other joints, else -1."""
    return -2 if isinstance(e, JointNamesError) else -1


def check_progress(goal: Goal, q: np.ndarray, now: float, stopped: bool) -> tuple[str, int, str] | None:
    """The verdict on a running trajectory goal at joints ``q`` and driver time ``now``: None (go on)
    or ``(status, error_code, error_string)``."""
    t = now - goal.start
    if stopped:
        return "ABORTED", -4, "the arm stopped itself (protective stop)"
    err = np.abs(q - goal.desired(t))
    over = np.flatnonzero((goal.path_tol > 0) & (err > goal.path_tol))
    end = float(goal.times[-1])
    if over.size and t <= end:
        j = int(over[0])
        return (
            "ABORTED",
            -4,
            f"joint {j + 1} is {err[j]:.4f} rad from the path at {t:.2f} s "
            f"(tolerance {goal.path_tol[j]:.4f})",
        )
    if t >= end:
        final = np.abs(q - goal.joints[-1])
        if np.all(final <= goal.goal_tol):
            return "SUCCEEDED", 0, ""
        if t > end + goal.goal_time:
            j = int(np.argmax(final - goal.goal_tol))
            return (
                "ABORTED",
                -5,
                f"joint {j + 1} is {final[j]:.4f} rad from the goal {goal.goal_time:.2f} s after the "
                f"trajectory's end (tolerance {goal.goal_tol[j]:.4f})",
            )
    return None


def goal_status_msg(goal: Goal, dialect: Dialect) -> dict:
    """An ``actionlib_msgs/GoalStatus`` dict of ``goal``."""
    return {
        "goal_id": {"stamp": goal.stamp, "id": goal.goal_id},
        "status": dialect.status_code(goal.status),
        "text": goal.text,
    }


def result_values(goal: Goal) -> dict:
    """The result body: FollowJointTrajectoryResult (error_code, error_string) or an empty one."""
    if goal.kind == "trajectory":
        return {"error_code": goal.error_code, "error_string": goal.error_string}
    return {}


def feedback_values(goal: Goal, q: np.ndarray, now: float, config: RosConfig, header: dict,
                    dialect: Dialect) -> dict:  # fmt: skip
    """A FollowJointTrajectoryFeedback body at joints ``q``."""
    d = goal.desired(now - goal.start)

    def point(v):
        return {"positions": [float(x) for x in v], "velocities": [], "accelerations": [], "effort": [],
                "time_from_start": dialect.stamp(max(0.0, now - goal.start))}  # fmt: skip

    return {
        "header": header,
        "joint_names": list(config.joint_names),
        "desired": point(d),
        "actual": point(q),
        "error": point(q - d),
    }


def end(goal: Goal, status: str, error_code: int = 0, error_string: str = "") -> None:
    """Moves ``goal`` to a terminal ``status`` (once)."""
    if goal.done:
        return
    goal.status, goal.error_code, goal.error_string = status, int(error_code), error_string
    goal.text = error_string if error_code == 0 else f"{error_name(error_code)}: {error_string}"
    goal.ended_at = time.monotonic()
