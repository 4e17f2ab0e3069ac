"""The bridge's topics and subscription streams: ``Topics``, ``Peer`` (one websocket client), ``Stream``.

    topics = Topics(published={"/joint_states": "sensor_msgs/JointState"}, subscribed={...})
    peer = Peer(topics, ws)                      # one client of the bridge
    topics.subscribe(peer, "/joint_states", sid="s1", throttle_ms=0, queue_length=0, ...)
    topics.publish("/joint_states", msg)         # offered to every stream of the topic
    peer.close()                                 # its streams end, its tasks are cancelled

A ``Stream`` is one peer's subscription(s) to one topic: a bounded queue (``queue_length`` 0: only
the newest message waits; N: up to N, the oldest dropped) drained by one task, at most one message
per ``throttle_rate`` ms. Several subscriptions of one peer to one topic share one stream (lowest
throttle, longest queue), as in rosbridge. A published message (``Outgoing``) is encoded once per
compression (``"cbor"``: CBOR bytes, otherwise JSON text), however many peers receive it.

Everything here runs on the bridge's asyncio loop (``hw.ros.protocol``), except
``Outgoing.encoded``, which the camera thread may call ahead of the loop.
"""

from __future__ import annotations

import asyncio
import collections
import logging
import threading
from typing import Any

from hw.ros.codec import encode_cbor, encode_json

__all__ = ["LEVELS", "Outgoing", "Peer", "Stream", "Topics"]

LOGGER = logging.getLogger(__name__)

LEVELS = {"none": 0, "error": 1, "warning": 2, "info": 3}  # a peer's set_level: what it is sent


class Outgoing:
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


class Stream:
    """One peer's subscription(s) to one topic: a bounded queue drained by one task."""

    def __init__(self, peer: Peer, topic: str):
        self.peer, self.topic = peer, topic
        self.ids: dict[Any, tuple[int, int]] = {}  # subscription id -> (throttle_rate ms, queue_length)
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

    def offer(self, out: Outgoing) -> None:
        """Queues ``out`` for this peer (the oldest waiting message goes if the queue is full)."""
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
                await self.peer.send(data)
                if self.throttle > 0:
                    await asyncio.sleep(self.throttle)


class Peer:
    """One websocket client: its status level, its streams by topic, the topics it advertised, the
    fragments of its messages still being reassembled, the tasks it spawned, and its heartbeat.
    """

    def __init__(self, topics: Topics, ws):
        self.topics, self.ws = topics, ws
        self.level = "error"
        self.streams: dict[str, Stream] = {}
        self.advertised: dict[str, str] = {}  # topic -> type
        self.fragments: dict[Any, dict[int, str]] = {}
        self.tasks: set[asyncio.Task] = set()
        self.send_lock = asyncio.Lock()
        self.closed = False
        self.heartbeat: float | None = None  # loop time of its last heartbeat or command; None: sent none
        self.heartbeat_stopped = False  # the arm was stopped for this silence already

    async def send(self, data: str | bytes) -> None:
        """Sends one frame (text or binary), one at a time; after a failed send the peer is closed
        and further sends are dropped (the handler cleans up).
        """
        if self.closed:
            return
        try:
            async with self.send_lock:
                await self.ws.send(data)
        except Exception:  # the connection went away; the handler cleans up
            self.closed = True

    async def send_json(self, message: dict) -> None:
        """Sends ``message`` as one JSON text frame."""
        await self.send(encode_json(message))

    async def status(self, level: str, msg: str, id_: Any = None) -> None:
        """Sends a ``status`` message (``level`` one of ``error``, ``warning``, ``info``) with the
        request's ``id`` if given, unless the peer's ``set_level`` filters that level out.
        """
        if LEVELS[level] > LEVELS[self.level]:
            return
        out = {"op": "status", "level": level, "msg": msg}
        if id_ is not None:
            out["id"] = id_
        await self.send_json(out)

    def spawn(self, coro) -> None:
        """Runs ``coro`` as a task of this peer (cancelled when the peer closes)."""
        task = asyncio.get_running_loop().create_task(coro)
        self.tasks.add(task)
        task.add_done_callback(self.tasks.discard)

    def close(self) -> None:
        """Marks the peer closed, ends its streams and cancels its tasks; idempotent."""
        self.closed = True
        for stream in self.streams.values():
            stream.task.cancel()
            self.topics.streams[stream.topic].discard(stream)
        self.streams.clear()
        for task in list(self.tasks):
            task.cancel()


class Topics:
    """The bridge's topics (``published`` and ``subscribed``: topic -> type, its own), the peers'
    advertised ones, and every stream by topic."""

    def __init__(self, published: dict[str, str], subscribed: dict[str, str]):
        self.published, self.subscribed = dict(published), dict(subscribed)
        self.peers: set[Peer] = set()
        self.streams: dict[str, set[Stream]] = collections.defaultdict(set)

    def type_of(self, topic: str) -> str | None:
        """The type of ``topic``: the bridge's own published or subscribed topics first, then those
        a peer advertised; None for an unknown topic.
        """
        if topic in self.published:
            return self.published[topic]
        if topic in self.subscribed:
            return self.subscribed[topic]
        for peer in self.peers:
            if topic in peer.advertised:
                return peer.advertised[topic]
        return None

    def everything(self) -> dict[str, str]:
        """Every topic known now and its type: published, subscribed and peer-advertised ones."""
        topics = {**self.published, **self.subscribed}
        for peer in self.peers:
            topics.update(peer.advertised)
        return topics

    def wanted(self, topic: str) -> bool:
        """Whether some peer subscribes to ``topic`` now."""
        return bool(self.streams.get(topic))

    def compressions(self, topic: str) -> set[str]:
        """The compressions ``topic``'s streams want now."""
        return {s.compression for s in self.streams.get(topic, ())}

    def publish(self, topic: str, msg: dict | Outgoing) -> None:
        """Offers ``msg`` (a message dict, or an already built ``Outgoing``) to every stream of
        ``topic``; it is encoded once per compression, by the first stream that sends it.
        """
        out = msg if isinstance(msg, Outgoing) else Outgoing(topic, msg)
        for stream in list(self.streams.get(topic, ())):
            stream.offer(out)

    def subscribe(self, peer: Peer, topic: str, sid: Any, throttle_ms: int, queue_length: int,
                  type_: str | None, compression: str) -> Stream:  # fmt: skip
        """Adds subscription ``sid`` of ``peer`` to its stream of ``topic`` (made on the first)."""
        stream = peer.streams.get(topic)
        if stream is None:
            stream = peer.streams[topic] = Stream(peer, topic)
            self.streams[topic].add(stream)
        stream.ids[sid] = (int(throttle_ms), int(queue_length))
        stream.type = type_
        stream.compression = compression
        stream.retune()
        return stream

    def unsubscribe(self, peer: Peer, topic: str, sid: Any) -> bool:
        """Drops subscription ``sid`` (None: all) of ``peer`` to ``topic``; the stream ends with its
        last subscription. False if there is no such subscription."""
        stream = peer.streams.get(topic)
        if stream is None or (sid is not None and sid not in stream.ids):
            return False
        if sid is None:
            stream.ids.clear()
        else:
            del stream.ids[sid]
        if stream.ids:
            stream.retune()
            return True
        stream.task.cancel()
        self.streams[topic].discard(stream)
        del peer.streams[topic]
        return True
