"""Where the bridge calls its driver, and how it stamps what it read: ``DriverThreads``.

    threads = DriverThreads(driver, config, dialect)
    threads.loop = asyncio.get_running_loop()          # before any call
    joints, t = await threads.on_arm(driver.joint_state)
    header = threads.header("js", "base_link", t, threads.clocks())

Driver calls never run on the bridge's asyncio loop: ``joint_state``, ``wrench``,
``protective_stop``, ``send_trajectory``, ``stop`` and ``recover`` (and ``now`` beside them) run
one at a time on one thread, ``arm_pool``; ``cloud`` runs on its own, ``camera_pool`` (it may block
while a frame is taken), so the driver must allow ``cloud`` (and ``now``) concurrently with the
rest. The owner shuts both down (``shutdown``, called by ``hw.ros.server.BridgeHandle.stop``).

Stamps: with ``stamp_clock = "wall"`` (default) a header stamp is ROS-style wall time: the
``time.time()`` at which the bridge read the value, minus the value's age on the driver's clock
(``driver.now() - stamp``). A simulator that runs slower or faster than real time, or stalls,
thus still gives stamps that advance with the wall clock and tell how old a reading is. With
``"driver"`` a stamp is the driver's own time unchanged (simulated seconds for the simulator).
``hw.ros.client.RosDriver`` maps either to its own clock (``hw.ros.stamp_clock``).
"""

from __future__ import annotations

import asyncio
import collections
import concurrent.futures
import logging
import time

from hw.ros.dialect import Dialect
from hw.ros.settings import RosConfig
from robots.interface import Driver

__all__ = ["DriverThreads"]

LOGGER = logging.getLogger(__name__)


class DriverThreads:
    """The driver's two one-thread pools (``arm_pool``, ``camera_pool``), the loop that awaits
    them, the driver errors counted by kind, and the header stamps of what was read."""

    def __init__(self, driver: Driver, config: RosConfig, dialect: Dialect):
        self.driver, self.config, self.dialect = driver, config, dialect
        self.arm_pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="bridge-arm")
        self.camera_pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="bridge-camera")
        self.loop: asyncio.AbstractEventLoop | None = None
        self.seq: collections.Counter = collections.Counter()  # header seq per stream key
        self.errors: collections.Counter = collections.Counter()  # driver errors by kind, logged once each

    async def on_arm(self, fn, *args):
        """``fn(*args)`` on the arm thread, awaited: every driver call but ``cloud`` goes this way."""
        return await self.loop.run_in_executor(self.arm_pool, fn, *args)

    async def on_camera(self, fn, *args):
        """``fn(*args)`` on the camera thread, awaited (``driver.cloud`` and what encodes it)."""
        return await self.loop.run_in_executor(self.camera_pool, fn, *args)

    def shutdown(self) -> None:
        """Ends both pools without waiting (calls still queued are cancelled)."""
        self.arm_pool.shutdown(wait=False, cancel_futures=True)
        self.camera_pool.shutdown(wait=False, cancel_futures=True)

    def driver_error(self, where: str, e: Exception) -> None:
        """Counts a driver failure in ``where`` by its type; logs the first of each kind only."""
        key = (where, type(e).__name__)
        self.errors[key] += 1
        if self.errors[key] == 1:
            LOGGER.warning(
                "driver.%s failed (%s: %s); further such errors are counted, not logged", where, *key[1:], e
            )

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
        ``seq`` counted per ``key`` (one counter per topic), spelled by the dialect.
        """
        self.seq[key] += 1
        return self.dialect.header(frame_id, self.stamp(t, clocks), self.seq[key])

    def next_seq(self, key: str) -> int:
        """The next ``seq`` of ``key`` (for messages that build their header themselves)."""
        self.seq[key] += 1
        return self.seq[key]
