"""The client's goals: ``TrajectoryResult`` (one goal's outcome) and ``goal_client(config, ...)``.

    goals = goal_client(config, dialect, on_bad)     # TopicGoalClient (ROS 1) or OpGoalClient (ROS 2)
    for name, type_, cb in goals.subscriptions(): ...    # ROS 1: <action>/status, /result, /feedback
    for name, type_ in goals.advertisements(): ...       # ROS 1: <action>/goal, /cancel
    goals.send(proto, action, type_, body, track, trajectory=True)
    goals.cancel(get_proto, action, track)               # best effort, never raises

A goal is sent on roslibpy's open protocol (``proto``) directly, never through roslibpy's own
action clients: both queue a goal while the link is down (``send_on_ready``) and the ROS 1 one
blocks its constructor for a first status (``hw.ros.client``'s module docstring). ROS 1 goals go
as actionlib topics (``<action>/goal`` and ``/cancel`` advertised; ``/status``, ``/result`` and,
for the trajectory action, ``/feedback`` subscribed); ROS 2 goals as rosbridge's
``send_action_goal`` / ``cancel_action_goal`` (roslibpy 2.1's protocol calls). The version is
chosen once, by ``goal_client``; its status codes are read by ``hw.ros.dialect`` (the tables of
``hw.ros.codec``).
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable

from hw.ros.codec import TERMINAL_STATES, error_name
from hw.ros.dialect import Dialect
from hw.ros.settings import RosConfig

__all__ = ["GoalClient", "OpGoalClient", "TopicGoalClient", "TrajectoryResult", "goal_client"]

LOGGER = logging.getLogger(__name__)


class TrajectoryResult:
    """The outcome of one goal: ``state`` (PENDING, ACTIVE, SUCCEEDED, ABORTED, REJECTED,
    PREEMPTED, RECALLED, LOST), ``error_code`` and ``error_string`` of the result, ``canceled`` (we
    cancelled it) and ``done`` (a terminal state)."""

    def __init__(self, goal_id: str):
        self.goal_id = goal_id
        self.state = "PENDING"
        self.error_code = 0
        self.error_string = ""
        self.text = ""  # the status text
        self.canceled = False
        self.event = threading.Event()

    @property
    def done(self) -> bool:
        """The goal reached a terminal state (SUCCEEDED, ABORTED, REJECTED, PREEMPTED, RECALLED, LOST)."""
        return self.state in TERMINAL_STATES

    def finish(self, state: str, error_code: int = 0, error_string: str = "", text: str = "") -> None:
        """Records the goal's terminal ``state`` and result (once: later calls are ignored) and wakes
        whoever waits on ``event``; a SUCCEEDED with a non-zero ``error_code`` counts as ABORTED."""
        if self.done:
            return
        if state == "SUCCEEDED" and error_code != 0:  # a controller that says so in the code only
            state = "ABORTED"
        self.state, self.error_code, self.error_string = state, int(error_code), error_string
        self.text = text or self.text
        self.event.set()

    def refusal(self) -> str:
        """Why the controller did not carry the goal out, in words ("" if it did, if it runs, or if
        we cancelled it)."""
        why = self.error_string or self.text
        detail = f"{error_name(self.error_code)}: {why}" if self.error_code else why
        if self.state == "REJECTED":
            return f"goal rejected: {detail}".rstrip(": ")
        if self.state == "ABORTED":
            return f"goal aborted: {detail}".rstrip(": ")
        if self.state in ("PREEMPTED", "RECALLED") and not self.canceled:
            return f"goal preempted (not by this client): {detail}".rstrip(": ")
        if self.state == "LOST":
            return "goal lost: the controller does not know it"
        return ""

    def __repr__(self) -> str:
        return f"TrajectoryResult({self.goal_id}, {self.state}, {self.error_code}, {self.error_string!r})"


def _values(result) -> dict:
    """The ``values`` of a ROS 2 ``action_result`` (or of its failure) as a dict."""
    values = result.get("values") if isinstance(result, dict) or hasattr(result, "get") else result
    return values if isinstance(values, dict) else {"error_string": str(values or "")}


class GoalClient:
    """Sends goals and tracks their outcome (``current``: the last trajectory goal, ``feedback``:
    its last feedback); the version's way is the subclass's."""

    def __init__(self, config: RosConfig, dialect: Dialect, on_bad: Callable[[str, Exception], None]):
        self.config, self.dialect, self.on_bad = config, dialect, on_bad
        self.current: TrajectoryResult | None = None  # the last FollowJointTrajectory goal
        self.feedback: dict | None = None  # its last feedback (desired, actual, error)

    def actions(self) -> list[tuple[str, str, str]]:
        """``(action, type, which)`` of the actions this client uses (``which``: trajectory, recover)."""
        c, out = self.config, []
        if c.trajectory_interface == "action":
            out.append((c.trajectory_action, c.trajectory_action_type, "trajectory"))
        if c.recover_action:
            out.append((c.recover_action, c.recover_action_type, "recover"))
        return out

    def subscriptions(self) -> list[tuple[str, str, Callable]]:
        """The topics to subscribe to: ``(name, type, callback)``."""
        return []

    def advertisements(self) -> list[tuple[str, str]]:
        """The topics to advertise: ``(name, type)``."""
        return []

    def send(
        self, proto, action: str, type_: str, goal: dict, track: TrajectoryResult, trajectory: bool
    ) -> None:
        """Sends ``goal`` to ``action`` with ``track``'s id; its outcome lands in ``track``
        (``trajectory``: it is the trajectory goal, whose feedback is kept)."""
        self._send(proto, action, type_, goal, track, trajectory)
        if trajectory:
            self.current = track

    def _send(self, proto, action, type_, goal, track, trajectory) -> None:
        raise NotImplementedError

    def cancel(self, get_proto: Callable, action: str, track: TrajectoryResult | None) -> None:
        """Cancels ``track``'s goal if it still runs, on the protocol ``get_proto()`` returns (best
        effort: never raises, also where ``get_proto`` does)."""
        if track is None or track.done:
            return
        track.canceled = True
        try:
            self._cancel(get_proto(), action, track)
        except Exception as e:  # noqa: BLE001 (the stop itself follows)
            LOGGER.warning("could not cancel goal %s: %s", track.goal_id, e)

    def _cancel(self, proto, action, track) -> None:
        raise NotImplementedError


class TopicGoalClient(GoalClient):
    """ROS 1: actionlib over topics."""

    def __init__(self, config: RosConfig, dialect: Dialect, on_bad):
        super().__init__(config, dialect, on_bad)
        self.tracks: dict[str, TrajectoryResult] = {}  # goal id -> its outcome, until its result

    def subscriptions(self) -> list[tuple[str, str, Callable]]:
        out = []
        for action, type_, which in self.actions():
            topics = self.dialect.action_topics(action, type_)
            out += [(*topics["status"], self.on_status_list), (*topics["result"], self.on_result)]
            if which == "trajectory":
                out.append((*topics["feedback"], self.on_feedback))
        return out

    def advertisements(self) -> list[tuple[str, str]]:
        out = []
        for action, type_, _ in self.actions():
            topics = self.dialect.action_topics(action, type_)
            out += [topics["goal"], topics["cancel"]]
        return out

    def _send(self, proto, action, type_, goal, track, trajectory) -> None:
        from roslibpy import Message

        d = self.dialect
        body = {
            "header": d.header("", 0.0),
            "goal_id": {"stamp": d.stamp(0.0), "id": track.goal_id},
            "goal": goal,
        }
        self.tracks[track.goal_id] = track
        proto.send_ros_message(Message({"op": "publish", "topic": f"{action}/goal", "msg": body}))

    def _cancel(self, proto, action, track) -> None:
        from roslibpy import Message

        body = {"stamp": self.dialect.stamp(0.0), "id": track.goal_id}
        proto.send_ros_message(Message({"op": "publish", "topic": f"{action}/cancel", "msg": body}))

    def on_status_list(self, msg: dict) -> None:
        """``<action>/status``: our goals' non-terminal states (a terminal one comes with its result)."""
        try:
            for st in msg["status_list"]:
                track = self.tracks.get(st["goal_id"]["id"])
                if track is None or track.done:
                    continue
                state = self.dialect.state(int(st["status"]))
                track.text = str(st.get("text", ""))
                if state not in TERMINAL_STATES:
                    track.state = state
        except (KeyError, TypeError, ValueError) as e:
            self.on_bad("goal status", e)

    def on_result(self, msg: dict) -> None:
        """``<action>/result``: one of our goals ended."""
        try:
            st = msg["status"]
            track = self.tracks.pop(st["goal_id"]["id"], None)
            if track is None:
                return
            result = msg.get("result") or {}
            state = self.dialect.state(int(st["status"]))
            code = int(result.get("error_code", 0) or 0) if isinstance(result, dict) else 0
            err = str(result.get("error_string", "")) if isinstance(result, dict) else ""
            track.finish(state if state in TERMINAL_STATES else "LOST", code, err, str(st.get("text", "")))
        except (KeyError, TypeError, ValueError) as e:
            self.on_bad("goal result", e)

    def on_feedback(self, msg: dict) -> None:
        """``<action>/feedback`` of the trajectory goal."""
        track = self.current
        try:
            if track is not None and msg["status"]["goal_id"]["id"] == track.goal_id:
                self.feedback = msg["feedback"]
        except (KeyError, TypeError) as e:
            self.on_bad("goal feedback", e)


