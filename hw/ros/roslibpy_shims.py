"""What ``hw.ros.client`` needs of roslibpy 2.1 that roslibpy does not offer as such.

    factory = factory_class("default", config)    # CBOR frames, status messages, back-off
    ros = make_ros(host, port, factory)            # a roslibpy.Ros, not connected yet
    t = topic(ros, "/joint_states", "sensor_msgs/JointState", "cbor", queue_length=1)
    close_ros(ros)                                 # stop reconnecting, close, end its log observer

- roslibpy 2.1 accepts only ``"none"`` and ``"png"`` subscriptions and drops binary frames:
  ``topic`` allows ``"cbor"``, and the protocol of ``factory_class`` decodes binary frames with
  ``hw.ros.codec.decode_cbor``;
- ``status`` messages, which roslibpy ignores, are emitted as the ``"status"`` event; a
  ``service_response`` that comes after its caller gave up is dropped quietly;
- the reconnection back-off runs from ``reconnect_initial_delay`` to ``reconnect_max_delay``;
- ``make_ros`` is ``Ros.__init__`` less its ``connect()``: listeners must be in place before the
  link can come up.
"""

from __future__ import annotations

import logging
import urllib.parse

from hw.ros.codec import decode_cbor
from hw.ros.settings import RosConfig

__all__ = ["close_ros", "factory_class", "make_ros", "protocol_of", "split_url", "topic"]

LOGGER = logging.getLogger(__name__)


def factory_class(transport: str, config: RosConfig):
    """roslibpy's factory for ``transport``, subclassed for CBOR frames, status messages and back-off."""
    from roslibpy import Message
    from roslibpy.comm import select_factory

    base = select_factory(None if transport == "default" else transport)

    class Protocol(base.protocol):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            self._message_handlers["status"] = self._handle_status
            self._message_handlers["service_response"] = self._handle_service_response_quietly

        def _handle_status(self, message):
            self.factory.emit("status", dict(message))

        def _handle_service_response_quietly(self, message):
            if message.get("id") in self._pending_service_requests:
                self._handle_service_response(message)
            else:  # answered after we gave up on it
                LOGGER.debug("late service response %s", message.get("id"))

        def onMessage(self, payload, isBinary):
            if not isBinary:
                return super().onMessage(payload, isBinary)
            try:
                message = Message(decode_cbor(payload))
                handler = self._message_handlers.get(message.get("op"))
                if handler is not None:
                    handler(message)
            except Exception:
                LOGGER.exception("could not handle a binary (CBOR) rosbridge message")

    attrs = {
        "protocol": Protocol,
        "initialDelay": config.reconnect_initial_delay,
        "delay": config.reconnect_initial_delay,
        "maxDelay": config.reconnect_max_delay,
        "factor": 2.0,
    }
    return type("MiilRosBridgeClientFactory", (base,), attrs)


def split_url(url: str) -> tuple[str, int]:
    """``ws://host[:port]`` -> ``(host, port)`` (port 9090 by default).

    Raises:
      ValueError: another scheme, or no host.
    """
    parts = urllib.parse.urlsplit(url)
    if parts.scheme != "ws" or not parts.hostname:
        raise ValueError(f"rosbridge url must be ws://host[:port], got {url!r}")
    return parts.hostname, parts.port or 9090


def make_ros(host: str, port: int, factory_cls):
    """A ``roslibpy.Ros`` on ``factory_cls``, not connected yet (``Ros.__init__`` of roslibpy 2.1 with
    our factory, less its ``connect()``: listeners must be in place before the link can come up)."""
    import roslibpy

    class Ros(roslibpy.Ros):
        def __init__(self):
            self._id_counter = 0
            self.factory = factory_cls(factory_cls.create_url(host, port, False))
            self.is_connecting = False

    return Ros()


def topic(ros, name: str, type_: str, compression: str, **kwargs):
    """A ``roslibpy.Topic`` that may ask for ``"cbor"`` (roslibpy 2.1 refuses it itself)."""
    import roslibpy

    class Topic(roslibpy.Topic):
        SUPPORTED_COMPRESSION_TYPES = ("png", "none", "cbor")

    return Topic(ros, name, type_, compression=compression, **kwargs)


def protocol_of(ros):
    """The open link's protocol object of ``ros`` (None while there is none)."""
    return getattr(ros.factory, "_proto", None) if ros is not None else None


def _stop_reconnecting(factory) -> None:
    if hasattr(factory, "stopTrying"):  # twisted's ReconnectingClientFactory
        from twisted.internet import reactor

        reactor.callFromThread(factory.stopTrying)
    else:  # roslibpy's asyncio factory
        factory._stop = True


def close_ros(ros) -> None:
    """Stops ``ros`` reconnecting, closes it, and ends the Twisted log observer roslibpy starts per
    connection; never raises."""
    try:
        _stop_reconnecting(ros.factory)
        ros.close(timeout=1.0)
    except Exception as e:  # closing an already dead link
        LOGGER.debug("rosbridge close: %s", e)
    observer = getattr(getattr(ros.factory, "_manager", None), "_log_observer", None)
    if observer is not None:
        try:
            observer.stop()
        except Exception:
            pass
