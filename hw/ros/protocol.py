"""The rosbridge v2 protocol serving a ``robots.interface.Driver``: ``Bridge`` (no sockets of its own).

    bridge = Bridge(driver, config)        # the driver's topics and services, the protocol's operations
    await bridge.handler(ws)               # one client: ws is async-iterable (its frames) and has send()

``hw.ros.server`` runs a ``Bridge`` behind a websocket server in its own thread (``serve``, the
``miil bridge`` command); this module is what the server says to each client.

What it serves (names and types from ``hw.ros.settings.RosConfig``):

- publishes ``/joint_states`` (sensor_msgs/JointState), ``/ft_sensor/wrench``
  (geometry_msgs/WrenchStamped) and ``/robot/protective_stop`` (std_msgs/Bool), each at
  ``state_rate`` (50 Hz by default: what two CPU cores sustain beside the client and a simulator);
- publishes ``/camera/depth/points`` (sensor_msgs/PointCloud2, ``hw.ros.pointcloud2`` layout):
  while someone subscribes, and only then, the camera thread asks ``driver.cloud(after=<last
  frame's stamp>)`` at most ``cloud_rate`` (5) times a second and publishes each new frame once. A
  driver whose camera takes a frame after each motion settles therefore publishes after each
  motion; one that renders on demand (``sims.physics.driver.SimDriver``) publishes at
  ``cloud_rate``. ``hw.ros.client.RosDriver`` subscribes only while it waits for clouds, so the
  simulator renders only then;
- subscribes ``/arm_controller/joint_trajectory`` (trajectory_msgs/JointTrajectory) ->
  ``driver.send_trajectory(joints, times)``. ``joint_names`` may be any order of the configured
  names; ``time_from_start`` is read in ROS 1 or ROS 2 spelling; ``header.stamp`` is ignored (the
  trajectory starts when it arrives). A refused or out-of-schema trajectory gets an error ``status``;
- serves ``/robot/stop`` and ``/robot/recover`` (std_srvs/Trigger) -> ``driver.stop()`` /
  ``driver.recover()``: ``success`` false with the error's text if the driver raises, and
  ``result`` false if it does not answer within ``service_timeout``;
- serves the ``rosapi`` calls ``/rosapi/topics``, ``/rosapi/topic_type``, ``/rosapi/services``,
  ``/rosapi/service_type`` and ``/rosapi/get_time`` (roslibpy 2.1 calls none of them on
  ``run()``; they are there for ``Ros.get_topics()`` and the like).

Protocol operations implemented (rosbridge v2, ROSBRIDGE_PROTOCOL.md):

- ``advertise``, ``unadvertise``, ``publish`` (client topics are fanned out to the other
  subscribers; a publish needs an ``advertise`` first, except on the bridge's own subscribed topics);
- ``subscribe`` with ``id``, ``type``, ``throttle_rate`` (ms between messages), ``queue_length``
  (0: only the newest message waits; N: up to N wait, the oldest dropped) and ``compression``
  ``"none"`` (JSON text frames) or ``"cbor"`` (binary CBOR frames, numeric arrays as RFC 8746
  typed arrays, ``uint8[]`` as byte strings); ``"png"`` and ``"cbor-raw"`` are answered with a
  warning and sent as ``"none"``. Several subscriptions of one client to one topic share one
  stream (lowest throttle, longest queue), as in rosbridge;
- ``unsubscribe`` (one ``id``, or all of the client's subscriptions to the topic);
- ``call_service`` -> ``service_response`` (``id``, ``service``, ``values``, ``result``);
- ``fragment`` (client messages split in fragments are reassembled);
- ``set_level`` and ``status`` (levels ``error`` (default), ``warning``, ``info``, ``none``).

Client messages may be JSON text or CBOR binary frames. Anything malformed (not JSON/CBOR, not an
object, no ``op``, a missing or ill-typed field, an unknown op or service, a message that does not
fit its topic's type) is answered with an error ``status`` carrying the message's ``id``; the
connection and the server go on. Not implemented (error ``status``): ``auth``,
``advertise_service`` / ``unadvertise_service`` (client-side service servers), the action
operations, PNG compression, and fragmenting outgoing messages (``fragment_size`` is ignored);
``latch`` is accepted and ignored. A frame larger than ``max_message_bytes`` (4 MiB) is not read:
it is answered with an error ``status`` (with the message's ``id`` when a JSON frame shows one) and
the connection goes on; reading it would hold the loop past the keepalive (a 10^5-point trajectory,
22 MB of JSON, took seconds) and the client would be dropped without a word. Only a frame larger
than ``FRAME_LIMIT_BYTES`` (64 MiB) ends its connection (websocket close 1009, "message too big").

Threads: the bridge runs on an asyncio loop (``hw.ros.server`` gives it its own thread), and the
``Bridge`` methods run on that loop unless said otherwise. Driver calls never run on the loop:
``joint_state``, ``wrench``, ``protective_stop``, ``send_trajectory``, ``stop`` and ``recover``
(and ``now`` beside them) run one at a time on one "arm" thread; ``cloud`` runs on its own
"camera" thread (it may block while a frame is taken), so the driver must allow ``cloud`` (and
``now``) concurrently with the rest.

Stamps: with ``stamp_clock = "wall"`` (default) a header stamp is ROS-style wall time: the
``time.time()`` at which the bridge read the value, minus the value's age on the driver's clock
(``driver.now() - stamp``). A simulator that runs slower or faster than real time, or stalls,
thus still gives stamps that advance with the wall clock and tell how old a reading is. With
``"driver"`` a stamp is the driver's own time unchanged (simulated seconds for the simulator).
``hw.ros.client.RosDriver`` maps either to its own clock (its module docstring says how).

Frames are encoded and decoded by ``hw.ros.codec`` (``PointCloud2`` by ``hw.ros.pointcloud2``),
each published message once per compression however many clients receive it.
"""

from __future__ import annotations

import asyncio
import collections
import concurrent.futures
import json
import logging
import math
import re
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from hw.ros import actions, pointcloud2
from hw.ros.actions import Goal
from hw.ros.codec import HAS_CBOR, ProtocolError, decode_cbor, encode_cbor, encode_json, parse_trajectory
from hw.ros.settings import RosConfig
from hw.ros.tf import matrix_to_transform
from robots.interface import Driver, StaleData

__all__ = ["FRAME_LIMIT_BYTES", "OPS", "Bridge", "top_level_fields", "top_level_id"]

LOGGER = logging.getLogger(__name__)

OPS = (
    "advertise",
    "unadvertise",
    "publish",
    "subscribe",
    "unsubscribe",
    "call_service",
    "service_response",
    "fragment",
    "set_level",
    "status",
    "send_action_goal",
    "cancel_action_goal",
)
_UNSUPPORTED_OPS = (
    "auth",
    "advertise_service",
    "unadvertise_service",
    "advertise_action",
    "unadvertise_action",
    "action_feedback",
    "action_result",
    "png",
)
_LEVELS = {"none": 0, "error": 1, "warning": 2, "info": 3}


