"""A rosbridge v2 websocket server serving a ``robots.interface.Driver`` (the simulator, or a test double).

    with serve(driver, host="127.0.0.1", port=9090) as bridge:     # asyncio server, own thread
        ...                                                        # roslibpy / RosDriver talk to it
    # or from the command line: miil bridge --host 127.0.0.1 --port 9090 --config live.toml

What it serves (names and types from ``hw.config.RosConfig``):

- publishes ``/joint_states`` (sensor_msgs/JointState), ``/ft_sensor/wrench``
  (geometry_msgs/WrenchStamped) and ``/robot/protective_stop`` (std_msgs/Bool), each at
  ``state_rate`` (50 Hz by default: what two CPU cores sustain beside the client and a simulator);
- publishes ``/camera/depth/points`` (sensor_msgs/PointCloud2, ``hw.pointcloud2`` layout): while
  someone subscribes, and only then, the camera thread asks ``driver.cloud(after=<last frame's
  stamp>)`` at most ``cloud_rate`` (5) times a second and publishes each new frame once. A driver
  whose camera takes a frame after each motion settles therefore publishes after each motion; one
  that renders on demand (``sims.physics.driver.SimDriver``) publishes at ``cloud_rate``. ``hw.ros.RosDriver``
  subscribes only while it waits for clouds, so the simulator renders only then;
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
``latch`` is accepted and ignored. A frame larger than ``max_message_bytes`` ends that one
connection (websocket close 1009), as the websocket layer does.

Threads: the websocket server runs an asyncio loop in its own thread. Driver calls never run on
that loop: ``joint_state``, ``wrench``, ``protective_stop``, ``send_trajectory``, ``stop`` and
``recover`` (and ``now`` beside them) run one at a time on one "arm" thread; ``cloud`` runs on its
own "camera" thread (it may block while a frame is taken), so the driver must allow ``cloud`` (and
``now``) concurrently with the rest.

Stamps: with ``stamp_clock = "wall"`` (default) a header stamp is ROS-style wall time: the
``time.time()`` at which the bridge read the value, minus the value's age on the driver's clock
(``driver.now() - stamp``). A simulator that runs slower or faster than real time, or stalls,
thus still gives stamps that advance with the wall clock and tell how old a reading is. With
``"driver"`` a stamp is the driver's own time unchanged (simulated seconds for the simulator).
``hw.ros.RosDriver`` maps either to its own clock (its module docstring says how).
"""

from __future__ import annotations

import argparse
import asyncio
import base64
import collections
import concurrent.futures
import json
import logging
import math
import signal
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from hw import pointcloud2
from hw.config import RosConfig
from robots.interface import Driver, StaleData

try:  # CBOR arrives with roslibpy (autobahn depends on cbor2); the bridge works without it
    import cbor2
except ImportError:  # pragma: no cover - exercised only without cbor2
    cbor2 = None

__all__ = [
    "HAS_CBOR",
    "OPS",
    "BridgeHandle",
    "decode_cbor",
    "encode_cbor",
    "encode_json",
    "main",
    "parse_trajectory",
    "serve",
]

LOGGER = logging.getLogger(__name__)

HAS_CBOR = cbor2 is not None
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
)
_UNSUPPORTED_OPS = (
    "auth",
    "advertise_service",
    "unadvertise_service",
    "advertise_action",
    "unadvertise_action",
    "send_action_goal",
    "cancel_action_goal",
    "action_feedback",
    "action_result",
    "png",
)
_LEVELS = {"none": 0, "error": 1, "warning": 2, "info": 3}
_TRIGGER = "std_srvs/Trigger"


# --------------------------------------------------------------------------- wire codec


def _json_default(o: Any) -> Any:
    if isinstance(o, bytes | bytearray | memoryview):  # uint8[]: base64, as rosbridge does
        return base64.b64encode(o).decode("ascii")
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(f"cannot encode {type(o).__name__} as JSON")


def encode_json(message: dict) -> str:
    """A protocol message as rosbridge JSON (bytes as base64, arrays as lists, NaN allowed)."""
    return json.dumps(message, default=_json_default, separators=(",", ":"))


