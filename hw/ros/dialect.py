"""The ROS 1 / ROS 2 difference, chosen once: ``dialect_for(ros_version)`` -> ``ROS1`` or ``ROS2``.

    d = dialect_for(config.ros_version)
    d.header("base_link", 12.5, seq=3)     # ROS 1: seq + secs/nsecs; ROS 2: sec/nanosec, no seq
    d.status_code("PREEMPTED")             # 2 (actionlib_msgs/GoalStatus) or 5 (action_msgs CANCELED)
    d.state(4)                             # a wire status code back as a goal state (ROS 2: SUCCEEDED)
    d.action_topics(action, type_)         # ROS 1: the five actionlib topics; ROS 2: none

Both ends use it: the bridge (``hw.ros.protocol`` and its action server, ``hw.ros.action_server``)
and the client (``hw.ros.client``, ``hw.ros.goal_client``). Goal states are named as in ROS 1
(PENDING, ACTIVE, PREEMPTED, SUCCEEDED, ABORTED, REJECTED, PREEMPTING, RECALLING, RECALLED, LOST)
at both ends; a dialect writes them as its wire codes and reads them back (the tables are
``hw.ros.codec``'s). What else differs between the versions (actionlib topics against rosbridge's
action operations) is the action server's and the goal client's, each picked by ``actions_as_topics``.
"""

from __future__ import annotations

from dataclasses import dataclass

from hw.ros import codec, pointcloud2

__all__ = ["ROS1", "ROS2", "Dialect", "dialect_for"]


@dataclass(frozen=True)
class Dialect:
    """What one ROS version spells its own way: stamps, headers, goal status codes, action types
    and whether actions travel as actionlib topics (``actions_as_topics``)."""

    version: int
    actions_as_topics: bool
    status_codes: dict  # goal state (ROS 1 name) -> wire code
    states: dict  # wire code -> goal state (ROS 1 name)

    def stamp(self, t: float) -> dict:
        """Seconds as a ``builtin_interfaces/Time`` (``secs``/``nsecs`` or ``sec``/``nanosec``)."""
        return pointcloud2.stamp_from_seconds(t, self.version)

    def header(self, frame_id: str, t: float, seq: int = 0) -> dict:
        """A ``std_msgs/Header`` (ROS 1 with ``seq``)."""
        return pointcloud2.make_header(frame_id, t, self.version, seq)

    def trajectory(self, joints, times, joint_names) -> dict:
        """A ``trajectory_msgs/JointTrajectory`` (``hw.ros.codec.trajectory_message``)."""
        return codec.trajectory_message(joints, times, joint_names, self.version)

    def goal(self, joints, times, joint_names, **tolerances) -> dict:
        """A ``control_msgs/FollowJointTrajectory`` goal (``hw.ros.codec.goal_message``)."""
        return codec.goal_message(joints, times, joint_names, self.version, **tolerances)

    def status_code(self, state: str) -> int:
        """A goal state as this version's wire code."""
        return self.status_codes[state]

    def state(self, code) -> str:
        """A wire status code as a goal state (LOST for ROS 1 codes it does not know, ABORTED for
        ROS 2 ones)."""
        return self.states.get(code, "LOST" if self.actions_as_topics else "ABORTED")

    def action_type(self, action_type: str) -> str:
        """The action's type as this version names it (ROS 2: ``pkg/action/Name``)."""
        if self.actions_as_topics:
            return action_type
        pkg, _, name = action_type.rpartition("/")
        return action_type if "/action/" in action_type else f"{pkg}/action/{name}"

    def action_topics(self, action: str, action_type: str) -> dict[str, tuple[str, str]]:
        """``{"goal": (topic, type), ...}``: the five actionlib topics of ``action`` (ROS 1), or
        none (ROS 2: actions are protocol operations)."""
        if not self.actions_as_topics:
            return {}
        types = {
            "goal": f"{action_type}ActionGoal",
            "cancel": "actionlib_msgs/GoalID",
            "status": "actionlib_msgs/GoalStatusArray",
            "feedback": f"{action_type}ActionFeedback",
            "result": f"{action_type}ActionResult",
        }
        return {which: (f"{action}/{which}", t) for which, t in types.items()}


ROS1 = Dialect(
    version=1,
    actions_as_topics=True,
    status_codes=dict(codec.GOAL_STATUS_ROS1),
    states={code: name for name, code in codec.GOAL_STATUS_ROS1.items()},
)
ROS2 = Dialect(
    version=2,
    actions_as_topics=False,
    status_codes={s: codec.GOAL_STATUS_ROS2[name] for s, name in codec.ROS1_AS_ROS2.items()},
    states={code: codec.ROS2_AS_ROS1[name] for name, code in codec.GOAL_STATUS_ROS2.items()},
)
_DIALECTS = {1: ROS1, 2: ROS2}


def dialect_for(ros_version: int) -> Dialect:
    """The dialect of ``ros_version`` (1 or 2: ``hw.ros.settings.RosConfig.ros_version``)."""
    return _DIALECTS[ros_version]
