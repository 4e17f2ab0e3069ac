"""The bridge's action server: FollowJointTrajectory (and a recovery action) on the driver.

    server = action_server(threads, topics)        # TopicActionServer (ROS 1) or OpActionServer (ROS 2)
    goal = await server.send_action_goal(peer, msg)    # ROS 2's op; ROS 1: server.take_message(...)
    loop_task = server.action_loop()                   # feedback, status, the goals' ends

The goal state machine and the message bodies are ``hw.ros.actions`` (its module docstring says
what a goal goes through); this module serves them on the bridge's loop, the driver on its arm
thread. The version is chosen once, by ``action_server``: ROS 1 serves actionlib over topics
(``<action>/goal`` and ``/cancel`` in; ``/status``, ``/feedback`` and ``/result`` out, the status
list at ``action_status_rate``), ROS 2 rosbridge's operations (``send_action_goal`` and
``cancel_action_goal`` in; ``action_feedback`` and ``action_result`` out, to the goal's peer).

A goal that is accepted is returned to the caller (``hw.ros.protocol``), which makes its peer the
commander of the arm (``hw.ros.commander``).
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from typing import Any

import numpy as np

from hw.ros import actions
from hw.ros.actions import Goal
from hw.ros.codec import ProtocolError
from hw.ros.driver_threads import DriverThreads
from hw.ros.streams import Peer, Topics

__all__ = ["ActionServer", "OpActionServer", "TopicActionServer", "action_server", "refusal"]

LOGGER = logging.getLogger(__name__)


def refusal(id_: Any, action: str, why: str) -> dict:
    """The ``action_result`` of a goal refused before it was taken (INVALID_GOAL, status ABORTED)."""
    values = {"error_code": -1, "error_string": why}
    return {
        "op": "action_result",
        "id": id_,
        "action": action,
        "values": values,
        "status": 6,
        "result": False,
    }


def request_id(msg: dict) -> str:
    """A ``send_action_goal``'s ``id`` (one is made up for a request without a string one)."""
    id_ = msg.get("id")
    return id_ if isinstance(id_, str) else f"send_action_goal:{msg.get('action')}:{time.monotonic_ns()}"