class OpGoalClient(GoalClient):
    """ROS 2: rosbridge's ``send_action_goal`` and ``cancel_action_goal``."""

    def _send(self, proto, action, type_, goal, track, trajectory) -> None:
        from roslibpy import Message

        msg = Message({
            "op": "send_action_goal", "id": track.goal_id, "action": action,
            "action_type": self.dialect.action_type(type_), "args": goal, "feedback": trajectory,
        })  # fmt: skip

        def done(result):
            values = _values(result)
            status = result.get("status")
            code = getattr(status, "value", status)
            state = self.dialect.state(code) if not isinstance(code, str) else "ABORTED"
            track.finish(state, values.get("error_code", 0) or 0, str(values.get("error_string", "")))

        def failed(result):
            values = _values(result)
            track.finish("REJECTED", values.get("error_code", 0) or 0, str(values.get("error_string", "")))

        def feedback(values):
            if trajectory:
                self.feedback = dict(values)

        track.state = "ACTIVE"
        proto.send_ros_action_goal(msg, done, feedback, failed)

    def _cancel(self, proto, action, track) -> None:
        from roslibpy import Message

        proto.send_ros_message(Message({"op": "cancel_action_goal", "id": track.goal_id, "action": action}))


_CLIENTS = {True: TopicGoalClient, False: OpGoalClient}


def goal_client(config: RosConfig, dialect: Dialect, on_bad: Callable[[str, Exception], None]) -> GoalClient:
    """The goal client of ``dialect`` (ROS 1: topics; ROS 2: operations)."""
    return _CLIENTS[dialect.actions_as_topics](config, dialect, on_bad)