def _field(msg: dict, key: str, kind: type | tuple, required: bool = True, default: Any = None) -> Any:
    if key not in msg or msg[key] is None:
        if required:
            raise ProtocolError(f"'{msg.get('op')}' needs a '{key}' field")
        return default
    v = msg[key]
    if isinstance(v, bool) and bool not in (kind if isinstance(kind, tuple) else (kind,)):
        raise ProtocolError(f"'{key}' must be {_kind_name(kind)}, got {v!r}")
    if not isinstance(v, kind):
        raise ProtocolError(f"'{key}' must be {_kind_name(kind)}, got {type(v).__name__}")
    return v


def _kind_name(kind) -> str:
    kinds = kind if isinstance(kind, tuple) else (kind,)
    return " or ".join(k.__name__ for k in kinds)


class _Outgoing:
    """One published message, encoded at most once per compression (shared by all subscribers)."""

    __slots__ = ("topic", "msg", "_cache", "_lock")

    def __init__(self, topic: str, msg: dict):
        self.topic, self.msg = topic, msg
        self._cache: dict[str, str | bytes] = {}
        self._lock = threading.Lock()

    def encoded(self, compression: str) -> str | bytes:
        """The publish envelope of this message as a frame: CBOR bytes for ``"cbor"``, JSON text
        otherwise; encoded on the first call per compression and cached (thread-safe: the camera
        thread encodes clouds ahead of the loop).
        """
        with self._lock:
            out = self._cache.get(compression)
            if out is None:
                envelope = {"op": "publish", "topic": self.topic, "msg": self.msg}
                out = encode_cbor(envelope) if compression == "cbor" else encode_json(envelope)
                self._cache[compression] = out
            return out


class _Stream:
    """One client's subscription(s) to one topic: a bounded queue drained by one task."""

    def __init__(self, client: _Client, topic: str):
        self.client, self.topic = client, topic
        self.ids: dict[str, tuple[int, int]] = {}  # subscription id -> (throttle_rate ms, queue_length)
        self.type: str | None = None
        self.compression = "none"
        self.queue: collections.deque = collections.deque(maxlen=1)
        self.wake = asyncio.Event()
        self.task = asyncio.get_running_loop().create_task(self._run())

    @property
    def throttle(self) -> float:
        """Seconds to wait after each message sent: the lowest ``throttle_rate`` (ms) of its subscriptions."""
        return min(r for r, _ in self.ids.values()) / 1000.0 if self.ids else 0.0

    def retune(self) -> None:
        """Resizes the queue to the longest ``queue_length`` of its subscriptions (at least 1), keeping
        the newest messages waiting.
        """
        n = max((q for _, q in self.ids.values()), default=0)
        if self.queue.maxlen != max(1, n):
            self.queue = collections.deque(self.queue, maxlen=max(1, n))

    def offer(self, out: _Outgoing) -> None:
        """Queues ``out`` for this client (the oldest waiting message goes if the queue is full)."""
        self.queue.append(out)  # full: the oldest goes
        self.wake.set()

    async def _run(self) -> None:
        while True:
            await self.wake.wait()
            self.wake.clear()
            while self.queue:
                out = self.queue.popleft()
                try:
                    data = out.encoded(self.compression)
                except Exception as e:  # e.g. a client's message that CBOR cannot hold: skip it, go on
                    LOGGER.warning("cannot encode a %s message as %s: %s", self.topic, self.compression, e)
                    continue
                await self.client.send(data)
                if self.throttle > 0:
                    await asyncio.sleep(self.throttle)


FRAME_LIMIT_BYTES = 64 * 1024 * 1024  # a frame this large closes its connection (the websocket's max_size)
_FIELD = re.compile(r'"(id|op|action)"\s*:\s*("(?:[^"\\]|\\.)*"|-?\d+)')


def top_level_fields(raw: str | bytes) -> dict:
    """The top-level ``id``, ``op`` and ``action`` of a JSON frame, found without parsing it (a
    frame too large to read): each key's first ``"key": value`` at depth 1 among the first 16
    matches (braces counted, not strings). Binary (CBOR) frames: ``{}``."""
    found: dict = {}
    if not isinstance(raw, str):
        return found
    for n, m in enumerate(_FIELD.finditer(raw)):
        if n == 16 or len(found) == 3:
            break
        key = m.group(1)
        if key in found or raw.count("{", 0, m.start()) - raw.count("}", 0, m.start()) != 1:
            continue
        try:
            found[key] = json.loads(m.group(2))
        except ValueError:
            continue
    return found


def top_level_id(raw: str | bytes) -> Any:
    """The top-level ``id`` of a JSON frame without parsing it (``top_level_fields``), or None."""
    return top_level_fields(raw).get("id")


class _Client:
    """One websocket client: its status level, its streams by topic, the topics it advertised, the
    fragments of its messages still being reassembled, and the tasks it spawned.
    """

    def __init__(self, bridge: Bridge, ws):
        self.bridge, self.ws = bridge, ws
        self.level = "error"
        self.streams: dict[str, _Stream] = {}
        self.advertised: dict[str, str] = {}  # topic -> type
        self.fragments: dict[Any, dict[int, str]] = {}
        self.tasks: set[asyncio.Task] = set()
        self.send_lock = asyncio.Lock()
        self.closed = False
        self.heartbeat: float | None = None  # loop time of its last heartbeat or command; None: sent none
        self.heartbeat_stopped = False  # the arm was stopped for this silence already

    async def send(self, data: str | bytes) -> None:
        """Sends one frame (text or binary), one at a time; after a failed send the client is closed
        and further sends are dropped (the handler cleans up).
        """
        if self.closed:
            return
        try:
            async with self.send_lock:
                await self.ws.send(data)
        except Exception:  # the connection went away; the handler cleans up
            self.closed = True

    async def status(self, level: str, msg: str, id_: Any = None) -> None:
        """Sends a ``status`` message (``level`` one of ``error``, ``warning``, ``info``) with the
        request's ``id`` if given, unless the client's ``set_level`` filters that level out.
        """
        if _LEVELS[level] > _LEVELS[self.level]:
            return
        out = {"op": "status", "level": level, "msg": msg}
        if id_ is not None:
            out["id"] = id_
        await self.send(encode_json(out))

    def spawn(self, coro) -> None:
        """Runs ``coro`` as a task of this client (cancelled when the client closes)."""
        task = asyncio.get_running_loop().create_task(coro)
        self.tasks.add(task)
        task.add_done_callback(self.tasks.discard)

    def close(self) -> None:
        """Marks the client closed, ends its streams and cancels its tasks; idempotent."""
        self.closed = True
        for stream in self.streams.values():
            stream.task.cancel()
            self.bridge.streams[stream.topic].discard(stream)
        self.streams.clear()
        for task in list(self.tasks):
            task.cancel()