# RFC 8746 typed-array tags, the ones rosbridge's CBOR uses (little endian) and their big-endian twins
_TAG_DTYPES = {
    64: "u1", 65: ">u2", 66: ">u4", 67: ">u8", 68: "u1", 69: "<u2", 70: "<u4", 71: "<u8",
    72: "i1", 73: ">i2", 74: ">i4", 75: ">i8", 77: "<i2", 78: "<i4", 79: "<i8",
    80: ">f2", 81: ">f4", 82: ">f8", 84: "<f2", 85: "<f4", 86: "<f8",
}  # fmt: skip
_DTYPE_TAGS = {
    "<f8": 86,
    "<f4": 85,
    "<i4": 78,
    "<i8": 79,
    "<i2": 77,
    "|i1": 72,
    "<u4": 70,
    "<u8": 71,
    "<u2": 69,
}


def _cbor_default(encoder, o: Any) -> None:
    if isinstance(o, np.ndarray):
        if o.dtype == np.uint8:
            encoder.encode(o.tobytes())
            return
        little = o.dtype.newbyteorder("<") if o.dtype.kind in "fiu" else o.dtype
        tag = _DTYPE_TAGS.get(little.str)
        if tag is None or o.ndim != 1:
            encoder.encode(o.tolist())
        else:
            encoder.encode(cbor2.CBORTag(tag, np.ascontiguousarray(o, dtype=little).tobytes()))
        return
    if isinstance(o, np.generic):
        encoder.encode(o.item())
        return
    if isinstance(o, memoryview | bytearray):
        encoder.encode(bytes(o))
        return
    raise TypeError(f"cannot encode {type(o).__name__} as CBOR")


def encode_cbor(message: dict) -> bytes:
    """A protocol message as rosbridge CBOR (1-D numeric arrays as typed-array tags)."""
    if cbor2 is None:
        raise RuntimeError("CBOR needs the cbor2 package")
    return cbor2.dumps(message, default=_cbor_default)


def _tag_hook(*args):
    # cbor2 >= 6 calls tag_hook(tag, immutable); cbor2 5 calls tag_hook(decoder, tag)
    tag = next(a for a in args if isinstance(a, cbor2.CBORTag))
    kind = _TAG_DTYPES.get(tag.tag)
    if kind is None or not isinstance(tag.value, bytes):
        return tag
    if kind == "u1":
        return tag.value  # uint8[] stays bytes, as in rosbridge's CBOR
    return np.frombuffer(tag.value, kind).tolist()


def decode_cbor(data: bytes) -> Any:
    """A rosbridge CBOR frame as plain Python (typed arrays as lists, ``uint8[]`` as bytes)."""
    if cbor2 is None:
        raise RuntimeError("CBOR needs the cbor2 package")
    return cbor2.loads(data, tag_hook=_tag_hook)


# --------------------------------------------------------------------------- messages


class _ProtocolError(ValueError):
    """A client message that is malformed or does not fit; answered with an error status."""


def _field(msg: dict, key: str, kind: type | tuple, required: bool = True, default: Any = None) -> Any:
    if key not in msg or msg[key] is None:
        if required:
            raise _ProtocolError(f"'{msg.get('op')}' needs a '{key}' field")
        return default
    v = msg[key]
    if isinstance(v, bool) and bool not in (kind if isinstance(kind, tuple) else (kind,)):
        raise _ProtocolError(f"'{key}' must be {_kind_name(kind)}, got {v!r}")
    if not isinstance(v, kind):
        raise _ProtocolError(f"'{key}' must be {_kind_name(kind)}, got {type(v).__name__}")
    return v


def _kind_name(kind) -> str:
    kinds = kind if isinstance(kind, tuple) else (kind,)
    return " or ".join(k.__name__ for k in kinds)


def _seconds(d: Any, what: str) -> float:
    try:
        return pointcloud2.stamp_to_seconds(d)
    except ValueError as e:
        raise _ProtocolError(f"{what}: {e}") from None


