"""The bridge's periodic publishers: the arm's state, the camera's clouds and the arm's tf.

    pubs = Publishers(threads, topics, transforms=None, static_transforms=())
    loops = [pubs.state_loop(), pubs.cloud_loop(), pubs.tf_loop()]     # tasks beside the handlers
    await pubs.offer_static_tf(stream)                                  # a new /tf_static subscriber

- ``state_loop``: ``joint_states_topic``, ``wrench_topic`` and ``protective_stop_topic`` every
  ``1 / state_rate`` s while someone subscribes to any of them (read together on the arm thread,
  never bursting to catch up after a slow read);
- ``cloud_loop``: while someone subscribes to ``cloud_topic``, and only then, asks
  ``driver.cloud(after=<last frame's stamp>)`` on the camera thread at most ``cloud_rate`` times a
  second and publishes each new frame once (encoded there, off the loop, once per compression);
- ``tf_loop``: ``tf_topic`` at ``tf_rate`` (``transforms(joints)`` at the arm's joint state,
  stamped as the joint state); ``offer_static_tf`` sends ``tf_static_topic`` to each new subscriber
  (latched, as tf2's static broadcaster does).

A driver error is counted (``DriverThreads.driver_error``) and that tick skipped; every loop runs
until cancelled.
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import Callable
from typing import Any

import numpy as np

from hw.ros import pointcloud2
from hw.ros.driver_threads import DriverThreads
from hw.ros.streams import Outgoing, Stream, Topics
from hw.ros.tf import matrix_to_transform
from robots.interface import StaleData

__all__ = ["Publishers", "protective_stop_msg"]


def protective_stop_msg(config, stop: bool) -> dict:
    """The protective stop as ``protective_stop_type`` (``protective_stop_field``: a bool, or
    ``protective_stop_ok[0]`` / ``protective_stop_code`` where ok values are configured)."""
    c = config
    value: Any = (
        stop if not c.protective_stop_ok else (c.protective_stop_code if stop else c.protective_stop_ok[0])
    )
    *parents, leaf = c.protective_stop_field.split(".")
    msg: dict = {}
    node = msg
    for p in parents:
        node = node.setdefault(p, {})
    node[leaf] = value
    return msg


class Publishers:
    """The periodic publishers of one bridge (module docstring)."""

    def __init__(self, threads: DriverThreads, topics: Topics, transforms: Callable | None = None,
                 static_transforms=()):  # fmt: skip
        self.threads, self.topics = threads, topics
        self.config, self.driver = threads.config, threads.driver
        self.transforms = transforms  # joints -> [(parent, child, (4, 4))]: the moving links of /tf
        self.static_transforms = list(static_transforms)  # [(parent, child, (4, 4))]: /tf_static

    def loops(self) -> list:
        """The coroutines to run as tasks: state, cloud and tf."""
        return [self.state_loop(), self.cloud_loop(), self.tf_loop()]

    # ---- state

    def read_state(self):
        """On the arm thread: ``(joint_state(), wrench(), protective_stop(), clocks())`` read together."""
        d = self.driver
        return d.joint_state(), d.wrench(), bool(d.protective_stop()), self.threads.clocks()

    def publish_state(self, joints, tj, wrench, tw, stop: bool, clocks) -> None:
        """Publishes one joint state, wrench and protective stop read together."""
        c, header = self.config, self.threads.header
        j = np.asarray(joints, np.float64).reshape(-1)
        w = np.asarray(wrench, np.float64).reshape(6)
        self.topics.publish(c.joint_states_topic, {
            "header": header("js", c.base_frame, float(tj), clocks),
            "name": list(c.joint_names), "position": j, "velocity": [], "effort": [],
        })  # fmt: skip
        vec = [{"x": float(v[0]), "y": float(v[1]), "z": float(v[2])} for v in (w[:3], w[3:])]
        self.topics.publish(c.wrench_topic, {
            "header": header("w", c.wrench_frame, float(tw), clocks),
            "wrench": {"force": vec[0], "torque": vec[1]},
        })  # fmt: skip
        self.topics.publish(c.protective_stop_topic, protective_stop_msg(c, stop))

    async def state_loop(self) -> None:
        """Publishes the arm's state every ``1 / state_rate`` s while someone subscribes to it."""
        c, t = self.config, self.topics
        period = 1.0 / c.state_rate
        loop = self.threads.loop
        next_t = loop.time()
        while True:
            if (
                t.wanted(c.joint_states_topic)
                or t.wanted(c.wrench_topic)
                or t.wanted(c.protective_stop_topic)
            ):
                try:
                    (joints, tj), (wrench, tw), stop, clocks = await self.threads.on_arm(self.read_state)
                except Exception as e:  # a driver hiccup must not end the stream
                    self.threads.driver_error("joint_state/wrench/protective_stop", e)
                else:
                    self.publish_state(joints, tj, wrench, tw, stop, clocks)
            next_t += period
            now = loop.time()
            if next_t < now - period:  # fell behind (slow driver): do not burst to catch up
                next_t = now
            await asyncio.sleep(max(0.0, next_t - now))

    # ---- clouds

    def take_cloud(self, after: float, compressions: set[str]) -> tuple[Outgoing, float] | None:
        """On the camera thread: the driver's next frame, encoded for ``compressions``, or None."""
        try:
            points, colors, valid, stamp = self.driver.cloud(after)
        except StaleData:
            return None
        clocks = self.threads.clocks()
        if not float(stamp) > after:
            return None
        c = self.config
        msg = pointcloud2.encode(
            points, colors, valid, frame_id=c.camera_frame, stamp=self.threads.stamp(float(stamp), clocks),
            ros_version=self.threads.dialect.version, seq=self.threads.next_seq("cloud"), binary=True,
        )  # fmt: skip
        out = Outgoing(c.cloud_topic, msg)
        for comp in compressions:  # encode here, off the websocket loop
            out.encoded(comp)
        return out, float(stamp)

    async def cloud_loop(self) -> None:
        """Publishes each new camera frame once while someone subscribes to the camera, asking the
        driver (camera thread) at most ``cloud_rate`` times a second."""
        c, loop = self.config, self.threads.loop
        period = 1.0 / c.cloud_rate
        last = -math.inf
        while True:
            t0 = loop.time()
            if self.topics.wanted(c.cloud_topic):
                comps = self.topics.compressions(c.cloud_topic)
                try:
                    got = await self.threads.on_camera(self.take_cloud, last, comps)
                except Exception as e:
                    self.threads.driver_error("cloud", e)
                    got = None
                if got is not None:
                    out, last = got
                    self.topics.publish(c.cloud_topic, out)
            await asyncio.sleep(max(0.0, period - (loop.time() - t0)))

    # ---- /tf

    def tf_msg(self, items, stamp_key: str, t: float, clocks) -> dict:
        """A ``tf2_msgs/TFMessage`` of ``[(parent, child, (4, 4))]`` stamped at driver time ``t``."""
        header = self.threads.header
        return {
            "transforms": [
                {"header": header(stamp_key, parent, t, clocks), "child_frame_id": child,
                 "transform": matrix_to_transform(m)}
                for parent, child, m in items
            ]
        }  # fmt: skip

    def read_tf(self):
        """On the arm thread: the moving transforms at the joint state, its stamp and the clocks."""
        joints, t = self.driver.joint_state()
        return self.transforms(np.asarray(joints, np.float64)), float(t), self.threads.clocks()

    async def tf_loop(self) -> None:
        """Publishes ``tf_topic`` at ``tf_rate`` while someone subscribes (and ``transforms`` is set)."""
        c, loop = self.config, self.threads.loop
        period = 1.0 / c.tf_rate
        while True:
            t0 = loop.time()
            if self.transforms is not None and self.topics.wanted(c.tf_topic):
                try:
                    items, t, clocks = await self.threads.on_arm(self.read_tf)
                except Exception as e:
                    self.threads.driver_error("tf", e)
                else:
                    self.topics.publish(c.tf_topic, self.tf_msg(items, "tf", t, clocks))
            await asyncio.sleep(max(0.0, period - (loop.time() - t0)))

    async def offer_static_tf(self, stream: Stream) -> None:
        """Sends ``/tf_static`` to a new subscriber (latched, as tf2's static broadcaster does)."""
        if not self.static_transforms:
            return
        clocks = await self.threads.on_arm(self.threads.clocks)
        msg = self.tf_msg(self.static_transforms, "tf_static", clocks[1], clocks)
        stream.offer(Outgoing(self.config.tf_static_topic, msg))
