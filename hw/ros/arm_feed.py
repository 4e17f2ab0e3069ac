"""The client's view of the arm as its topics bring it: ``ArmFeed``.

    feed = ArmFeed(config, on_bad)
    feed.on_joint_state(msg); feed.on_wrench(msg); feed.on_protective_stop(msg); feed.on_tf(msg, static)
    joints, stamp = feed.joint_state()        # the newest, on the local clock
    feed.wait_joints(deadline)                # a first joint state of this connection

roslibpy's callbacks (its transport thread) land here: each parses one small message, maps its
header stamp to ``time.monotonic()`` (``StampClock``: joint states and wrenches sample the clock,
tf messages are only mapped) and keeps the newest reading; every wrench also goes to a
``WrenchHistory`` (``wrenches(after)``, the force filter) and every transform to a ``TfBuffer``.
A message that does not fit its type is dropped and reported to ``on_bad``. ``new_link()`` forgets
what an earlier connection brought.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable

import numpy as np

from hw.ros import pointcloud2
from hw.ros.settings import RosConfig
from hw.ros.stamp_clock import StampClock
from hw.ros.tf import TfBuffer, transform_to_matrix
from robots.interface import NotConnected
from robots.wrench import WrenchHistory

__all__ = ["ArmFeed"]


def _field_path(msg: dict, path: str):
    for key in path.split("."):
        msg = msg[key]
    return msg


class ArmFeed:
    """The newest joint state, wrench and protective stop, the wrench history and the tf buffer."""

    def __init__(self, config: RosConfig, on_bad: Callable[[str, Exception], None]):
        self.config, self.on_bad = config, on_bad
        self.clock = StampClock()
        self.tf = TfBuffer()
        self._lock = threading.Lock()
        self._changed = threading.Condition(self._lock)
        self._joints: tuple[np.ndarray, float] | None = None
        self.joints_arrival = -math.inf  # when the newest joint state of this connection arrived
        self._wrench: tuple[np.ndarray, float] | None = None
        self.wrench_history = WrenchHistory()  # every reading, for wrenches(after) (the force filter)
        self.protective_stop = False

    def forget(self) -> None:
        """Drops the readings held (a new connection: nothing of an earlier one counts)."""
        with self._lock:
            self._joints = self._wrench = None
            self.joints_arrival = -math.inf

    def new_link(self) -> None:
        """The link came up or dropped: the sender's clock may differ, and no joint state is fresh."""
        self.clock.reset()
        self.joints_arrival = -math.inf

    def wait_joints(self, deadline: float) -> bool:
        """Waits until a joint state is held or ``time.monotonic()`` passes ``deadline``; whether one is."""
        with self._lock:
            while self._joints is None:
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                self._changed.wait(min(left, 0.05))
            return self._joints is not None

    def joint_state(self) -> tuple[np.ndarray, float]:
        """The newest ``(joints, stamp)`` (``RosDriver.joint_state``); ``NotConnected`` before one."""
        with self._lock:
            got = self._joints
        if got is None:
            raise NotConnected("no joint state received yet")
        return got[0].copy(), got[1]

    def wrench(self) -> tuple[np.ndarray, float]:
        """The newest ``(wrench, stamp)`` (``RosDriver.wrench``); ``NotConnected`` before one."""
        with self._lock:
            got = self._wrench
        if got is None:
            raise NotConnected("no wrench received yet")
        return got[0].copy(), got[1]

    def stamp(self, msg: dict, arrival: float, sample: bool) -> float:
        """``msg``'s header stamp on the local clock (``sample``: it also samples the clock)."""
        stamp = pointcloud2.stamp_to_seconds(msg["header"]["stamp"])
        if sample:
            self.clock.sample(stamp, arrival)
        return self.clock.to_local(stamp, arrival)

    def on_joint_state(self, msg: dict) -> None:
        """``joint_states_topic``: positions by name, in ``joint_names`` order."""
        arrival = time.monotonic()
        try:
            names = list(self.config.joint_names)
            got = msg.get("name") or names
            pos = np.asarray(msg["position"], np.float64)
            if pos.shape != (len(got),) or sorted(got) != sorted(names):
                raise ValueError(f"joints {got} with {pos.shape[0] if pos.ndim else 0} positions")
            joints = pos[[got.index(n) for n in names]] if got != names else pos
            stamp = self.stamp(msg, arrival, sample=True)
        except (KeyError, TypeError, ValueError) as e:
            self.on_bad("joint state", e)
            return
        with self._lock:
            self._joints = (joints, stamp)
            self.joints_arrival = arrival
            self._changed.notify_all()

    def on_wrench(self, msg: dict) -> None:
        """``wrench_topic``: force and torque."""
        arrival = time.monotonic()
        try:
            f, tq = msg["wrench"]["force"], msg["wrench"]["torque"]
            w = np.array([f["x"], f["y"], f["z"], tq["x"], tq["y"], tq["z"]], np.float64)
            stamp = self.stamp(msg, arrival, sample=True)
        except (KeyError, TypeError, ValueError) as e:
            self.on_bad("wrench", e)
            return
        with self._lock:
            self._wrench = (w, stamp)
            self.wrench_history.append(w, stamp)

    def on_protective_stop(self, msg: dict) -> None:
        """``protective_stop_topic``: a bool, or an integer mode where ``protective_stop_ok`` is set."""
        c = self.config
        try:
            data = _field_path(msg, c.protective_stop_field)
        except (KeyError, TypeError):
            data = None
        if c.protective_stop_ok:  # an integer mode: anything but the ok values is a stop
            if not isinstance(data, int) or isinstance(data, bool):
                self.on_bad("protective stop", ValueError(f"{c.protective_stop_field} {data!r}"))
                return
            self.protective_stop = data not in c.protective_stop_ok
            return
        if not isinstance(data, bool):
            self.on_bad("protective stop", ValueError(f"{c.protective_stop_field} {data!r}"))
            return
        self.protective_stop = data

    def on_tf(self, msg: dict, static: bool) -> None:
        """``tf_topic`` / ``tf_static_topic``: every transform into the buffer."""
        arrival = time.monotonic()
        try:
            for t in msg["transforms"]:
                parent = t["header"]["frame_id"].lstrip("/")
                child = t["child_frame_id"].lstrip("/")
                stamp = self.stamp(t, arrival, sample=False)
                matrix = transform_to_matrix(t["transform"])
                self.tf.add(parent=parent, child=child, matrix=matrix, stamp=stamp, static=static)
        except (KeyError, TypeError, ValueError, AttributeError) as e:
            self.on_bad("tf", e)
