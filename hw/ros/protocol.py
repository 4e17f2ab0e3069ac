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
``Bridge`` methods run on that loop. The seams, each its own module: ``hw.ros.streams`` (topics,
peers, subscription streams), ``hw.ros.publishers`` (state, clouds, tf), ``hw.ros.action_server``
(FollowJointTrajectory and recovery goals, ROS 1 or ROS 2), ``hw.ros.services`` (stop, recover,
rosapi), ``hw.ros.commander`` (who commands the arm, the watchdogs); driver calls run off the loop
on ``hw.ros.driver_threads``'s threads, which also make the header stamps (``stamp_clock =
"wall"`` or ``"driver"``). ``hw.ros.dialect`` holds the ROS 1 / ROS 2 difference, chosen once from
``ros_version``. This module parses each frame and dispatches its op to them.

Frames are encoded and decoded by ``hw.ros.codec`` (``PointCloud2`` by ``hw.ros.pointcloud2``),
each published message once per compression however many clients receive it.
"""

from __future__ import annotations

import json
import logging
import re
from collections.abc import Callable
from typing import Any

from hw.ros.action_server import action_server, refusal
from hw.ros.codec import HAS_CBOR, ProtocolError, decode_cbor
from hw.ros.commander import Commander
from hw.ros.dialect import dialect_for
from hw.ros.driver_threads import DriverThreads
from hw.ros.publishers import Publishers
from hw.ros.services import Services
from hw.ros.settings import RosConfig
from hw.ros.streams import LEVELS, Peer, Topics
from robots.interface import Driver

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


def parse(raw: str | bytes) -> dict:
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


def _own_topics(config: RosConfig, with_tf: bool) -> tuple[dict[str, str], dict[str, str]]:
    """The topics the bridge publishes and those it takes (topic -> type), actions' aside."""
    c = config
    published = {
        c.joint_states_topic: c.joint_states_type,
        c.wrench_topic: c.wrench_type,
        c.protective_stop_topic: c.protective_stop_type,
        c.cloud_topic: c.cloud_type,
    }
    if with_tf:
        published[c.tf_topic] = c.tf_type
        published[c.tf_static_topic] = c.tf_type
    subscribed = {c.trajectory_topic: c.trajectory_type}
    if c.heartbeat_topic:
        subscribed[c.heartbeat_topic] = c.heartbeat_type
    return published, subscribed


