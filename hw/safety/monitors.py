"""The monitors that watch a motion while it runs, each with pure update methods (no threads, no
clock of their own: every time is given): ``ForceFilter`` (moving average of the force magnitude),
``Watchdog`` (the state stream is fresh) and ``Deadline`` (the motion takes no longer than planned,
with slack; ``push_deadline`` gives the seconds). ``hw.executor.Executor``'s watch loop feeds them.
"""

from __future__ import annotations

import collections
import math

import numpy as np

from hw.safety.limits import Limits, default_limits
from robots.interface import Plan

__all__ = ["Deadline", "ForceFilter", "Watchdog", "push_deadline"]


def push_deadline(plan: Plan, limits: Limits | None = None) -> float:
    """Seconds a push may take from its first command: the plan's last time (its duration from
    the start) times ``deadline_factor`` plus ``deadline_margin_s``."""
    limits = limits if limits is not None else default_limits()
    times = np.asarray(plan.times, dtype=float)
    duration = float(times[-1]) if times.size else 0.0
    if not math.isfinite(duration) or duration < 0:
        raise ValueError(f"plan duration {duration} s is not a finite time >= 0")
    return duration * limits.deadline_factor + limits.deadline_margin_s


class ForceFilter:
    """Moving average of the force magnitude over the last ``window_s`` seconds of readings.

    ``update(force, stamp)`` adds the reading ``|force - tare|`` (force (3,) N, or the first three
    entries of a wrench (6,)) stamped ``stamp`` s and returns the mean of every reading with
    ``stamp > latest - window_s`` (so a window always holds the latest reading). Stamps must not
    go backwards (``ValueError``). ``exceeded(limit)`` is True when that mean is over ``limit``: a
    single spike trips it only if it is above ``limit`` times the number of readings in the window
    (with a 1 kHz sensor and an 80 ms window, 80 readings); a sustained excess trips it within about
    one window. The first reading of a push is a window of one: a push that starts over the limit
    stops at once. A non-finite reading makes the mean non-finite for one window, and
    ``exceeded`` treats a non-finite mean as over any limit (fail safe). ``peak`` is the largest
    filtered value so far (``PushReport.peak_force``).
    """

    def __init__(self, window_s: float, tare: np.ndarray | None = None):
        if not (math.isfinite(window_s) and window_s > 0):
            raise ValueError(f"ForceFilter window_s must be positive and finite ({window_s})")
        self.window_s = float(window_s)
        self.tare = np.zeros(3) if tare is None else np.asarray(tare, dtype=float)[:3].copy()
        if self.tare.shape != (3,):
            raise ValueError(f"ForceFilter tare must be 3 numbers, got {np.shape(tare)}")
        self._readings: collections.deque[tuple[float, float]] = collections.deque()
        self.value = 0.0  # the filtered magnitude after the last update, N
        self.peak = 0.0

    def update(self, force: np.ndarray, stamp: float) -> float:
        """Adds one reading; returns the filtered magnitude (N)."""
        f = np.asarray(force, dtype=float).reshape(-1)
        if f.shape[0] not in (3, 6):
            raise ValueError(f"force must be (3,) or (6,), got {np.shape(force)}")
        stamp = float(stamp)
        if not math.isfinite(stamp):
            raise ValueError(f"reading stamp {stamp} is not finite")
        if self._readings and stamp < self._readings[-1][0]:
            raise ValueError(f"reading stamp {stamp} is before the previous one {self._readings[-1][0]}")
        self._readings.append((stamp, float(np.linalg.norm(f[:3] - self.tare))))
        while self._readings[0][0] <= stamp - self.window_s:
            self._readings.popleft()
        # A plain sum (no running total to drift); the window holds tens of readings.
        self.value = sum(m for _, m in self._readings) / len(self._readings)
        if math.isfinite(self.value):
            self.peak = max(self.peak, self.value)
        return self.value

    def exceeded(self, limit: float) -> bool:
        """Whether the filtered magnitude is over ``limit`` N (or not finite)."""
        return not self.value <= limit

    def reset(self) -> None:
        """Forgets every reading (a new push)."""
        self._readings.clear()
        self.value, self.peak = 0.0, 0.0


class Watchdog:
    """Is the stream fresh? ``feed(stamp)`` on every reading, ``expired(now)`` when the newest
    stamp fed (or ``start``) is more than ``timeout_s`` before ``now``.

    A watchdog never fed and given no ``start`` is expired (no data is not fresh data). A stamp
    older than the newest one fed does not make it younger.
    """

    def __init__(self, timeout_s: float, start: float | None = None):
        if not (math.isfinite(timeout_s) and timeout_s > 0):
            raise ValueError(f"Watchdog timeout_s must be positive and finite ({timeout_s})")
        self.timeout_s = float(timeout_s)
        self.last = None if start is None else float(start)

    def feed(self, stamp: float) -> None:
        """Records a reading stamped ``stamp`` s; a non-finite or older stamp than the newest is ignored."""
        stamp = float(stamp)
        if math.isfinite(stamp) and (self.last is None or stamp > self.last):
            self.last = stamp

    def expired(self, now: float) -> bool:
        """Whether the newest stamp (or ``start``) is more than ``timeout_s`` before ``now`` s, or
        nothing was ever fed and no ``start`` given.
        """
        return self.last is None or not (float(now) - self.last <= self.timeout_s)


class Deadline:
    """A push's time budget: ``passed(now)`` once more than ``seconds`` have gone since ``start``
    (same clock; ``push_deadline`` gives the seconds of a plan)."""

    def __init__(self, seconds: float, start: float):
        if not (math.isfinite(seconds) and seconds >= 0):
            raise ValueError(f"Deadline seconds must be finite and >= 0 ({seconds})")
        if not math.isfinite(start):
            raise ValueError(f"Deadline start {start} is not finite")
        self.seconds, self.start = float(seconds), float(start)

    def remaining(self, now: float) -> float:
        """Seconds left at ``now`` (same clock as ``start``); negative once the deadline has passed."""
        return self.start + self.seconds - float(now)

    def passed(self, now: float) -> bool:
        """Whether more than ``seconds`` have gone since ``start`` at ``now`` (or ``now`` is NaN)."""
        return not self.remaining(now) >= 0.0
