"""A rosbridge v2 websocket server for a ``robots.interface.Driver``: ``serve``.

    with serve(driver, host="127.0.0.1", port=9090) as bridge:     # asyncio server, own thread
        ...                                                        # roslibpy / RosDriver talk to it

What is served and how each client message is answered is ``hw.ros.protocol.Bridge``; this module
runs one behind a ``websockets`` server on an asyncio loop in its own thread: it binds the port,
pings every client (``command_watchdog``), caps frames at ``FRAME_LIMIT_BYTES`` (those over
``max_message_bytes`` are answered unread), and on ``stop()``
closes every connection. The ``miil bridge`` command around ``serve`` is ``studies.bridge``.
"""

from __future__ import annotations

import asyncio
import logging
import threading
from collections.abc import Callable

from hw.ros.protocol import FRAME_LIMIT_BYTES, Bridge
from hw.ros.settings import RosConfig
from robots.interface import Driver

__all__ = ["BridgeHandle", "serve"]

LOGGER = logging.getLogger(__name__)


class BridgeHandle:
    """A running bridge: ``host``, ``port`` (the bound one, also for ``port=0``), ``url``, ``stop()``."""

    def __init__(self, bridge: Bridge, host: str):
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
        """``ws://host:port`` of the running server (the bound port, also after ``port=0``)."""
        return f"ws://{self.host}:{self.port}"

    @property
    def clients(self) -> int:
        """How many websocket clients are connected now."""
        return len(self._bridge.clients)

    @property
    def running(self) -> bool:
        """Whether the server's thread is alive and ``stop()`` has not been called."""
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
            # Frames up to FRAME_LIMIT_BYTES are received, and those over max_message_bytes answered
            # with a status unread (Bridge.receive); only larger ones close the connection (1009).
            max_size=max(FRAME_LIMIT_BYTES, b.config.max_message_bytes),
            max_queue=64,
            # Keepalive: a client that answers no ping within the watchdog is dropped (and, if it
            # commanded the arm, the arm stopped): a frozen or unplugged commander.
            ping_interval=b.config.command_watchdog / 2,
            ping_timeout=b.config.command_watchdog / 2,
            close_timeout=b.config.command_watchdog / 2,  # a frozen client never answers the close either
        )
        tasks = [b.loop.create_task(coro) for coro in b.loops()]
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
        self._bridge.shutdown()

    def abort_goal(self, error_code: int = -4, error_string: str = "aborted by the controller") -> bool:
        """Test hook: the simulated controller aborts the active FollowJointTrajectory goal with
        ``error_code`` and ``error_string`` (the arm stops). False if no goal runs."""
        return self._bridge.abort_goal(error_code, error_string)

    @property
    def bridge(self) -> Bridge:
        """The ``hw.ros.protocol.Bridge`` served (its goals, its clients)."""
        return self._bridge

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
    *,
    transforms: Callable | None = None,
    static_transforms=(),
) -> BridgeHandle:
    """Starts serving ``driver`` on ``ws://host:port`` (``port=0``: a free port, see ``.port``).

    ``transforms(joints) -> [(parent, child, (4, 4))]`` are the moving links published on
    ``/tf`` (at the arm's joint state), ``static_transforms`` those on ``/tf_static``; without
    either the bridge publishes no tf. The driver must already be connected; the bridge neither
    connects nor closes it. Returns once the server listens; raises ``OSError`` if it cannot bind.
    """
    handle = BridgeHandle(Bridge(driver, config, transforms, static_transforms), host)
    handle._start(port, start_timeout)
    return handle