class Bridge:
    """The rosbridge v2 protocol for one ``driver`` (connected; the bridge neither connects nor
    closes it) with the names, rates and timeouts of ``config`` (module docstring).

    ``handler(ws)`` serves one client; ``state_loop()`` and ``cloud_loop()`` are the periodic
    publishers, run as tasks beside the handlers; ``loop`` must be set to the running event loop
    before any of them runs. Driver calls go to two one-thread executors, ``arm`` and ``camera``,
    which the owner shuts down (``hw.ros.server.BridgeHandle.stop``).

    Args:
      driver: the ``robots.interface.Driver`` served.
      config: a ``hw.ros.settings.RosConfig``.
    """

    def __init__(self, driver: Driver, config: RosConfig, transforms: Callable | None = None,
                 static_transforms=()):  # fmt: skip
        self.driver, self.config = driver, config
        self.transforms = transforms  # joints -> [(parent, child, (4, 4))]: the moving links of /tf
        self.static_transforms = list(static_transforms)  # [(parent, child, (4, 4))]: /tf_static
        c = config
        self.published = {  # topics the bridge publishes -> type
            c.joint_states_topic: c.joint_states_type,
            c.wrench_topic: c.wrench_type,
            c.protective_stop_topic: c.protective_stop_type,
            c.cloud_topic: c.cloud_type,
        }
        self.subscribed = {c.trajectory_topic: c.trajectory_type}  # topics the bridge takes
        if c.heartbeat_topic:
            self.subscribed[c.heartbeat_topic] = c.heartbeat_type
        self.motion_until = -math.inf  # loop time by which the commander's last motion has ended
        if transforms is not None or self.static_transforms:
            self.published[c.tf_topic] = c.tf_type
            self.published[c.tf_static_topic] = c.tf_type
        # Action servers: name -> kind ("trajectory", "recover"); ROS 1 serves them as topics.
        self.actions: dict[str, str] = {c.trajectory_action: "trajectory"}
        self.action_types = {c.trajectory_action: c.trajectory_action_type}
        if c.recover_action:
            self.actions[c.recover_action] = "recover"
            self.action_types[c.recover_action] = c.recover_action_type
        self.action_topics: dict[str, tuple[str, str]] = {}  # ROS 1 goal/cancel topic -> (action, which)
        if c.ros_version == 1:
            for name, type_ in self.action_types.items():
                for which, (topic, ttype) in actions.action_topics(name, type_).items():
                    if which in ("goal", "cancel"):
                        self.subscribed[topic] = ttype
                        self.action_topics[topic] = (name, which)
                    else:
                        self.published[topic] = ttype
        self.goals: dict[tuple[str, str], Goal] = {}  # (action, goal id) -> goal, finished ones for a while
        self.active: Goal | None = None  # the trajectory goal the arm follows now
        self.services: dict[str, tuple[str, Callable]] = {
            **({c.stop_service: (c.service_type, self._srv_stop)} if c.stop_service else {}),
            **({c.recover_service: (c.service_type, self._srv_recover)} if c.recover_service else {}),
            **{name: (c.service_type, self._srv_ok) for name in c.recover_then},
            "/rosapi/topics": ("rosapi/Topics", self._srv_topics),
            "/rosapi/topic_type": ("rosapi/TopicType", self._srv_topic_type),
            "/rosapi/services": ("rosapi/Services", self._srv_services),
            "/rosapi/service_type": ("rosapi/ServiceType", self._srv_service_type),
            "/rosapi/get_time": ("rosapi/GetTime", self._srv_get_time),
        }
        self.clients: set[_Client] = set()
        self.commander: _Client | None = None  # the client whose trajectory the arm last took
        self.streams: dict[str, set[_Stream]] = collections.defaultdict(set)
        self.arm = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="bridge-arm")
        self.camera = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="bridge-camera")
        self.seq = collections.Counter()
        self.errors: collections.Counter = collections.Counter()  # driver errors by kind, logged once each
        self.loop: asyncio.AbstractEventLoop | None = None

    # ---- helpers

    def clocks(self) -> tuple[float, float]:
        """``(time.time(), driver.now())`` read together (on the calling driver thread)."""
        return time.time(), float(self.driver.now())

    def stamp(self, t: float, clocks: tuple[float, float]) -> float:
        """A driver time as a header stamp: itself ("driver"), or wall time minus its age ("wall")."""
        if self.config.stamp_clock == "driver":
            return t
        wall, now = clocks
        return wall - (now - t)

    def header(self, key: str, frame_id: str, t: float, clocks: tuple[float, float]) -> dict:
        """A ``std_msgs/Header`` of ``frame_id`` for driver time ``t`` s: the stamp by ``stamp``, the
        ``seq`` counted per ``key`` (one counter per topic), ROS 1 or 2 spelling by ``ros_version``.
        """
        self.seq[key] += 1
        return pointcloud2.make_header(
            frame_id, self.stamp(t, clocks), self.config.ros_version, self.seq[key]
        )

    def topic_type(self, topic: str) -> str | None:
        """The type of ``topic``: the bridge's own published or subscribed topics first, then those
        a client advertised; None for an unknown topic.
        """
        if topic in self.published:
            return self.published[topic]
        if topic in self.subscribed:
            return self.subscribed[topic]
        for client in self.clients:
            if topic in client.advertised:
                return client.advertised[topic]
        return None

    def wanted(self, topic: str) -> bool:
        """Whether some client subscribes to ``topic`` now."""
        return bool(self.streams.get(topic))

    def publish(self, topic: str, msg: dict | _Outgoing) -> None:
        """Offers ``msg`` (a message dict, or an already built ``_Outgoing``) to every stream of
        ``topic``; it is encoded once per compression, by the first stream that sends it.
        """
        out = msg if isinstance(msg, _Outgoing) else _Outgoing(topic, msg)
        for stream in list(self.streams.get(topic, ())):
            stream.offer(out)

    async def on_arm(self, fn, *args):
        """``fn(*args)`` on the arm thread, awaited: every driver call but ``cloud`` goes this way."""
        return await self.loop.run_in_executor(self.arm, fn, *args)

    def driver_error(self, where: str, e: Exception) -> None:
        """Counts a driver failure in ``where`` by its type; logs the first of each kind only."""
        key = (where, type(e).__name__)
        self.errors[key] += 1
        if self.errors[key] == 1:
            LOGGER.warning(
                "driver.%s failed (%s: %s); further such errors are counted, not logged", where, *key[1:], e
            )

    # ---- periodic publishers

    def read_state(self):
        """On the arm thread: ``(joint_state(), wrench(), protective_stop(), clocks())`` read together."""
        d = self.driver
        return d.joint_state(), d.wrench(), bool(d.protective_stop()), self.clocks()

    async def state_loop(self) -> None:
        """Publishes the joint state, the wrench and the protective stop every ``1 / state_rate`` s
        while someone subscribes to any of them (never bursting to catch up after a slow read).
        A driver error is counted and that tick skipped; the loop runs until cancelled.
        """
        c = self.config
        period = 1.0 / c.state_rate
        names = list(c.joint_names)
        next_t = self.loop.time()
        while True:
            if (
                self.wanted(c.joint_states_topic)
                or self.wanted(c.wrench_topic)
                or self.wanted(c.protective_stop_topic)
            ):
                try:
                    (joints, tj), (wrench, tw), stop, clocks = await self.on_arm(self.read_state)
                except Exception as e:  # a driver hiccup must not end the stream
                    self.driver_error("joint_state/wrench/protective_stop", e)
                else:
                    j = np.asarray(joints, np.float64).reshape(-1)
                    w = np.asarray(wrench, np.float64).reshape(6)
                    self.publish(
                        c.joint_states_topic,
                        {
                            "header": self.header("js", c.base_frame, float(tj), clocks),
                            "name": names,
                            "position": j,
                            "velocity": [],
                            "effort": [],
                        },
                    )
                    vec = [{"x": float(v[0]), "y": float(v[1]), "z": float(v[2])} for v in (w[:3], w[3:])]
                    self.publish(
                        c.wrench_topic,
                        {
                            "header": self.header("w", c.wrench_frame, float(tw), clocks),
                            "wrench": {"force": vec[0], "torque": vec[1]},
                        },
                    )
                    self.publish(c.protective_stop_topic, self.protective_stop_msg(stop))
            next_t += period
            now = self.loop.time()
            if next_t < now - period:  # fell behind (slow driver): do not burst to catch up
                next_t = now
            await asyncio.sleep(max(0.0, next_t - now))

    def take_cloud(self, after: float, compressions: set[str]) -> tuple[_Outgoing, float] | None:
        """On the camera thread: the driver's next frame, encoded for ``compressions``, or None."""
        try:
            points, colors, valid, stamp = self.driver.cloud(after)
        except StaleData:
            return None
        clocks = self.clocks()
        if not float(stamp) > after:
            return None
        c = self.config
        self.seq["cloud"] += 1
        msg = pointcloud2.encode(
            points,
            colors,
            valid,
            frame_id=c.camera_frame,
            stamp=self.stamp(float(stamp), clocks),
            ros_version=c.ros_version,
            seq=self.seq["cloud"],
            binary=True,
        )
        out = _Outgoing(c.cloud_topic, msg)
        for comp in compressions:  # encode here, off the websocket loop
            out.encoded(comp)
        return out, float(stamp)

    async def cloud_loop(self) -> None:
        """Publishes each new camera frame once while someone subscribes to the camera, asking the
        driver (camera thread) at most ``cloud_rate`` times a second; runs until cancelled.
        """
        c = self.config
        period = 1.0 / c.cloud_rate
        last = -math.inf
        while True:
            t0 = self.loop.time()
            if self.wanted(c.cloud_topic):
                comps = {s.compression for s in self.streams[c.cloud_topic]}
                try:
                    got = await self.loop.run_in_executor(self.camera, self.take_cloud, last, comps)
                except Exception as e:
                    self.driver_error("cloud", e)
                    got = None
                if got is not None:
                    out, last = got
                    self.publish(c.cloud_topic, out)
            await asyncio.sleep(max(0.0, period - (self.loop.time() - t0)))

    def protective_stop_msg(self, stop: bool) -> dict:
        """The protective stop as ``protective_stop_type`` (``protective_stop_field``: a bool, or
        ``protective_stop_ok[0]`` / ``protective_stop_code`` where ok values are configured)."""
        c = self.config
        value: Any = (
            stop
            if not c.protective_stop_ok
            else (c.protective_stop_code if stop else c.protective_stop_ok[0])
        )
        *parents, leaf = c.protective_stop_field.split(".")
        msg: dict = {}
        node = msg
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = value
        return msg

    # ---- /tf

    def tf_msg(self, items, stamp_key: str, t: float, clocks) -> dict:
        """A ``tf2_msgs/TFMessage`` of ``[(parent, child, (4, 4))]`` stamped at driver time ``t``."""
        return {
            "transforms": [
                {
                    "header": self.header(stamp_key, parent, t, clocks),
                    "child_frame_id": child,
                    "transform": matrix_to_transform(m),
                }
                for parent, child, m in items
            ]
        }

    def read_tf(self):
        """On the arm thread: the moving transforms at the joint state, its stamp and the clocks."""
        joints, t = self.driver.joint_state()
        return self.transforms(np.asarray(joints, np.float64)), float(t), self.clocks()

    async def tf_loop(self) -> None:
        """Publishes ``tf_topic`` at ``tf_rate`` while someone subscribes (the links of ``transforms``
        at the arm's joint state, stamped as the joint state); runs until cancelled."""
        c = self.config
        period = 1.0 / c.tf_rate
        while True:
            t0 = self.loop.time()
            if self.transforms is not None and self.wanted(c.tf_topic):
                try:
                    items, t, clocks = await self.on_arm(self.read_tf)
                except Exception as e:
                    self.driver_error("tf", e)
                else:
                    self.publish(c.tf_topic, self.tf_msg(items, "tf", t, clocks))
            await asyncio.sleep(max(0.0, period - (self.loop.time() - t0)))

    async def offer_static_tf(self, stream: _Stream) -> None:
        """Sends ``/tf_static`` to a new subscriber (latched, as tf2's static broadcaster does)."""
        clocks = await self.on_arm(self.clocks)
        msg = self.tf_msg(self.static_transforms, "tf_static", clocks[1], clocks)
        stream.offer(_Outgoing(self.config.tf_static_topic, msg))

    # ---- actions

    def goal_result(self, goal: Goal) -> None:
        """Sends ``goal``'s (terminal) result: ROS 1 on ``<action>/result`` (and the status list at
        once), ROS 2 as an ``action_result`` to the client that sent it."""
        c = self.config
        values = actions.result_values(goal)
        LOGGER.info("goal %s of %s: %s %s", goal.goal_id, goal.action, goal.status, goal.text)
        if c.ros_version == 1:
            clocks = self.clocks()
            self.publish(f"{goal.action}/result", {
                "header": self.header("result", "", clocks[1], clocks),
                "status": actions.goal_status_msg(goal),
                "result": values,
            })  # fmt: skip
            self.publish_status(goal.action)
            return
        out = {
            "op": "action_result",
            "id": goal.goal_id,
            "action": goal.action,
            "values": values,
            "status": actions.status_code(goal, 2),
            "result": goal.status not in ("REJECTED",),
        }
        goal.client.spawn(goal.client.send(encode_json(out)))

    def publish_status(self, action: str) -> None:
        """ROS 1: ``<action>/status``, the goals of ``action`` (finished ones for ``TERMINAL_KEEP_S``)."""
        topic = f"{action}/status"
        if not self.wanted(topic):
            return
        clocks = self.clocks()
        goals = [g for (a, _), g in self.goals.items() if a == action]
        self.publish(topic, {
            "header": self.header("status", "", clocks[1], clocks),
            "status_list": [actions.goal_status_msg(g) for g in goals],
        })  # fmt: skip

    def end_goal(self, goal: Goal, status: str, code: int = 0, text: str = "") -> None:
        """Ends ``goal`` (once) and sends its result; the arm is no longer following it."""
        if goal.done:
            return
        actions.end(goal, status, code, text)
        if self.active is goal:
            self.active = None
        self.goal_result(goal)

    async def take_goal(self, client: _Client, action: str, goal_id: str, body: Any, stamp: dict,
                        feedback: bool = True) -> None:  # fmt: skip
        """A goal for ``action``: parsed, checked and sent to the driver (module ``hw.ros.actions``)."""
        kind = self.actions[action]
        goal = Goal(action=action, kind=kind, goal_id=goal_id, client=client, stamp=stamp, feedback=feedback)
        self.goals[(action, goal_id)] = goal
        if kind == "recover":
            goal.status = "ACTIVE"
            try:
                await asyncio.wait_for(self.on_arm(self.driver.recover), self.config.recover_timeout)
            except Exception as e:
                self.end_goal(goal, "ABORTED", 0, f"recover failed: {type(e).__name__}: {e}")
            else:
                self.end_goal(goal, "SUCCEEDED")
            return
        try:
            actions.parse_trajectory_goal(goal, body, self.config)
        except ProtocolError as e:
            self.end_goal(goal, "REJECTED", actions.rejection_code(e), str(e))
            return

        def go():
            self.driver.send_trajectory(goal.joints, goal.times)
            return float(self.driver.now())

        try:
            goal.start = await self.on_arm(go)
        except Exception as e:
            self.end_goal(goal, "REJECTED", -1, f"send_trajectory refused: {type(e).__name__}: {e}")
            return
        previous, self.active = self.active, goal
        if previous is not None:
            self.end_goal(previous, "PREEMPTED", 0, "preempted by a new goal")
        goal.status = "ACTIVE"
        self.commander = client
        self.commanded(client, float(goal.times[-1]))
        if self.config.ros_version == 1:
            self.publish_status(action)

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
                await self.on_arm(self.driver.stop)
            except Exception as e:  # noqa: BLE001 (the goal ends anyway; the stop is logged)
                self.driver_error("stop", e)
        for g in hit:
            self.end_goal(g, "PREEMPTED" if g.status == "ACTIVE" else "RECALLED", 0, "canceled by the client")
        return len(hit)

    def abort_goal(self, error_code: int = -4, error_string: str = "aborted by the controller",
                   timeout: float = 5.0) -> bool:  # fmt: skip
        """Test hook, from any thread: the controller gives up the active trajectory goal (the arm
        stops; the goal ends aborted with ``error_code`` and ``error_string``). False if none runs."""

        async def run():
            goal = self.active
            if goal is None:
                return False
            await self.on_arm(self.driver.stop)
            self.end_goal(goal, "ABORTED", error_code, error_string)
            return True

        return asyncio.run_coroutine_threadsafe(run(), self.loop).result(timeout)

    def read_goal_state(self):
        """On the arm thread: ``(joints, protective_stop, now, clocks)`` for the goal monitor."""
        joints, _ = self.driver.joint_state()
        clocks = self.clocks()
        return np.asarray(joints, np.float64), bool(self.driver.protective_stop()), clocks[1], clocks

    async def action_loop(self) -> None:
        """Watches the active goal (module ``hw.ros.actions``) every 20 ms: feedback and the ROS 1
        status list at ``action_status_rate``, the end of the goal as soon as it comes; drops
        finished goals after ``TERMINAL_KEEP_S``. Runs until cancelled."""
        c = self.config
        every = 1.0 / c.action_status_rate
        last_status = -math.inf
        while True:
            await asyncio.sleep(0.02)
            goal = self.active
            now_loop = self.loop.time()
            if goal is not None:
                try:
                    q, stopped, now, clocks = await self.on_arm(self.read_goal_state)
                except Exception as e:
                    self.driver_error("joint_state (goal)", e)
                    continue
                if goal is not self.active:  # ended while we read
                    continue
                verdict = actions.check_progress(goal, q, now, stopped)
                if verdict is not None:
                    status, code, text = verdict
                    if status == "ABORTED" and not stopped:
                        try:
                            await self.on_arm(self.driver.stop)
                        except Exception as e:  # noqa: BLE001
                            self.driver_error("stop", e)
                    self.end_goal(goal, status, code, text)
                elif now_loop - goal.last_feedback >= every:
                    goal.last_feedback = now_loop
                    values = actions.feedback_values(
                        goal=goal, q=q, now=now, config=c, header=self.header("fb", c.base_frame, now, clocks)
                    )
                    self.send_feedback(goal, values, clocks)
            if now_loop - last_status >= every:
                last_status = now_loop
                cutoff = time.monotonic() - actions.TERMINAL_KEEP_S
                for key in [k for k, g in self.goals.items() if g.done and g.ended_at < cutoff]:
                    del self.goals[key]
                if c.ros_version == 1:
                    for name in self.actions:
                        self.publish_status(name)

    def send_feedback(self, goal: Goal, values: dict, clocks) -> None:
        """``values`` as the goal's feedback: ``<action>/feedback`` (ROS 1) or ``action_feedback``."""
        if self.config.ros_version == 1:
            self.publish(f"{goal.action}/feedback", {
                "header": self.header("feedback", "", clocks[1], clocks),
                "status": actions.goal_status_msg(goal),
                "feedback": values,
            })  # fmt: skip
        elif goal.feedback:
            out = {"op": "action_feedback", "id": goal.goal_id, "action": goal.action, "values": values}
            goal.client.spawn(goal.client.send(encode_json(out)))

    async def take_ros1_action_message(self, client: _Client, topic: str, body: dict) -> None:
        """A message on a ROS 1 action's ``goal`` or ``cancel`` topic."""
        action, which = self.action_topics[topic]
        if which == "cancel":
            gid = body.get("id", "")
            if not isinstance(gid, str):
                raise ProtocolError(f"{topic}: GoalID.id must be a string")
            await self.cancel_goals(action, gid)
            return
        goal_id = body.get("goal_id") if isinstance(body.get("goal_id"), dict) else {}
        gid = goal_id.get("id") or f"bridge-goal-{time.monotonic_ns()}"
        if not isinstance(gid, str):
            raise ProtocolError(f"{topic}: goal_id.id must be a string")
        stamp = goal_id.get("stamp") or pointcloud2.stamp_from_seconds(0.0, 1)
        await self.take_goal(client=client, action=action, goal_id=gid, body=body.get("goal"), stamp=stamp)

    async def op_send_action_goal(self, client: _Client, msg: dict) -> None:
        """``send_action_goal`` (ROS 2): a goal for one of the bridge's actions, answered by
        ``action_feedback`` (if ``feedback``) and one ``action_result`` with the request's ``id``.

        Raises:
          ProtocolError: a missing field, an unknown action (an ``action_result`` with ``result``
            false is sent first), or the bridge speaking ROS 1 (its actions are topics then).
        """
        action = _field(msg, "action", str)
        id_ = (
            msg.get("id")
            if isinstance(msg.get("id"), str)
            else f"send_action_goal:{action}:{time.monotonic_ns()}"
        )
        args = msg.get("args", {})
        if isinstance(args, list):
            args = args[0] if len(args) == 1 and isinstance(args[0], dict) else {}
        if self.config.ros_version != 2 or action not in self.actions:
            why = f"unknown action {action}"
            if self.config.ros_version != 2:
                why = f"this bridge speaks ROS 1: {action} is served as actionlib topics ({action}/goal, ...)"
            out = {"op": "action_result", "id": id_, "action": action, "values": {"error_code": -1,
                   "error_string": why}, "status": 6, "result": False}  # fmt: skip
            await client.send(encode_json(out))
            raise ProtocolError(why)
        given = msg.get("action_type")
        want = actions.ros2_type(self.action_types[action])
        if isinstance(given, str) and given and actions.ros2_type(given) != want:
            why = f"action {action} has type {want}, not {given}"
            values = {"error_code": -1, "error_string": why}
            out = {"op": "action_result", "id": id_, "action": action, "values": values, "status": 6}
            await client.send(encode_json({**out, "result": False}))
            raise ProtocolError(why)
        await self.take_goal(
            client=client,
            action=action,
            goal_id=id_,
            body=args,
            stamp={},
            feedback=bool(msg.get("feedback", False)),
        )

    async def op_cancel_action_goal(self, client: _Client, msg: dict) -> None:
        """``cancel_action_goal`` (ROS 2): cancels goal ``id`` of ``action`` (a warning if none runs)."""
        action = _field(msg, "action", str)
        gid = _field(msg, "id", str)
        if not await self.cancel_goals(action, gid):
            await client.status("warning", f"no goal {gid} of {action} to cancel", gid)

    # ---- services

    async def _trigger(self, fn, done: str) -> tuple[bool, Any]:
        try:
            await asyncio.wait_for(self.on_arm(fn), self.config.service_timeout)
        except TimeoutError:
            return False, f"the driver did not answer within {self.config.service_timeout} s"
        except Exception as e:
            return True, {"success": False, "message": f"{type(e).__name__}: {e}"}
        return True, {"success": True, "message": done}

    async def _srv_stop(self, args) -> tuple[bool, Any]:
        out = await self._trigger(self.driver.stop, "stopped")
        if self.active is not None:  # the arm no longer follows it
            self.end_goal(self.active, "ABORTED", -4, f"the arm was stopped ({self.config.stop_service})")
        return out

    async def _srv_ok(self, args) -> tuple[bool, Any]:
        return True, {"success": True, "message": "done"}

    async def _srv_recover(self, args) -> tuple[bool, Any]:
        return await self._trigger(self.driver.recover, "recovered")

    def all_topics(self) -> dict[str, str]:
        """Every topic known now and its type: published, subscribed and client-advertised ones."""
        topics = {**self.published, **self.subscribed}
        for client in self.clients:
            topics.update(client.advertised)
        return topics

    async def _srv_topics(self, args):
        t = self.all_topics()
        return True, {"topics": list(t), "types": list(t.values())}

    async def _srv_topic_type(self, args):
        topic = args.get("topic") if isinstance(args, dict) else None
        return True, {"type": self.all_topics().get(topic, "")}

    async def _srv_services(self, args):
        return True, {"services": list(self.services)}

    async def _srv_service_type(self, args):
        name = args.get("service") if isinstance(args, dict) else None
        return True, {"type": self.services[name][0] if name in self.services else ""}

    async def _srv_get_time(self, args):
        clocks = await self.on_arm(self.clocks)
        t = self.stamp(clocks[1], clocks)
        return True, {"time": pointcloud2.stamp_from_seconds(t, self.config.ros_version)}

    # ---- client messages

    async def handler(self, ws) -> None:
        """Serves one websocket client until it leaves (``ws``: async-iterable frames and
        ``send``); then ends its streams and, if the arm last took a trajectory from it, stops the arm.
        """
        client = _Client(self, ws)
        self.clients.add(client)
        try:
            async for raw in ws:
                await self.receive(client, raw)
        except Exception as e:  # ConnectionClosed and the like: this client is gone
            LOGGER.debug("client %s left: %s", getattr(ws, "remote_address", "?"), e)
        finally:
            client.close()
            self.clients.discard(client)
            for goal in [g for g in self.goals.values() if g.client is client and not g.done]:
                actions.end(goal, "ABORTED", 0, "the client left")
                if self.active is goal:
                    self.active = None
            if client is self.commander:  # the commander went away (or went silent: no pong)
                self.commander = None
                await self.stop_for("the commanding client disconnected or went silent")

    def beat(self, client: _Client) -> None:
        """``client``'s application-level heartbeat arrived (``heartbeat_topic``): it is alive above
        its network thread, and from now on it is held to it (``heartbeat_loop``)."""
        client.heartbeat = self.loop.time()
        client.heartbeat_stopped = False

    def commanded(self, client: _Client, duration: float) -> None:
        """``client`` made the arm move for ``duration`` s: a command counts as a heartbeat (of a client
        that sends them), and the motion is watched until it has ended (plus ``command_watchdog``)."""
        now = self.loop.time()
        if client.heartbeat is not None:
            client.heartbeat, client.heartbeat_stopped = now, False
        self.motion_until = now + max(duration, 0.0) + self.config.command_watchdog

    async def heartbeat_loop(self) -> None:
        """The application-level watchdog beside the websocket ping: while the commander's motion may
        be running, a commander that has sent heartbeats and whose last one (or last command) is
        older than ``command_watchdog`` s gets the arm stopped (once per silence) and its goal
        aborted: a planner that hangs while its network thread still answers pings."""
        period = self.config.command_watchdog / 4
        while True:
            await asyncio.sleep(period)
            client, now = self.commander, self.loop.time()
            if client is None or client.heartbeat is None or client.heartbeat_stopped:
                continue
            age = now - client.heartbeat
            if age > self.config.command_watchdog and now <= self.motion_until:
                client.heartbeat_stopped = True
                limit = self.config.command_watchdog
                why = f"the commander's heartbeat is {age:.1f} s old (command_watchdog {limit:g} s)"
                await self.stop_for(why)
                if self.active is not None and self.active.client is client:
                    self.end_goal(self.active, "ABORTED", -4, f"{why}: the arm was stopped")

    async def stop_for(self, why: str) -> None:
        """Stops the arm because its commander is gone, as a real controller's watchdog does."""
        try:
            await self.on_arm(self.driver.stop)
            LOGGER.warning("bridge: %s: arm stopped", why)
        except Exception as e:  # noqa: BLE001 (logged; the arm's own protective stop is what is left)
            self.driver_error("stop", e)

    async def receive(self, client: _Client, raw: str | bytes) -> None:
        """Handles one frame of ``client``: a ``ProtocolError`` (or any other failure) is answered with an
        error ``status`` carrying the message's ``id``; it never raises. A frame over
        ``max_message_bytes`` is answered so without being read (module docstring).
        """
        limit = self.config.max_message_bytes
        if len(raw) > limit:
            seen = top_level_fields(raw)
            why = (
                f"message of {len(raw):,} bytes not read: larger than max_message_bytes ({limit:,} bytes, "
                "[ros] max_message_bytes); send it in smaller parts (a trajectory of fewer points)"
            )
            if seen.get("op") == "send_action_goal" and isinstance(seen.get("action"), str):
                values = {"error_code": -1, "error_string": why}  # INVALID_GOAL, the goal ABORTED (6)
                await client.send(encode_json({"op": "action_result", "id": seen.get("id"),
                                               "action": seen["action"], "values": values, "status": 6,
                                               "result": False}))  # fmt: skip
            await client.status("error", why, seen.get("id"))
            return
        id_ = None
        try:
            msg = self.parse(raw)
            id_ = msg.get("id")
            await self.dispatch(client, msg)
        except ProtocolError as e:
            await client.status("error", str(e), id_)
        except Exception as e:  # a bug here must not end the connection
            LOGGER.exception("bridge failed on a client message")
            await client.status("error", f"internal error: {type(e).__name__}: {e}", id_)

    def parse(self, raw: str | bytes) -> dict:
        """A frame as a message dict: JSON text, or CBOR binary when ``cbor2`` imports.

        Raises:
          ProtocolError: not JSON/CBOR, binary without ``cbor2``, or not an object.
        """
        try:
            if isinstance(raw, bytes):
                if not HAS_CBOR:
                    raise ProtocolError("binary (CBOR) messages need cbor2, which this bridge lacks")
                msg = decode_cbor(raw)
            else:
                msg = json.loads(raw)
        except ProtocolError:
            raise
        except Exception as e:
            raise ProtocolError(
                f"malformed message (not {'CBOR' if isinstance(raw, bytes) else 'JSON'}): {e}"
            ) from None
        if not isinstance(msg, dict):
            raise ProtocolError(f"a message must be an object, got {type(msg).__name__}")
        return msg

    async def dispatch(self, client: _Client, msg: dict) -> None:
        """Runs the ``op_<op>`` handler of ``msg``.

        Raises:
          ProtocolError: no string ``op``, an op this bridge does not support, or an unknown one.
        """
        op = msg.get("op")
        if not isinstance(op, str):
            raise ProtocolError("a message needs a string 'op' field")
        handler = getattr(self, "op_" + op, None) if op in OPS else None
        if handler is None:
            if op in _UNSUPPORTED_OPS:
                raise ProtocolError(f"op '{op}' is not supported by this bridge")
            raise ProtocolError(f"unknown op '{op}'")
        await handler(client, msg)

    async def op_fragment(self, client: _Client, msg: dict) -> None:
        """``fragment``: stores part ``num`` of ``total`` of message ``id`` and handles the message once
        every part came.

        Raises:
          ProtocolError: a missing or ill-typed field, ``num``/``total`` out of range (``total`` at
            most 100,000), or the parts together over ``max_message_bytes``.
        """
        fid = _field(msg, "id", (str, int))
        data = _field(msg, "data", str)
        num, total = _field(msg, "num", int), _field(msg, "total", int)
        if not 0 < total <= 100_000 or not 0 <= num < total:
            raise ProtocolError(f"fragment num {num} / total {total} out of range")
        parts = client.fragments.setdefault(fid, {})
        parts[num] = data
        if sum(len(p) for p in parts.values()) > self.config.max_message_bytes:
            del client.fragments[fid]
            raise ProtocolError(
                f"fragmented message {fid!r} larger than {self.config.max_message_bytes} bytes"
            )
        if len(parts) == total:
            del client.fragments[fid]
            await self.receive(client, "".join(parts[i] for i in range(total)))

    async def op_set_level(self, client: _Client, msg: dict) -> None:
        """``set_level``: the lowest status level this client gets (``none``, ``error``, ``warning``,
        ``info``).

        Raises:
          ProtocolError: another level.
        """
        level = _field(msg, "level", str)
        if level not in _LEVELS:
            raise ProtocolError(f"level must be one of {list(_LEVELS)}, got {level!r}")
        client.level = level

    async def op_status(self, client: _Client, msg: dict) -> None:
        """``status`` from a client: logged, not answered."""
        LOGGER.info("client status: %s", msg.get("msg"))

    def _refuse_output(self, topic: str, what: str) -> None:
        if topic in self.published:
            raise ProtocolError(
                f"{what} {topic}: the bridge publishes it (the arm's own output); clients may not"
            )

    async def op_advertise(self, client: _Client, msg: dict) -> None:
        """``advertise``: the client may publish ``topic`` of ``type`` (answered with an ``info`` status).

        Raises:
          ProtocolError: one of the bridge's own output topics, or a known topic of another type.
        """
        topic, type_ = _field(msg, "topic", str), _field(msg, "type", str)
        self._refuse_output(topic, "advertise")
        known = self.topic_type(topic)
        if known is not None and known != type_:
            raise ProtocolError(f"topic {topic} has type {known}, not {type_}")
        client.advertised[topic] = type_
        await client.status("info", f"advertised {topic}", msg.get("id"))

    async def op_unadvertise(self, client: _Client, msg: dict) -> None:
        """``unadvertise``: the client no longer publishes ``topic`` (a warning if it never advertised it)."""
        topic = _field(msg, "topic", str)
        if client.advertised.pop(topic, None) is None:
            await client.status("warning", f"{topic} was not advertised by this client", msg.get("id"))

    async def op_publish(self, client: _Client, msg: dict) -> None:
        """``publish``: a trajectory on the trajectory topic goes to the driver (``take_trajectory``);
        every published message is fanned out to the topic's subscribers.

        Raises:
          ProtocolError: a missing field, one of the bridge's output topics, a topic not advertised
            by this client, or a trajectory that does not fit ``JointTrajectory``.
        """
        topic = _field(msg, "topic", str)
        body = _field(msg, "msg", dict)
        id_ = msg.get("id")
        self._refuse_output(topic, "publish on")
        if topic in self.subscribed:
            if topic == self.config.heartbeat_topic:
                self.beat(client)
            elif topic == self.config.trajectory_topic:
                await self.take_trajectory(client, body, id_)
            elif topic in self.action_topics:
                await self.take_ros1_action_message(client, topic, body)
            self.publish(topic, body)  # whoever else listens (a monitor) sees it too
            return
        if topic not in client.advertised:
            raise ProtocolError(f"publish on {topic}: advertise it first")
        self.publish(topic, body)

    async def take_trajectory(self, client: _Client, body: dict, id_: Any) -> None:
        """Parses ``body`` (``hw.ros.codec.parse_trajectory``) and sends it to the driver on the arm
        thread; answers an ``info`` status, or an ``error`` status with the driver's refusal. The
        client becomes the commander (the arm is stopped when it leaves).

        Raises:
          ProtocolError: ``body`` is not a JointTrajectory of the configured joints.
        """
        names = body.get("joint_names") if isinstance(body, dict) else None
        ours = isinstance(names, list) and (not names or sorted(names) == sorted(self.config.joint_names))
        if ours and body.get("points") == []:  # an empty trajectory of the arm's joints: stop (as a JTC)
            await self.on_arm(self.driver.stop)
            if self.active is not None:
                self.end_goal(self.active, "ABORTED", -4, "stopped by an empty trajectory")
            await client.status("info", "empty trajectory: arm stopped", id_)
            return
        joints, times = parse_trajectory(body, self.config.joint_names)
        try:
            await self.on_arm(self.driver.send_trajectory, joints, times)
        except Exception as e:
            await client.status("error", f"send_trajectory refused: {type(e).__name__}: {e}", id_)
        else:
            self.commander = client
            self.commanded(client, float(times[-1]))
            if self.active is not None:  # the arm follows the topic's trajectory now
                self.end_goal(
                    self.active,
                    "PREEMPTED",
                    0,
                    f"preempted by a trajectory on {self.config.trajectory_topic}",
                )
            await client.status("info", f"trajectory of {len(times)} points sent", id_)

    async def op_subscribe(self, client: _Client, msg: dict) -> None:
        """``subscribe``: a stream of ``topic`` for this client (``throttle_rate`` ms, ``queue_length``,
        ``compression`` ``none`` or ``cbor``; ``png`` and ``cbor-raw``, and ``cbor`` without ``cbor2``,
        get a warning and JSON). Subscriptions of one client to one topic share one stream.

        Raises:
          ProtocolError: an ill-typed or negative field, an unknown compression, an unknown topic
            without a type, or a type other than the topic's.
        """
        topic = _field(msg, "topic", str)
        type_ = _field(msg, "type", str, required=False)
        sid = _field(msg, "id", (str, int), required=False, default=f"{topic}:anonymous")
        throttle = _field(msg, "throttle_rate", (int, float), required=False, default=0)
        qlen = _field(msg, "queue_length", int, required=False, default=0)
        comp = _field(msg, "compression", str, required=False, default="none")
        _field(msg, "fragment_size", int, required=False)
        if throttle < 0 or qlen < 0:
            raise ProtocolError("throttle_rate and queue_length must be >= 0")
        if comp not in ("none", "cbor", "png", "cbor-raw"):
            raise ProtocolError(f"compression must be none, cbor, png or cbor-raw, got {comp!r}")
        known = self.topic_type(topic)
        if known is None and type_ is None:
            raise ProtocolError(f"cannot subscribe to {topic}: unknown topic and no type given")
        if known is not None and type_ is not None and known != type_:
            raise ProtocolError(f"topic {topic} has type {known}, not {type_}")
        if comp == "cbor" and not HAS_CBOR:
            await client.status("warning", "cbor2 is not installed here: sending JSON", sid)
            comp = "none"
        elif comp in ("png", "cbor-raw"):
            await client.status("warning", f"compression {comp} is not implemented: sending JSON", sid)
            comp = "none"
        stream = client.streams.get(topic)
        if stream is None:
            stream = client.streams[topic] = _Stream(client, topic)
            self.streams[topic].add(stream)
        stream.ids[sid] = (int(throttle), int(qlen))
        stream.type = type_ or known
        stream.compression = comp
        stream.retune()
        if topic == self.config.tf_static_topic and self.static_transforms:
            await self.offer_static_tf(stream)
        if known is None:
            await client.status("warning", f"{topic} has no publisher yet", sid)
        await client.status("info", f"subscribed to {topic}", sid)

    async def op_unsubscribe(self, client: _Client, msg: dict) -> None:
        """``unsubscribe``: drops subscription ``id`` (all of the client's to ``topic`` without one);
        the stream ends with its last subscription. A warning if there is no such subscription.
        """
        topic = _field(msg, "topic", str)
        sid = _field(msg, "id", (str, int), required=False)
        stream = client.streams.get(topic)
        if stream is None or (sid is not None and sid not in stream.ids):
            await client.status("warning", f"no subscription {sid!r} to {topic}", sid)
            return
        if sid is None:
            stream.ids.clear()
        else:
            del stream.ids[sid]
        if stream.ids:
            stream.retune()
            return
        stream.task.cancel()
        self.streams[topic].discard(stream)
        del client.streams[topic]

    async def op_call_service(self, client: _Client, msg: dict) -> None:
        """``call_service``: runs the service as a task of the client (a slow driver never holds up the
        client's next messages) and answers with a ``service_response``.

        Raises:
          ProtocolError: an unknown service, or a ``type`` other than the service's (a failed
            ``service_response`` is sent first).
        """
        service = _field(msg, "service", str)
        args = _field(msg, "args", (dict, list), required=False, default={})
        id_ = msg.get("id")
        if service not in self.services:
            await self.respond(
                client=client, service=service, id_=id_, ok=False, values=f"unknown service {service}"
            )
            raise ProtocolError(f"unknown service {service}")
        type_, fn = self.services[service]
        given = msg.get("type")
        if isinstance(given, str) and given and given.split("/")[-1] != type_.split("/")[-1]:
            await self.respond(
                client=client,
                service=service,
                id_=id_,
                ok=False,
                values=f"service {service} has type {type_}, not {given}",
            )
            raise ProtocolError(f"service {service} has type {type_}, not {given}")

        async def run():
            try:
                ok, values = await fn(args)
            except Exception as e:
                ok, values = False, f"{type(e).__name__}: {e}"
            await self.respond(client=client, service=service, id_=id_, ok=ok, values=values)

        client.spawn(run())  # a slow service must not hold up the client's next messages

    async def respond(self, client: _Client, service: str, id_: Any, ok: bool, values: Any) -> None:
        """Sends a ``service_response`` (``result`` ``ok``, ``values``) for request ``id_`` of ``service``."""
        out = {"op": "service_response", "service": service, "values": values, "result": ok}
        if id_ is not None:
            out["id"] = id_
        await client.send(encode_json(out))

    async def op_service_response(self, client: _Client, msg: dict) -> None:
        """``service_response`` from a client: a warning (this bridge calls no client services)."""
        await client.status(
            "warning", "unexpected service_response: this bridge calls no client services", msg.get("id")
        )
