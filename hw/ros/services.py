"""The bridge's services: ``/robot/stop``, ``/robot/recover`` (std_srvs/Trigger) and ``rosapi``.

    services = Services(threads, topics, after_stop=server.end_active)
    type_, fn = services.table["/robot/stop"]
    ok, values = await fn(args)          # (result, values) of the service_response

- ``stop_service`` and ``recover_service`` -> ``driver.stop()`` / ``driver.recover()`` on the arm
  thread: ``success`` false with the error's text if the driver raises, and ``result`` false if it
  does not answer within ``service_timeout``; a stop also aborts the active goal (``after_stop``);
- each of ``recover_then`` answers success (the bridge's driver needs no second step);
- ``/rosapi/topics``, ``/rosapi/topic_type``, ``/rosapi/services``, ``/rosapi/service_type`` and
  ``/rosapi/get_time`` (roslibpy 2.1 calls none of them on ``run()``; they are there for
  ``Ros.get_topics()`` and the like).
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from typing import Any

from hw.ros.driver_threads import DriverThreads
from hw.ros.streams import Topics

__all__ = ["Services"]


class Services:
    """The bridge's services by name: ``table`` maps a name to ``(type, async fn(args) -> (ok, values))``."""

    def __init__(self, threads: DriverThreads, topics: Topics, after_stop: Callable[..., None]):
        self.threads, self.topics, self.after_stop = threads, topics, after_stop
        c = self.config = threads.config
        self.table: dict[str, tuple[str, Callable]] = {
            **({c.stop_service: (c.service_type, self.stop)} if c.stop_service else {}),
            **({c.recover_service: (c.service_type, self.recover)} if c.recover_service else {}),
            **{name: (c.service_type, self.ok) for name in c.recover_then},
            "/rosapi/topics": ("rosapi/Topics", self.rosapi_topics),
            "/rosapi/topic_type": ("rosapi/TopicType", self.rosapi_topic_type),
            "/rosapi/services": ("rosapi/Services", self.rosapi_services),
            "/rosapi/service_type": ("rosapi/ServiceType", self.rosapi_service_type),
            "/rosapi/get_time": ("rosapi/GetTime", self.rosapi_get_time),
        }

    async def trigger(self, fn, done: str) -> tuple[bool, Any]:
        """``fn()`` on the arm thread as a std_srvs/Trigger answer."""
        try:
            await asyncio.wait_for(self.threads.on_arm(fn), self.config.service_timeout)
        except TimeoutError:
            return False, f"the driver did not answer within {self.config.service_timeout} s"
        except Exception as e:
            return True, {"success": False, "message": f"{type(e).__name__}: {e}"}
        return True, {"success": True, "message": done}

    async def stop(self, args) -> tuple[bool, Any]:
        """``stop_service``: the arm stops, and the goal it followed is aborted."""
        out = await self.trigger(self.threads.driver.stop, "stopped")
        self.after_stop("ABORTED", -4, f"the arm was stopped ({self.config.stop_service})")
        return out

    async def recover(self, args) -> tuple[bool, Any]:
        """``recover_service``: ``driver.recover()``."""
        return await self.trigger(self.threads.driver.recover, "recovered")

    async def ok(self, args) -> tuple[bool, Any]:
        """One of ``recover_then``: success."""
        return True, {"success": True, "message": "done"}

    async def rosapi_topics(self, args):
        t = self.topics.everything()
        return True, {"topics": list(t), "types": list(t.values())}

    async def rosapi_topic_type(self, args):
        topic = args.get("topic") if isinstance(args, dict) else None
        return True, {"type": self.topics.everything().get(topic, "")}

    async def rosapi_services(self, args):
        return True, {"services": list(self.table)}

    async def rosapi_service_type(self, args):
        name = args.get("service") if isinstance(args, dict) else None
        return True, {"type": self.table[name][0] if name in self.table else ""}

    async def rosapi_get_time(self, args):
        clocks = await self.threads.on_arm(self.threads.clocks)
        t = self.threads.stamp(clocks[1], clocks)
        return True, {"time": self.threads.dialect.stamp(t)}