def parse_trajectory(msg: Any, joint_names: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray]:
    """A ``trajectory_msgs/JointTrajectory`` dict -> ``(joints (T, J), times (T,))`` (``joint_names`` order).

    ``ValueError`` if it does not fit: other joints, an empty or ragged ``points``, a non-finite
    position, or ``time_from_start`` negative or decreasing.
    """
    if not isinstance(msg, dict):
        raise _ProtocolError("JointTrajectory must be an object")
    names = msg.get("joint_names")
    if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
        raise _ProtocolError("JointTrajectory.joint_names must be a list of strings")
    if sorted(names) != sorted(joint_names):
        raise _ProtocolError(
            f"JointTrajectory.joint_names must be {list(joint_names)} (any order), got {names}"
        )
    order = [names.index(n) for n in joint_names]
    points = msg.get("points")
    if not isinstance(points, list) or not points:
        raise _ProtocolError("JointTrajectory.points must be a non-empty list")
    rows, times = [], []
    for i, p in enumerate(points):
        if not isinstance(p, dict):
            raise _ProtocolError(f"JointTrajectory.points[{i}] must be an object")
        pos = p.get("positions")
        if not isinstance(pos, list) or len(pos) != len(names):
            raise _ProtocolError(
                f"JointTrajectory.points[{i}].positions must be a list of {len(names)} numbers"
            )
        if not all(isinstance(x, int | float) and not isinstance(x, bool) for x in pos):
            raise _ProtocolError(f"JointTrajectory.points[{i}].positions must be numbers")
        rows.append(pos)
        times.append(_seconds(p.get("time_from_start"), f"JointTrajectory.points[{i}].time_from_start"))
    joints = np.asarray(rows, np.float64)[:, order]
    t = np.asarray(times, np.float64)
    if not np.all(np.isfinite(joints)) or not np.all(np.isfinite(t)):
        raise _ProtocolError("JointTrajectory has non-finite positions or times")
    if t[0] < 0 or np.any(np.diff(t) < 0):
        raise _ProtocolError("JointTrajectory.time_from_start must be >= 0 and non-decreasing")
    return joints, t


class _Outgoing:
    """One published message, encoded at most once per compression (shared by all subscribers)."""

    __slots__ = ("topic", "msg", "_cache", "_lock")

    def __init__(self, topic: str, msg: dict):
        self.topic, self.msg = topic, msg
        self._cache: dict[str, str | bytes] = {}
        self._lock = threading.Lock()

    def encoded(self, compression: str) -> str | bytes:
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
        return min(r for r, _ in self.ids.values()) / 1000.0 if self.ids else 0.0

    def retune(self) -> None:
        n = max((q for _, q in self.ids.values()), default=0)
        if self.queue.maxlen != max(1, n):
            self.queue = collections.deque(self.queue, maxlen=max(1, n))

    def offer(self, out: _Outgoing) -> None:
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


class _Client:
    def __init__(self, bridge: _Bridge, ws):
        self.bridge, self.ws = bridge, ws
        self.level = "error"
        self.streams: dict[str, _Stream] = {}
        self.advertised: dict[str, str] = {}  # topic -> type
        self.fragments: dict[Any, dict[int, str]] = {}
        self.tasks: set[asyncio.Task] = set()
        self.send_lock = asyncio.Lock()
        self.closed = False

    async def send(self, data: str | bytes) -> None:
        if self.closed:
            return
        try:
            async with self.send_lock:
                await self.ws.send(data)
        except Exception:  # the connection went away; the handler cleans up
            self.closed = True

    async def status(self, level: str, msg: str, id_: Any = None) -> None:
        if _LEVELS[level] > _LEVELS[self.level]:
            return
        out = {"op": "status", "level": level, "msg": msg}
        if id_ is not None:
            out["id"] = id_
        await self.send(encode_json(out))

    def spawn(self, coro) -> None:
        task = asyncio.get_running_loop().create_task(coro)
        self.tasks.add(task)
        task.add_done_callback(self.tasks.discard)

    def close(self) -> None:
        self.closed = True
        for stream in self.streams.values():
            stream.task.cancel()
            self.bridge.streams[stream.topic].discard(stream)
        self.streams.clear()
        for task in list(self.tasks):
            task.cancel()


# --------------------------------------------------------------------------- the server


