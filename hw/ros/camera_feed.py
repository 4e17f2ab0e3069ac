"""The client's camera subscription: ``CameraFeed``, subscribed only while clouds are wanted.

    feed = CameraFeed(config, subscribe=..., stamp=..., call_later=..., connected=...)
    points, colors, valid, stamp = feed.cloud(after, timeout)     # the first frame stamped after
    feed.on_cloud(msg)                                            # roslibpy's callback

The feed subscribes to ``cloud_topic`` on the first ``cloud()`` call and unsubscribes once no
``cloud()`` call has been made for ``cloud_idle`` seconds, so a bridge that renders frames on
demand (``hw.ros.server`` serving the simulator) renders only while someone looks. roslibpy's
callback only stores the newest message with its local stamp; clouds are decoded in ``cloud()``,
on the caller's thread, once per message however many callers take it.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable

import numpy as np

from hw.ros import pointcloud2
from hw.ros.settings import RosConfig
from robots.interface import StaleData

__all__ = ["CameraFeed"]


class CameraFeed:
    """The newest camera frame and the subscription that brings it (module docstring).

    Args:
      config: the ``RosConfig`` (``cloud_topic``, ``cloud_idle``).
      subscribe: ``(callback) -> topic``: subscribes ``callback`` to ``cloud_topic`` (None: no link).
      stamp: ``(msg, arrival) -> local stamp`` of a message's header.
      call_later: ``(delay, fn)`` on the link's thread (None: no link).
      connected: whether the link is up (for the error's text).
      on_bad: ``(what, error)`` for a message that does not fit.
    """

    def __init__(self, config: RosConfig, subscribe: Callable, stamp: Callable, call_later: Callable,
                 connected: Callable[[], bool], on_bad: Callable[[str, Exception], None]):  # fmt: skip
        self.config = config
        self._subscribe, self._stamp, self._call_later = subscribe, stamp, call_later
        self._connected, self._on_bad = connected, on_bad
        self._lock = threading.Lock()
        self._changed = threading.Condition(self._lock)
        self._cloud: tuple[dict, float] | None = None  # raw message, local stamp
        self._decoded: tuple[dict, tuple] | None = None  # (raw message, its decoded arrays)
        self._sub_lock = threading.Lock()
        self._topic = None  # subscribed while clouds are wanted
        self._waiters = 0
        self._wanted = -math.inf

    def forget(self) -> None:
        """Drops the frame held (a new connection: nothing of an earlier one counts)."""
        with self._lock:
            self._cloud = self._decoded = None

    def unsubscribed(self) -> None:
        """The link was closed: its subscription is gone with it."""
        with self._sub_lock:
            self._topic = None

    def cloud(self, after: float, timeout: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        """The first frame stamped after ``after`` (local clock) within ``timeout`` s (``RosDriver.cloud``).

        Raises:
          StaleData: no such frame in time, or one that does not decode as ``PointCloud2``.
        """
        deadline = time.monotonic() + timeout
        self._want(+1)
        try:
            return self._wait(after, timeout, deadline)
        finally:
            self._want(-1)
            self._call_later(self.config.cloud_idle + 0.05, self._drop_if_idle)

    def _want(self, delta: int) -> None:
        with self._sub_lock:
            self._waiters += delta
            self._wanted = time.monotonic()
            if delta > 0 and self._topic is None:
                self._topic = self._subscribe(self.on_cloud)

    def _drop_if_idle(self) -> None:
        with self._sub_lock:
            idle = time.monotonic() - self._wanted > self.config.cloud_idle
            if self._waiters > 0 or not idle or self._topic is None:
                return
            topic, self._topic = self._topic, None
            topic.unsubscribe()  # under the lock: it drops every listener of the topic's name

    def _wait(self, after: float, timeout: float, deadline: float):
        with self._lock:
            while self._cloud is None or not self._cloud[1] > after:
                left = deadline - time.monotonic()
                if left <= 0:
                    state = "connected" if self._connected() else "not connected"
                    topic = self.config.cloud_topic
                    raise StaleData(
                        f"no {topic} frame stamped after {after:.3f} within {timeout} s ({state})"
                    )
                self._changed.wait(left)
            raw, stamp = self._cloud
            cached = self._decoded
        if cached is not None and cached[0] is raw:
            return cached[1]
        try:
            c = pointcloud2.decode(raw)
        except ValueError as e:
            raise StaleData(f"{self.config.cloud_topic}: undecodable PointCloud2: {e}") from e
        colors = c.colors if c.colors is not None else np.zeros_like(c.points)
        out = (c.points, colors, c.valid, stamp)
        with self._lock:
            if self._cloud is not None and self._cloud[0] is raw:
                self._decoded = (raw, out)
        return out

    def on_cloud(self, msg: dict) -> None:
        """roslibpy's callback: keeps the newest frame and its local stamp."""
        arrival = time.monotonic()
        try:
            stamp = self._stamp(msg, arrival)
        except (KeyError, TypeError, ValueError) as e:
            self._on_bad("point cloud", e)
            return
        with self._lock:
            self._cloud = (msg, stamp)
            self._changed.notify_all()