class ActionServer:
    """The goals of the bridge's actions (``trajectory_action``, and ``recover_action`` if set);
    the version's ways of sending results, feedback and status are its subclasses'."""

    def __init__(self, threads: DriverThreads, topics: Topics):
        self.threads, self.topics = threads, topics
        self.config, self.driver, self.dialect = threads.config, threads.driver, threads.dialect
        c = self.config
        self.actions: dict[str, str] = {c.trajectory_action: "trajectory"}  # name -> kind
        self.types = {c.trajectory_action: c.trajectory_action_type}
        if c.recover_action:
            self.actions[c.recover_action] = "recover"
            self.types[c.recover_action] = c.recover_action_type
        self.goals: dict[tuple[str, str], Goal] = {}  # (action, goal id) -> goal, finished ones for a while
        self.active: Goal | None = None  # the trajectory goal the arm follows now

    # ---- what each version does its own way

    def send_result(self, goal: Goal) -> None:
        """Sends ``goal``'s (terminal) result."""
        raise NotImplementedError

    def send_feedback(self, goal: Goal, values: dict, clocks) -> None:
        """Sends ``values`` as ``goal``'s feedback."""
        raise NotImplementedError

    def status_changed(self, action: str) -> None:
        """A goal of ``action`` changed state (ROS 1 publishes the status list)."""

    def status_tick(self) -> None:
        """Every ``1 / action_status_rate`` s (ROS 1 publishes every status list)."""

    async def send_action_goal(self, peer: Peer, msg: dict) -> Goal | None:
        """``send_action_goal``: the accepted goal, or None (answered)."""
        raise NotImplementedError

    def takes(self, topic: str) -> bool:
        """Whether ``topic`` is one of the action server's input topics (ROS 1)."""
        return False

    async def take_message(self, peer: Peer, topic: str, body: dict) -> Goal | None:
        """A message on one of the input topics (``takes``): the accepted goal, or None."""
        return None

    # ---- goals

    def end_goal(self, goal: Goal, status: str, code: int = 0, text: str = "") -> None:
        """Ends ``goal`` (once) and sends its result; the arm is no longer following it."""
        if goal.done:
            return
        actions.end(goal, status, code, text)
        if self.active is goal:
            self.active = None
        LOGGER.info("goal %s of %s: %s %s", goal.goal_id, goal.action, goal.status, goal.text)
        self.send_result(goal)

    def end_active(self, status: str, code: int, text: str, peer: Peer | None = None) -> None:
        """Ends the active goal, if any (and, with ``peer``, only if it is that peer's)."""
        goal = self.active
        if goal is not None and (peer is None or goal.client is peer):
            self.end_goal(goal, status, code, text)

    def peer_left(self, peer: Peer) -> None:
        """``peer``'s running goals end aborted, unsent (nobody is there to take the result)."""
        for goal in [g for g in self.goals.values() if g.client is peer and not g.done]:
            actions.end(goal, "ABORTED", 0, "the client left")
            if self.active is goal:
                self.active = None

    async def recover_goal(self, goal: Goal) -> None:
        """A recovery goal: ``driver.recover()`` within ``recover_timeout``."""
        goal.status = "ACTIVE"
        try:
            await asyncio.wait_for(self.threads.on_arm(self.driver.recover), self.config.recover_timeout)
        except Exception as e:
            self.end_goal(goal, "ABORTED", 0, f"recover failed: {type(e).__name__}: {e}")
        else:
            self.end_goal(goal, "SUCCEEDED")

    async def take_goal(self, peer: Peer, action: str, goal_id: str, body: Any, stamp: dict,
                        feedback: bool = True) -> Goal | None:  # fmt: skip
        """A goal for ``action``: parsed, checked and sent to the driver; the accepted trajectory goal
        (it preempts the active one), or None (rejected, or a recovery goal, already ended)."""
        kind = self.actions[action]
        goal = Goal(action=action, kind=kind, goal_id=goal_id, client=peer, stamp=stamp, feedback=feedback)
        self.goals[(action, goal_id)] = goal
        if kind == "recover":
            await self.recover_goal(goal)
            return None
        try:
            actions.parse_trajectory_goal(goal, body, self.config)
        except ProtocolError as e:
            self.end_goal(goal, "REJECTED", actions.rejection_code(e), str(e))
            return None

        def go():
            self.driver.send_trajectory(goal.joints, goal.times)
            return float(self.driver.now())

        try:
            goal.start = await self.threads.on_arm(go)
        except Exception as e:
            self.end_goal(goal, "REJECTED", -1, f"send_trajectory refused: {type(e).__name__}: {e}")
            return None
        previous, self.active = self.active, goal
        if previous is not None:
            self.end_goal(previous, "PREEMPTED", 0, "preempted by a new goal")
        goal.status = "ACTIVE"
        self.status_changed(action)
        return goal

    async def cancel_goals(self, action: str, goal_id: str | None) -> int:
        """Cancels ``goal_id`` of ``action`` (None or "": every goal of it): the arm is stopped if it
        followed one; each ends preempted (ROS 2: canceled). Returns how many were cancelled."""
        hit = [
            g
            for (a, gid), g in self.goals.items()
            if a == action and not g.done and goal_id in (None, "", gid)
        ]
        if any(g is self.active for g in hit):
            try:
                await self.threads.on_arm(self.driver.stop)
            except Exception as e:  # noqa: BLE001 (the goal ends anyway; the stop is logged)
                self.threads.driver_error("stop", e)
        for g in hit:
            self.end_goal(g, "PREEMPTED" if g.status == "ACTIVE" else "RECALLED", 0, "canceled by the client")
        return len(hit)

    async def cancel_action_goal(self, peer: Peer, action: str, goal_id: str) -> None:
        """``cancel_action_goal``: cancels ``goal_id`` of ``action`` (a warning if none runs)."""
        if not await self.cancel_goals(action, goal_id):
            await peer.status("warning", f"no goal {goal_id} of {action} to cancel", goal_id)

    def abort_goal(self, error_code: int = -4, error_string: str = "aborted by the controller",
                   timeout: float = 5.0) -> bool:  # fmt: skip
        """Test hook, from any thread: the controller gives up the active trajectory goal (the arm
        stops; the goal ends aborted with ``error_code`` and ``error_string``). False if none runs."""

        async def run():
            goal = self.active
            if goal is None:
                return False
            await self.threads.on_arm(self.driver.stop)
            self.end_goal(goal, "ABORTED", error_code, error_string)
            return True

        return asyncio.run_coroutine_threadsafe(run(), self.threads.loop).result(timeout)

    # ---- the goal monitor

    def read_goal_state(self):
        """On the arm thread: ``(joints, protective_stop, now, clocks)`` for the goal monitor."""
        joints, _ = self.driver.joint_state()
        clocks = self.threads.clocks()
        return np.asarray(joints, np.float64), bool(self.driver.protective_stop()), clocks[1], clocks

    async def watch(self, goal: Goal, now_loop: float, every: float) -> None:
        """One look at the active ``goal``: its end as soon as it comes, else feedback every ``every`` s."""
        try:
            q, stopped, now, clocks = await self.threads.on_arm(self.read_goal_state)
        except Exception as e:
            self.threads.driver_error("joint_state (goal)", e)
            return
        if goal is not self.active:  # ended while we read
            return
        verdict = actions.check_progress(goal, q, now, stopped)
        if verdict is not None:
            status, code, text = verdict
            if status == "ABORTED" and not stopped:
                try:
                    await self.threads.on_arm(self.driver.stop)
                except Exception as e:  # noqa: BLE001
                    self.threads.driver_error("stop", e)
            self.end_goal(goal, status, code, text)
        elif now_loop - goal.last_feedback >= every:
            goal.last_feedback = now_loop
            header = self.threads.header("fb", self.config.base_frame, now, clocks)
            values = actions.feedback_values(goal=goal, q=q, now=now, config=self.config, header=header,
                                             dialect=self.dialect)  # fmt: skip
            self.send_feedback(goal, values, clocks)

    async def action_loop(self) -> None:
        """Watches the active goal every 20 ms (``watch``); every ``1 / action_status_rate`` s drops
        goals finished ``TERMINAL_KEEP_S`` ago and ticks the status. Runs until cancelled."""
        every = 1.0 / self.config.action_status_rate
        last_status = -math.inf
        while True:
            await asyncio.sleep(0.02)
            now_loop = self.threads.loop.time()
            if self.active is not None:
                await self.watch(self.active, now_loop, every)
            if now_loop - last_status >= every:
                last_status = now_loop
                cutoff = time.monotonic() - actions.TERMINAL_KEEP_S
                for key in [k for k, g in self.goals.items() if g.done and g.ended_at < cutoff]:
                    del self.goals[key]
                self.status_tick()