class _Bridge:
    def __init__(self, driver: Driver, config: RosConfig):
        self.driver, self.config = driver, config
        c = config
        self.published = {  # topics the bridge publishes -> type
            c.joint_states_topic: c.joint_states_type,
            c.wrench_topic: c.wrench_type,
            c.protective_stop_topic: c.protective_stop_type,
            c.cloud_topic: c.cloud_type,
        }
        self.subscribed = {c.trajectory_topic: c.trajectory_type}  # topics the bridge takes
        self.services: dict[str, tuple[str, Callable]] = {
            c.stop_service: (c.service_type, self._srv_stop),
            c.recover_service: (c.service_type, self._srv_recover),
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
        self.seq[key] += 1
        return pointcloud2.make_header(
            frame_id, self.stamp(t, clocks), self.config.ros_version, self.seq[key]
        )

    def topic_type(self, topic: str) -> str | None:
        if topic in self.published:
            return self.published[topic]
        if topic in self.subscribed:
            return self.subscribed[topic]
        for client in self.clients:
            if topic in client.advertised:
                return client.advertised[topic]
        return None

    def wanted(self, topic: str) -> bool:
        return bool(self.streams.get(topic))

    def publish(self, topic: str, msg: dict | _Outgoing) -> None:
        out = msg if isinstance(msg, _Outgoing) else _Outgoing(topic, msg)
        for stream in list(self.streams.get(topic, ())):
            stream.offer(out)

    async def on_arm(self, fn, *args):
        return await self.loop.run_in_executor(self.arm, fn, *args)

    def driver_error(self, where: str, e: Exception) -> None:
        key = (where, type(e).__name__)
        self.errors[key] += 1
        if self.errors[key] == 1:
            LOGGER.warning(
                "driver.%s failed (%s: %s); further such errors are counted, not logged", where, *key[1:], e
            )

    # ---- periodic publishers

    def read_state(self):
        d = self.driver
        return d.joint_state(), d.wrench(), bool(d.protective_stop()), self.clocks()

    async def state_loop(self) -> None:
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
                    self.publish(c.protective_stop_topic, {"data": stop})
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
        return await self._trigger(self.driver.stop, "stopped")

    async def _srv_recover(self, args) -> tuple[bool, Any]:
        return await self._trigger(self.driver.recover, "recovered")

    def all_topics(self) -> dict[str, str]:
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
            if client is self.commander:  # the commander went away (or went silent: no pong)
                self.commander = None
                await self.stop_for("the commanding client disconnected or went silent")

    async def stop_for(self, why: str) -> None:
        """Stops the arm because its commander is gone, as a real controller's watchdog does."""
        try:
            await self.on_arm(self.driver.stop)
            LOGGER.warning("bridge: %s: arm stopped", why)
        except Exception as e:  # noqa: BLE001 (logged; the arm's own protective stop is what is left)
            self.driver_error("stop", e)

    async def receive(self, client: _Client, raw: str | bytes) -> None:
        id_ = None
        try:
            msg = self.parse(raw)
            id_ = msg.get("id")
            await self.dispatch(client, msg)
        except _ProtocolError as e:
            await client.status("error", str(e), id_)
        except Exception as e:  # a bug here must not end the connection
            LOGGER.exception("bridge failed on a client message")
            await client.status("error", f"internal error: {type(e).__name__}: {e}", id_)

    def parse(self, raw: str | bytes) -> dict:
        try:
            if isinstance(raw, bytes):
                if cbor2 is None:
                    raise _ProtocolError("binary (CBOR) messages need cbor2, which this bridge lacks")
                msg = decode_cbor(raw)
            else:
                msg = json.loads(raw)
        except _ProtocolError:
            raise
        except Exception as e:
            raise _ProtocolError(
                f"malformed message (not {'CBOR' if isinstance(raw, bytes) else 'JSON'}): {e}"
            ) from None
        if not isinstance(msg, dict):
            raise _ProtocolError(f"a message must be an object, got {type(msg).__name__}")
        return msg

    async def dispatch(self, client: _Client, msg: dict) -> None:
        op = msg.get("op")
        if not isinstance(op, str):
            raise _ProtocolError("a message needs a string 'op' field")
        handler = getattr(self, "op_" + op, None) if op in OPS else None
        if handler is None:
            if op in _UNSUPPORTED_OPS:
                raise _ProtocolError(f"op '{op}' is not supported by this bridge")
            raise _ProtocolError(f"unknown op '{op}'")
        await handler(client, msg)

    async def op_fragment(self, client: _Client, msg: dict) -> None:
        fid = _field(msg, "id", (str, int))
        data = _field(msg, "data", str)
        num, total = _field(msg, "num", int), _field(msg, "total", int)
        if not 0 < total <= 100_000 or not 0 <= num < total:
            raise _ProtocolError(f"fragment num {num} / total {total} out of range")
        parts = client.fragments.setdefault(fid, {})
        parts[num] = data
        if sum(len(p) for p in parts.values()) > self.config.max_message_bytes:
            del client.fragments[fid]
            raise _ProtocolError(
                f"fragmented message {fid!r} larger than {self.config.max_message_bytes} bytes"
            )
        if len(parts) == total:
            del client.fragments[fid]
            await self.receive(client, "".join(parts[i] for i in range(total)))

    async def op_set_level(self, client: _Client, msg: dict) -> None:
        level = _field(msg, "level", str)
        if level not in _LEVELS:
            raise _ProtocolError(f"level must be one of {list(_LEVELS)}, got {level!r}")
        client.level = level

    async def op_status(self, client: _Client, msg: dict) -> None:
        LOGGER.info("client status: %s", msg.get("msg"))

    def _refuse_output(self, topic: str, what: str) -> None:
        if topic in self.published:
            raise _ProtocolError(
                f"{what} {topic}: the bridge publishes it (the arm's own output); clients may not"
            )

    async def op_advertise(self, client: _Client, msg: dict) -> None:
        topic, type_ = _field(msg, "topic", str), _field(msg, "type", str)
        self._refuse_output(topic, "advertise")
        known = self.topic_type(topic)
        if known is not None and known != type_:
            raise _ProtocolError(f"topic {topic} has type {known}, not {type_}")
        client.advertised[topic] = type_
        await client.status("info", f"advertised {topic}", msg.get("id"))

    async def op_unadvertise(self, client: _Client, msg: dict) -> None:
        topic = _field(msg, "topic", str)
        if client.advertised.pop(topic, None) is None:
            await client.status("warning", f"{topic} was not advertised by this client", msg.get("id"))

    async def op_publish(self, client: _Client, msg: dict) -> None:
        topic = _field(msg, "topic", str)
        body = _field(msg, "msg", dict)
        id_ = msg.get("id")
        self._refuse_output(topic, "publish on")
        if topic in self.subscribed:
            if topic == self.config.trajectory_topic:
                await self.take_trajectory(client, body, id_)
            self.publish(topic, body)  # whoever else listens (a monitor) sees it too
            return
        if topic not in client.advertised:
            raise _ProtocolError(f"publish on {topic}: advertise it first")
        self.publish(topic, body)

    async def take_trajectory(self, client: _Client, body: dict, id_: Any) -> None:
        joints, times = parse_trajectory(body, self.config.joint_names)
        try:
            await self.on_arm(self.driver.send_trajectory, joints, times)
        except Exception as e:
            await client.status("error", f"send_trajectory refused: {type(e).__name__}: {e}", id_)
        else:
            self.commander = client
            await client.status("info", f"trajectory of {len(times)} points sent", id_)

    async def op_subscribe(self, client: _Client, msg: dict) -> None:
        topic = _field(msg, "topic", str)
        type_ = _field(msg, "type", str, required=False)
        sid = _field(msg, "id", (str, int), required=False, default=f"{topic}:anonymous")
        throttle = _field(msg, "throttle_rate", (int, float), required=False, default=0)
        qlen = _field(msg, "queue_length", int, required=False, default=0)
        comp = _field(msg, "compression", str, required=False, default="none")
        _field(msg, "fragment_size", int, required=False)
        if throttle < 0 or qlen < 0:
            raise _ProtocolError("throttle_rate and queue_length must be >= 0")
        if comp not in ("none", "cbor", "png", "cbor-raw"):
            raise _ProtocolError(f"compression must be none, cbor, png or cbor-raw, got {comp!r}")
        known = self.topic_type(topic)
        if known is None and type_ is None:
            raise _ProtocolError(f"cannot subscribe to {topic}: unknown topic and no type given")
        if known is not None and type_ is not None and known != type_:
            raise _ProtocolError(f"topic {topic} has type {known}, not {type_}")
        if comp == "cbor" and cbor2 is None:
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
        if known is None:
            await client.status("warning", f"{topic} has no publisher yet", sid)
        await client.status("info", f"subscribed to {topic}", sid)

    async def op_unsubscribe(self, client: _Client, msg: dict) -> None:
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
        service = _field(msg, "service", str)
        args = _field(msg, "args", (dict, list), required=False, default={})
        id_ = msg.get("id")
        if service not in self.services:
            await self.respond(client, service, id_, False, f"unknown service {service}")
            raise _ProtocolError(f"unknown service {service}")
        type_, fn = self.services[service]
        given = msg.get("type")
        if isinstance(given, str) and given and given.split("/")[-1] != type_.split("/")[-1]:
            await self.respond(
                client, service, id_, False, f"service {service} has type {type_}, not {given}"
            )
            raise _ProtocolError(f"service {service} has type {type_}, not {given}")

        async def run():
            try:
                ok, values = await fn(args)
            except Exception as e:
                ok, values = False, f"{type(e).__name__}: {e}"
            await self.respond(client, service, id_, ok, values)

        client.spawn(run())  # a slow service must not hold up the client's next messages

    async def respond(self, client: _Client, service: str, id_: Any, ok: bool, values: Any) -> None:
        out = {"op": "service_response", "service": service, "values": values, "result": ok}
        if id_ is not None:
            out["id"] = id_
        await client.send(encode_json(out))

    async def op_service_response(self, client: _Client, msg: dict) -> None:
        await client.status(
            "warning", "unexpected service_response: this bridge calls no client services", msg.get("id")
        )


class BridgeHandle:
    """A running bridge: ``host``, ``port`` (the bound one, also for ``port=0``), ``url``, ``stop()``."""

    def __init__(self, bridge: _Bridge, host: str):
        self._bridge = bridge
        self.host = host
        self.port: int = 0
        self._thread: threading.Thread | None = None
        self._started = threading.Event()
        self._error: BaseException | None = None
        self._stopped = False
        self._stop_event: asyncio.Event | None = None

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    @property
    def clients(self) -> int:
        """How many websocket clients are connected now."""
        return len(self._bridge.clients)

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive() and not self._stopped

    def _start(self, port: int, timeout: float) -> None:
        self._thread = threading.Thread(target=self._run, args=(port,), name=f"bridge:{port}", daemon=True)
        self._thread.start()
        if not self._started.wait(timeout):
            self.stop()
            raise TimeoutError(f"the bridge did not start within {timeout} s")
        if self._error is not None:
            self.stop(timeout)
            raise self._error

    def _run(self, port: int) -> None:
        try:
            asyncio.run(self._main(port))
        except BaseException as e:  # start-up errors go to the caller of serve()
            if not self._started.is_set():
                self._error = e
                self._started.set()
            else:
                LOGGER.exception("bridge loop ended with an error")

    async def _main(self, port: int) -> None:
        from websockets.asyncio.server import serve as ws_serve

        b = self._bridge
        b.loop = asyncio.get_running_loop()
        self._stop_event = asyncio.Event()
        server = await ws_serve(
            b.handler,
            self.host,
            port,
            compression=None,  # permessage-deflate costs more CPU than it saves bandwidth on 127.0.0.1
            max_size=b.config.max_message_bytes,
            max_queue=64,
            # Keepalive: a client that answers no ping within the watchdog is dropped (and, if it
            # commanded the arm, the arm stopped): a frozen or unplugged commander.
            ping_interval=b.config.command_watchdog / 2,
            ping_timeout=b.config.command_watchdog / 2,
            close_timeout=b.config.command_watchdog / 2,  # a frozen client never answers the close either
        )
        tasks = [b.loop.create_task(b.state_loop()), b.loop.create_task(b.cloud_loop())]
        try:
            self.port = server.sockets[0].getsockname()[1]
            self._started.set()
            await self._stop_event.wait()
        finally:
            for t in tasks:
                t.cancel()
            server.close()  # closes every connection (1001 going away)
            try:
                await asyncio.wait_for(server.wait_closed(), 3.0)
            except TimeoutError:
                LOGGER.warning("bridge: connections did not close within 3 s")
            for client in list(b.clients):
                client.close()
            await asyncio.gather(*tasks, return_exceptions=True)

    def stop(self, timeout: float = 5.0) -> None:
        """Closes every connection and the server; idempotent. Waits at most ``timeout`` s."""
        if self._stopped:
            return
        self._stopped = True
        loop, ev = self._bridge.loop, self._stop_event
        if loop is not None and ev is not None and not loop.is_closed():
            try:
                loop.call_soon_threadsafe(ev.set)
            except RuntimeError:  # the loop already ended
                pass
        if self._thread is not None:
            self._thread.join(timeout)
            if self._thread.is_alive():
                LOGGER.warning("bridge thread still running %s s after stop()", timeout)
        self._bridge.arm.shutdown(wait=False, cancel_futures=True)
        self._bridge.camera.shutdown(wait=False, cancel_futures=True)

    def __enter__(self) -> BridgeHandle:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


def serve(
    driver: Driver,
    host: str = "127.0.0.1",
    port: int = 9090,
    config: RosConfig = RosConfig(),  # noqa: B008 - frozen, so one shared default is safe
    start_timeout: float = 10.0,
) -> BridgeHandle:
    """Starts serving ``driver`` on ``ws://host:port`` (``port=0``: a free port, see ``.port``).

    The driver must already be connected; the bridge neither connects nor closes it. Returns once
    the server listens; raises ``OSError`` if it cannot bind.
    """
    handle = BridgeHandle(_Bridge(driver, config), host)
    handle._start(port, start_timeout)
    return handle


def build_parser(
    add_arguments: Callable[[argparse.ArgumentParser], None] | None = None,
) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="miil bridge",
        description=(
            "Serve a driver (by default the simulated PA-10) over the rosbridge v2 websocket protocol: "
            "/joint_states, /ft_sensor/wrench, /robot/protective_stop, /camera/depth/points out; "
            "/arm_controller/joint_trajectory in; /robot/stop and /robot/recover services. "
            "Runs until interrupted (Ctrl-C) or --duration ends."
        ),
    )
    p.add_argument(
        "--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1: this machine only)"
    )
    p.add_argument(
        "--port", type=int, default=None, help="port (default: [ros] port of --config, else 9090; 0: any)"
    )
    p.add_argument(
        "--config", default=None, help="TOML file; its [ros] table overrides names, rates and timeouts"
    )
    p.add_argument(
        "--duration",
        type=float,
        default=None,
        help="stop after this many seconds (default: run until interrupted)",
    )
    if add_arguments is not None:
        add_arguments(p)
    return p


def main(
    argv: list[str] | None = None,
    make_driver: Callable[[argparse.Namespace], Driver] | None = None,
    add_arguments: Callable[[argparse.ArgumentParser], None] | None = None,
) -> int:
    """``miil bridge``: serve ``make_driver(args)`` until SIGINT/SIGTERM or ``--duration``.

    ``make_driver`` builds the driver from the parsed arguments (``add_arguments`` may add the
    driver's own options to the parser). The driver is connected before serving and closed after.
    """
    parser = build_parser(add_arguments)
    args = parser.parse_args(argv)
    if make_driver is None:
        parser.error("no driver to serve: the caller must pass make_driver")
    try:
        config = RosConfig.from_toml(args.config) if args.config else RosConfig()
    except (OSError, ValueError) as e:
        parser.error(str(e))
    port = config.port if args.port is None else args.port
    done = threading.Event()
    previous = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, lambda *_: done.set())
    driver = make_driver(args)
    driver.connect()
    try:
        with serve(driver, args.host, port, config) as handle:
            print(f"rosbridge v2 serving {type(driver).__name__} on {handle.url}", flush=True)
            done.wait(args.duration)
    finally:
        driver.close()
        for sig, old in previous.items():
            signal.signal(sig, old)
    return 0
