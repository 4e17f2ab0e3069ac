"""``StampClock``: a sender's header stamps mapped to this process's ``time.monotonic()``.

    clock = StampClock(window=0.5, jump=1.0)
    clock.sample(stamp, arrival)            # one message: its header stamp, when it arrived
    local = clock.to_local(stamp, arrival)  # that stamp on the local clock

A ROS header stamp is on the sender's clock (wall time for ``hw.ros.server``'s default and for ROS
drivers, possibly of another machine; simulated time with the bridge's ``stamp_clock =
"driver"``), so it is mapped: ``local = stamp + offset``, where ``offset`` is the smallest
``arrival - stamp`` of the samples of the last ``window`` s (the least delayed message: a mapped
stamp is late by that message's transport delay, never early, and never later than its own
arrival). The estimate restarts on ``reset`` (a new connection) and when ``arrival - stamp``
jumps up by more than ``jump`` s (a restarted simulator, a wall clock set back). A stamp of zero
means "unset" and maps to the arrival time. Thread-safe.
"""

from __future__ import annotations

import collections
import threading

__all__ = ["StampClock"]


class StampClock:
    """Maps a sender's stamps to ``time.monotonic()``: the least-delayed message of a sliding window."""

    def __init__(self, window: float = 0.5, jump: float = 1.0):
        self.window, self.jump = window, jump
        self._samples: collections.deque = collections.deque()  # (arrival, offset), offsets increasing
        self._lock = threading.Lock()

    def reset(self) -> None:
        """Forgets every sample (a new connection: the sender's clock may differ)."""
        with self._lock:
            self._samples.clear()

    def sample(self, stamp: float, arrival: float) -> None:
        """Takes one message stamped ``stamp`` (the sender's clock, s) that arrived at ``arrival``
        (``time.monotonic()``, s) into the offset estimate. A stamp <= 0 (unset) is ignored; an offset
        more than ``jump`` s above the best one of the window restarts the estimate.
        """
        if stamp <= 0.0:
            return
        o = arrival - stamp
        with self._lock:
            s = self._samples
            if s and o - s[0][1] > self.jump:  # the sender's clock jumped back (or a very late message)
                s.clear()
            while s and s[-1][1] >= o:
                s.pop()
            s.append((arrival, o))
            while s[0][0] < arrival - self.window and len(s) > 1:
                s.popleft()

    def to_local(self, stamp: float, arrival: float) -> float:
        """``stamp`` on the local clock (``arrival`` if unset or nothing sampled yet)."""
        if stamp <= 0.0:
            return arrival
        with self._lock:
            if not self._samples:
                return arrival
            return min(stamp + self._samples[0][1], arrival)  # never later than it arrived