class TopicActionServer(ActionServer):
    """ROS 1: actionlib over topics; its input and output topics join the bridge's own."""

    def __init__(self, threads: DriverThreads, topics: Topics):
        super().__init__(threads, topics)
        self.inputs: dict[str, tuple[str, str]] = {}  # goal/cancel topic -> (action, which)
        for name, type_ in self.types.items():
            for which, (topic, ttype) in self.dialect.action_topics(name, type_).items():
                if which in ("goal", "cancel"):
                    topics.subscribed[topic] = ttype
                    self.inputs[topic] = (name, which)
                else:
                    topics.published[topic] = ttype

    def send_result(self, goal: Goal) -> None:
        clocks = self.threads.clocks()
        self.topics.publish(f"{goal.action}/result", {
            "header": self.threads.header("result", "", clocks[1], clocks),
            "status": actions.goal_status_msg(goal, self.dialect),
            "result": actions.result_values(goal),
        })  # fmt: skip
        self.status_changed(goal.action)

    def send_feedback(self, goal: Goal, values: dict, clocks) -> None:
        self.topics.publish(f"{goal.action}/feedback", {
            "header": self.threads.header("feedback", "", clocks[1], clocks),
            "status": actions.goal_status_msg(goal, self.dialect),
            "feedback": values,
        })  # fmt: skip

    def status_changed(self, action: str) -> None:
        """Publishes ``<action>/status``: its goals (finished ones for ``TERMINAL_KEEP_S``)."""
        topic = f"{action}/status"
        if not self.topics.wanted(topic):
            return
        clocks = self.threads.clocks()
        goals = [g for (a, _), g in self.goals.items() if a == action]
        self.topics.publish(topic, {
            "header": self.threads.header("status", "", clocks[1], clocks),
            "status_list": [actions.goal_status_msg(g, self.dialect) for g in goals],
        })  # fmt: skip

    def status_tick(self) -> None:
        for name in self.actions:
            self.status_changed(name)

    async def send_action_goal(self, peer: Peer, msg: dict) -> Goal | None:
        action = msg.get("action")
        why = f"this bridge speaks ROS 1: {action} is served as actionlib topics ({action}/goal, ...)"
        await peer.send_json(refusal(request_id(msg), action, why))
        raise ProtocolError(why)

    def takes(self, topic: str) -> bool:
        return topic in self.inputs

    async def take_message(self, peer: Peer, topic: str, body: dict) -> Goal | None:
        """A message on an action's ``goal`` or ``cancel`` topic."""
        action, which = self.inputs[topic]
        if which == "cancel":
            gid = body.get("id", "")
            if not isinstance(gid, str):
                raise ProtocolError(f"{topic}: GoalID.id must be a string")
            await self.cancel_goals(action, gid)
            return None
        goal_id = body.get("goal_id") if isinstance(body.get("goal_id"), dict) else {}
        gid = goal_id.get("id") or f"bridge-goal-{time.monotonic_ns()}"
        if not isinstance(gid, str):
            raise ProtocolError(f"{topic}: goal_id.id must be a string")
        stamp = goal_id.get("stamp") or self.dialect.stamp(0.0)
        return await self.take_goal(peer=peer, action=action, goal_id=gid, body=body.get("goal"), stamp=stamp)