class Bridge:
    """The rosbridge v2 protocol for one ``driver`` (connected; the bridge neither connects nor
    closes it) with the names, rates and timeouts of ``config`` (module docstring).

    ``handler(ws)`` serves one client; ``loops()`` are the coroutines to run as tasks beside the
    handlers (the periodic publishers, the action monitor, the heartbeat watchdog); ``loop`` must
    be set to the running event loop before any of them runs. Driver calls go to ``threads``'
    two one-thread pools, which the owner shuts down (``hw.ros.server.BridgeHandle.stop``).

    Args:
      driver: the ``robots.interface.Driver`` served.
      config: a ``hw.ros.settings.RosConfig``.
      transforms: ``joints -> [(parent, child, (4, 4))]``, the moving links of ``/tf`` (None: no /tf).
      static_transforms: ``[(parent, child, (4, 4))]`` of ``/tf_static``.
    """

    def __init__(self, driver: Driver, config: RosConfig, transforms: Callable | None = None,
                 static_transforms=()):  # fmt: skip
        self.driver, self.config = driver, config
        self.threads = DriverThreads(driver, config, dialect_for(config.ros_version))
        static_transforms = list(static_transforms)
        self.topics = Topics(*_own_topics(config, transforms is not None or bool(static_transforms)))
        self.publishers = Publishers(self.threads, self.topics, transforms, static_transforms)
        self.actions = action_server(self.threads, self.topics)
        self.commander = Commander(self.threads, end_active=self.actions.end_active)
        self.services = Services(self.threads, self.topics, after_stop=self.actions.end_active)

    @property
    def loop(self):
        """The running event loop the bridge is served on."""
        return self.threads.loop

    @loop.setter
    def loop(self, loop) -> None:
        self.threads.loop = loop

    @property
    def clients(self) -> set[Peer]:
        """The connected peers."""
        return self.topics.peers

    @property
    def published(self) -> dict[str, str]:
        """The topics the bridge publishes -> type."""
        return self.topics.published

    @property
    def subscribed(self) -> dict[str, str]:
        """The topics the bridge takes -> type."""
        return self.topics.subscribed

    @property
    def goals(self) -> dict:
        """``(action, goal id) -> hw.ros.actions.Goal``, finished ones for a while."""
        return self.actions.goals

    def loops(self) -> list:
        """The coroutines to run as tasks beside the handlers, until cancelled."""
        return [*self.publishers.loops(), self.actions.action_loop(), self.commander.heartbeat_loop()]

    def abort_goal(self, error_code: int = -4, error_string: str = "aborted by the controller",
                   timeout: float = 5.0) -> bool:  # fmt: skip
        """Test hook, from any thread: ``hw.ros.action_server.ActionServer.abort_goal``."""
        return self.actions.abort_goal(error_code, error_string, timeout)

    def shutdown(self) -> None:
        """Ends the driver's threads (``DriverThreads.shutdown``)."""
        self.threads.shutdown()

    # ---- one client

    async def handler(self, ws) -> None:
        """Serves one websocket client until it leaves (``ws``: async-iterable frames and
        ``send``); then ends its streams and, if the arm last took a trajectory from it, stops the arm.
        """
        peer = Peer(self.topics, ws)
        self.topics.peers.add(peer)
        try:
            async for raw in ws:
                await self.receive(peer, raw)
        except Exception as e:  # ConnectionClosed and the like: this client is gone
            LOGGER.debug("client %s left: %s", getattr(ws, "remote_address", "?"), e)
        finally:
            peer.close()
            self.topics.peers.discard(peer)
            self.actions.peer_left(peer)
            await self.commander.peer_left(peer)

    async def receive(self, peer: Peer, raw: str | bytes) -> None:
        """Handles one frame of ``peer``: a ``ProtocolError`` (or any other failure) is answered with an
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
                await peer.send_json(refusal(seen.get("id"), seen["action"], why))
            await peer.status("error", why, seen.get("id"))
            return
        id_ = None
        try:
            msg = parse(raw)
            id_ = msg.get("id")
            await self.dispatch(peer, msg)
        except ProtocolError as e:
            await peer.status("error", str(e), id_)
        except Exception as e:  # a bug here must not end the connection
            LOGGER.exception("bridge failed on a client message")
            await peer.status("error", f"internal error: {type(e).__name__}: {e}", id_)

    async def dispatch(self, peer: Peer, msg: dict) -> None:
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
        await handler(peer, msg)

    # ---- the ops

    async def op_fragment(self, peer: Peer, msg: dict) -> None:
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
        parts = peer.fragments.setdefault(fid, {})
        parts[num] = data
        if sum(len(p) for p in parts.values()) > self.config.max_message_bytes:
            del peer.fragments[fid]
            raise ProtocolError(
                f"fragmented message {fid!r} larger than {self.config.max_message_bytes} bytes"
            )
        if len(parts) == total:
            del peer.fragments[fid]
            await self.receive(peer, "".join(parts[i] for i in range(total)))

    async def op_set_level(self, peer: Peer, msg: dict) -> None:
        """``set_level``: the lowest status level this peer gets (``none``, ``error``, ``warning``,
        ``info``).

        Raises:
          ProtocolError: another level.
        """
        level = _field(msg, "level", str)
        if level not in LEVELS:
            raise ProtocolError(f"level must be one of {list(LEVELS)}, got {level!r}")
        peer.level = level

    async def op_status(self, peer: Peer, msg: dict) -> None:
        """``status`` from a client: logged, not answered."""
        LOGGER.info("client status: %s", msg.get("msg"))

    def _refuse_output(self, topic: str, what: str) -> None:
        if topic in self.topics.published:
            raise ProtocolError(
                f"{what} {topic}: the bridge publishes it (the arm's own output); clients may not"
            )

    async def op_advertise(self, peer: Peer, msg: dict) -> None:
        """``advertise``: the peer may publish ``topic`` of ``type`` (answered with an ``info`` status).

        Raises:
          ProtocolError: one of the bridge's own output topics, or a known topic of another type.
        """
        topic, type_ = _field(msg, "topic", str), _field(msg, "type", str)
        self._refuse_output(topic, "advertise")
        known = self.topics.type_of(topic)
        if known is not None and known != type_:
            raise ProtocolError(f"topic {topic} has type {known}, not {type_}")
        peer.advertised[topic] = type_
        await peer.status("info", f"advertised {topic}", msg.get("id"))

    async def op_unadvertise(self, peer: Peer, msg: dict) -> None:
        """``unadvertise``: the peer no longer publishes ``topic`` (a warning if it never advertised it)."""
        topic = _field(msg, "topic", str)
        if peer.advertised.pop(topic, None) is None:
            await peer.status("warning", f"{topic} was not advertised by this client", msg.get("id"))

    async def op_publish(self, peer: Peer, msg: dict) -> None:
        """``publish``: a trajectory on the trajectory topic goes to the driver (``Commander``), a
        heartbeat to the watchdog, a ROS 1 goal or cancel to the action server; every published
        message is fanned out to the topic's subscribers.

        Raises:
          ProtocolError: a missing field, one of the bridge's output topics, a topic not advertised
            by this peer, or a trajectory that does not fit ``JointTrajectory``.
        """
        topic = _field(msg, "topic", str)
        body = _field(msg, "msg", dict)
        self._refuse_output(topic, "publish on")
        c = self.config
        if topic in self.topics.subscribed:
            if topic == c.heartbeat_topic:
                self.commander.beat(peer)
            elif topic == c.trajectory_topic:
                await self.commander.take_trajectory(peer, body, msg.get("id"))
            elif self.actions.takes(topic):
                self.accepted(peer, await self.actions.take_message(peer, topic, body))
            self.topics.publish(topic, body)  # whoever else listens (a monitor) sees it too
            return
        if topic not in peer.advertised:
            raise ProtocolError(f"publish on {topic}: advertise it first")
        self.topics.publish(topic, body)

    def accepted(self, peer: Peer, goal) -> None:
        """An accepted trajectory goal (None: none) makes its peer the arm's commander."""
        if goal is not None:
            self.commander.commanded(peer, float(goal.times[-1]))

    async def op_send_action_goal(self, peer: Peer, msg: dict) -> None:
        """``send_action_goal`` (ROS 2, ``hw.ros.action_server.OpActionServer``).

        Raises:
          ProtocolError: a missing field, an unknown action (an ``action_result`` with ``result``
            false is sent first), or the bridge speaking ROS 1 (its actions are topics then).
        """
        _field(msg, "action", str)
        self.accepted(peer, await self.actions.send_action_goal(peer, msg))

    async def op_cancel_action_goal(self, peer: Peer, msg: dict) -> None:
        """``cancel_action_goal`` (ROS 2): cancels goal ``id`` of ``action`` (a warning if none runs)."""
        await self.actions.cancel_action_goal(peer, _field(msg, "action", str), _field(msg, "id", str))

    async def op_subscribe(self, peer: Peer, msg: dict) -> None:
        """``subscribe``: a stream of ``topic`` for this peer (``throttle_rate`` ms, ``queue_length``,
        ``compression`` ``none`` or ``cbor``; ``png`` and ``cbor-raw``, and ``cbor`` without ``cbor2``,
        get a warning and JSON). Subscriptions of one peer to one topic share one stream.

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
        known = self.topics.type_of(topic)
        if known is None and type_ is None:
            raise ProtocolError(f"cannot subscribe to {topic}: unknown topic and no type given")
        if known is not None and type_ is not None and known != type_:
            raise ProtocolError(f"topic {topic} has type {known}, not {type_}")
        if comp == "cbor" and not HAS_CBOR:
            await peer.status("warning", "cbor2 is not installed here: sending JSON", sid)
            comp = "none"
        elif comp in ("png", "cbor-raw"):
            await peer.status("warning", f"compression {comp} is not implemented: sending JSON", sid)
            comp = "none"
        stream = self.topics.subscribe(peer, topic, sid, throttle, qlen, type_ or known, comp)
        if topic == self.config.tf_static_topic:
            await self.publishers.offer_static_tf(stream)
        if known is None:
            await peer.status("warning", f"{topic} has no publisher yet", sid)
        await peer.status("info", f"subscribed to {topic}", sid)

    async def op_unsubscribe(self, peer: Peer, msg: dict) -> None:
        """``unsubscribe``: drops subscription ``id`` (all of the peer's to ``topic`` without one);
        the stream ends with its last subscription. A warning if there is no such subscription.
        """
        topic = _field(msg, "topic", str)
        sid = _field(msg, "id", (str, int), required=False)
        if not self.topics.unsubscribe(peer, topic, sid):
            await peer.status("warning", f"no subscription {sid!r} to {topic}", sid)

    async def op_call_service(self, peer: Peer, msg: dict) -> None:
        """``call_service``: runs the service (``hw.ros.services``) as a task of the peer (a slow
        driver never holds up the peer's next messages) and answers with a ``service_response``.

        Raises:
          ProtocolError: an unknown service, or a ``type`` other than the service's (a failed
            ``service_response`` is sent first).
        """
        service = _field(msg, "service", str)
        args = _field(msg, "args", (dict, list), required=False, default={})
        id_ = msg.get("id")
        why = None
        if service not in self.services.table:
            why = f"unknown service {service}"
        else:
            type_, fn = self.services.table[service]
            given = msg.get("type")
            if isinstance(given, str) and given and given.split("/")[-1] != type_.split("/")[-1]:
                why = f"service {service} has type {type_}, not {given}"
        if why is not None:
            await self.respond(peer, service, id_, False, why)
            raise ProtocolError(why)

        async def run():
            try:
                ok, values = await fn(args)
            except Exception as e:
                ok, values = False, f"{type(e).__name__}: {e}"
            await self.respond(peer, service, id_, ok, values)

        peer.spawn(run())  # a slow service must not hold up the peer's next messages

    async def respond(self, peer: Peer, service: str, id_: Any, ok: bool, values: Any) -> None:
        """Sends a ``service_response`` (``result`` ``ok``, ``values``) for request ``id_`` of ``service``."""
        out = {"op": "service_response", "service": service, "values": values, "result": ok}
        if id_ is not None:
            out["id"] = id_
        await peer.send_json(out)

    async def op_service_response(self, peer: Peer, msg: dict) -> None:
        """``service_response`` from a client: a warning (this bridge calls no client services)."""
        await peer.status(
            "warning", "unexpected service_response: this bridge calls no client services", msg.get("id")
        )
