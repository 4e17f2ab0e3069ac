"""Who commands the arm through the bridge, and the watchdogs on them: ``Commander``.

    commander = Commander(threads, end_active=server.end_active)
    await commander.take_trajectory(peer, body, id_)     # a JointTrajectory on trajectory_topic
    commander.commanded(peer, duration)                  # a goal was accepted from peer
    commander.beat(peer)                                 # a message on heartbeat_topic
    await commander.peer_left(peer)                      # the arm stops if peer commanded it

The commander is the peer whose trajectory (topic or goal) the arm last took. The arm is stopped
when it leaves (or goes silent: the websocket's ping, ``hw.ros.server``), and, beside the ping,
when a commander that has sent heartbeats sends none for ``command_watchdog`` s while its motion
may still run (``heartbeat_loop``): a planner that hangs while its network thread still answers
pings. ``end_active(status, code, text, peer=None)`` ends the action server's active goal.
"""

from __future__ import annotations

import asyncio
import logging
import math
from collections.abc import Callable
from typing import Any

from hw.ros.codec import parse_trajectory
from hw.ros.driver_threads import DriverThreads
from hw.ros.streams import Peer

__all__ = ["Commander"]

LOGGER = logging.getLogger(__name__)


class Commander:
    """The commanding peer, its motion's end and its heartbeat (module docstring)."""

    def __init__(self, threads: DriverThreads, end_active: Callable[..., None]):
        self.threads, self.config, self.driver = threads, threads.config, threads.driver
        self.end_active = end_active
        self.peer: Peer | None = None  # the peer whose trajectory the arm last took
        self.motion_until = -math.inf  # loop time by which the commander's last motion has ended

    def beat(self, peer: Peer) -> None:
        """``peer``'s application-level heartbeat arrived (``heartbeat_topic``): it is alive above
        its network thread, and from now on it is held to it (``heartbeat_loop``)."""
        peer.heartbeat = self.threads.loop.time()
        peer.heartbeat_stopped = False

    def commanded(self, peer: Peer, duration: float) -> None:
        """``peer`` made the arm move for ``duration`` s: it is the commander, the command counts as a
        heartbeat (of a peer that sends them), and the motion is watched until it has ended (plus
        ``command_watchdog``)."""
        self.peer = peer
        now = self.threads.loop.time()
        if peer.heartbeat is not None:
            peer.heartbeat, peer.heartbeat_stopped = now, False
        self.motion_until = now + max(duration, 0.0) + self.config.command_watchdog

    async def take_trajectory(self, peer: Peer, body: dict, id_: Any) -> None:
        """Parses ``body`` (``hw.ros.codec.parse_trajectory``) and sends it to the driver on the arm
        thread; answers an ``info`` status, or an ``error`` status with the driver's refusal. An
        empty trajectory of the arm's joints stops the arm (as a joint trajectory controller does).

        Raises:
          ProtocolError: ``body`` is not a JointTrajectory of the configured joints.
        """
        c = self.config
        names = body.get("joint_names") if isinstance(body, dict) else None
        ours = isinstance(names, list) and (not names or sorted(names) == sorted(c.joint_names))
        if ours and body.get("points") == []:
            await self.threads.on_arm(self.driver.stop)
            self.end_active("ABORTED", -4, "stopped by an empty trajectory")
            await peer.status("info", "empty trajectory: arm stopped", id_)
            return
        joints, times = parse_trajectory(body, c.joint_names)
        try:
            await self.threads.on_arm(self.driver.send_trajectory, joints, times)
        except Exception as e:
            await peer.status("error", f"send_trajectory refused: {type(e).__name__}: {e}", id_)
            return
        self.commanded(peer, float(times[-1]))
        self.end_active("PREEMPTED", 0, f"preempted by a trajectory on {c.trajectory_topic}")
        await peer.status("info", f"trajectory of {len(times)} points sent", id_)

    async def peer_left(self, peer: Peer) -> None:
        """``peer`` left: if it was the commander, the arm stops."""
        if peer is self.peer:  # the commander went away (or went silent: no pong)
            self.peer = None
            await self.stop_for("the commanding client disconnected or went silent")

    async def heartbeat_loop(self) -> None:
        """The application-level watchdog beside the websocket ping (module docstring): the arm
        stopped once per silence, and the commander's goal aborted. Runs until cancelled."""
        limit = self.config.command_watchdog
        while True:
            await asyncio.sleep(limit / 4)
            peer, now = self.peer, self.threads.loop.time()
            if peer is None or peer.heartbeat is None or peer.heartbeat_stopped:
                continue
            age = now - peer.heartbeat
            if age > limit and now <= self.motion_until:
                peer.heartbeat_stopped = True
                why = f"the commander's heartbeat is {age:.1f} s old (command_watchdog {limit:g} s)"
                await self.stop_for(why)
                self.end_active("ABORTED", -4, f"{why}: the arm was stopped", peer)

    async def stop_for(self, why: str) -> None:
        """Stops the arm because its commander is gone, as a real controller's watchdog does."""
        try:
            await self.threads.on_arm(self.driver.stop)
            LOGGER.warning("bridge: %s: arm stopped", why)
        except Exception as e:  # noqa: BLE001 (logged; the arm's own protective stop is what is left)
            self.threads.driver_error("stop", e)