class OpActionServer(ActionServer):
    """ROS 2: rosbridge's action operations, answered to the goal's peer."""

    def send_result(self, goal: Goal) -> None:
        out = {
            "op": "action_result",
            "id": goal.goal_id,
            "action": goal.action,
            "values": actions.result_values(goal),
            "status": self.dialect.status_code(goal.status),
            "result": goal.status not in ("REJECTED",),
        }
        goal.client.spawn(goal.client.send_json(out))

    def send_feedback(self, goal: Goal, values: dict, clocks) -> None:
        if goal.feedback:
            out = {"op": "action_feedback", "id": goal.goal_id, "action": goal.action, "values": values}
            goal.client.spawn(goal.client.send_json(out))

    async def send_action_goal(self, peer: Peer, msg: dict) -> Goal | None:
        """``send_action_goal``: a goal for one of the bridge's actions, answered by
        ``action_feedback`` (if ``feedback``) and one ``action_result`` with the request's ``id``.

        Raises:
          ProtocolError: an unknown action or another action type (an ``action_result`` with
            ``result`` false is sent first).
        """
        action = msg["action"]
        id_ = request_id(msg)
        args = msg.get("args", {})
        if isinstance(args, list):
            args = args[0] if len(args) == 1 and isinstance(args[0], dict) else {}
        why = None
        given = msg.get("action_type")
        if action not in self.actions:
            why = f"unknown action {action}"
        elif isinstance(given, str) and given:
            want = self.dialect.action_type(self.types[action])
            if self.dialect.action_type(given) != want:
                why = f"action {action} has type {want}, not {given}"
        if why is not None:
            await peer.send_json(refusal(id_, action, why))
            raise ProtocolError(why)
        return await self.take_goal(peer=peer, action=action, goal_id=id_, body=args, stamp={},
                                    feedback=bool(msg.get("feedback", False)))  # fmt: skip


_SERVERS = {True: TopicActionServer, False: OpActionServer}


def action_server(threads: DriverThreads, topics: Topics) -> ActionServer:
    """The action server of the threads' dialect (ROS 1: topics; ROS 2: operations)."""
    return _SERVERS[threads.dialect.actions_as_topics](threads, topics)
