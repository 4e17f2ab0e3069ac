"""The physics study's memory, estimated before anything is compiled (as the abstract study's
``check_memory``): a lower bound of what one chunk of scenes holds at once, checked against what the
machine has, so that ``--segments 100000`` or ``--width 100000 --height 100000`` are one line naming
what fits instead of JAX's RESOURCE_EXHAUSTED or NumPy's out-of-memory traceback.

    need = memory_needed(scenes=200, segments=30, width=64, height=48, views=3)   # bytes
    check_memory(scenes=200, segments=30, width=64, height=48, views=3)            # ValueError if too much

The bound counts only arrays every step must hold for each scene of a chunk (``scenes``: ``--batch``,
or both policies' ``2 x --trials``): the camera's images (``views`` x ``width`` x ``height`` pixels:
points and colours as float32, depth, validity: ``BYTES_PER_PIXEL``), the k-means distances of the
downsampled cloud to the segments (``max_points`` x K float32) and the planner's counts and posterior
(K x K x 5 float32). The real run needs more (MuJoCo's or MJX's state, the ray casts, XLA's
temporaries), so a refusal is certain and a pass is not a promise.
"""

from __future__ import annotations

import os
import resource

from miil_jax.episode import EpisodeConfig

__all__ = ["BYTES_PER_EDGE", "BYTES_PER_PIXEL", "check_memory", "memory_available", "memory_needed"]

BYTES_PER_PIXEL = 29  # points (3 x float32), colours (3 x float32), depth (float32), valid (bool)
BYTES_PER_EDGE = 20  # counts (n, N, m, M as float32) and the posterior (float32) of a pair of segments
MAX_POINTS = EpisodeConfig().max_points  # the downsampled cloud's rows


def memory_needed(scenes: int, segments: int, width: int, height: int, views: int = 3,
                  max_points: int = MAX_POINTS) -> int:  # fmt: skip
    """A lower bound of the bytes a chunk of ``scenes`` scenes holds at once (module docstring)."""
    pixels = int(views) * int(width) * int(height)
    k = int(segments)
    per_scene = pixels * BYTES_PER_PIXEL + int(max_points) * k * 4 + k * k * BYTES_PER_EDGE
    return int(scenes) * per_scene


def _meminfo_available() -> int | None:
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def _cgroup_available() -> int | None:
    try:
        with open("/sys/fs/cgroup/memory.max") as f:
            limit = f.read().strip()
        with open("/sys/fs/cgroup/memory.current") as f:
            used = int(f.read().strip())
    except (OSError, ValueError):
        return None
    return None if limit == "max" else max(0, int(limit) - used)


def _address_space_available() -> int | None:
    soft, _ = resource.getrlimit(resource.RLIMIT_AS)
    if soft == resource.RLIM_INFINITY:
        return None
    try:
        with open(f"/proc/{os.getpid()}/status") as f:
            size = next(int(line.split()[1]) * 1024 for line in f if line.startswith("VmSize:"))
    except (OSError, StopIteration, ValueError):
        size = 0
    return max(0, soft - size)


def memory_available() -> tuple[int | None, str]:
    """Bytes still usable and where that limit comes from: the accelerator's memory (JAX's
    ``bytes_limit`` less what is in use), else the least of the host's available memory, the
    cgroup's limit and the address-space limit (``ulimit -v``); ``(None, "unknown")`` if none is known.
    (The abstract study's memory check uses it too.)"""
    import jax

    device = jax.local_devices()[0]
    stats = device.memory_stats() or {}
    if "bytes_limit" in stats:
        return stats["bytes_limit"] - stats.get("bytes_in_use", 0), f"{device.device_kind} memory"
    found = [
        (v, name)
        for v, name in (
            (_meminfo_available(), "available host memory"),
            (_cgroup_available(), "the cgroup's memory limit"),
            (_address_space_available(), "the address-space limit (ulimit -v)"),
        )
        if v is not None
    ]
    return min(found) if found else (None, "unknown")


def _gib(n: float) -> str:
    return f"{n / 2**30:.3g} GiB"


def check_memory(scenes: int, segments: int, width: int, height: int, views: int = 3, *,
                 available: tuple[int | None, str] | None = None, batch: str = "--batch") -> int:  # fmt: skip
    """Raises ``ValueError`` (one line) when ``memory_needed`` is more than ``available`` (default
    ``memory_available()``), saying what fits: fewer scenes per chunk (``batch`` names the option),
    fewer segments, or a smaller image. Returns the bytes needed."""
    need = memory_needed(scenes, segments, width, height, views)
    have, where = memory_available() if available is None else available
    if have is None or need <= have:
        return need
    per_scene = need // max(1, int(scenes))
    fits = []
    if have >= per_scene:
        fits.append(f"{batch} {have // per_scene} (scenes per chunk)")
    k_fit = _largest(lambda k: memory_needed(scenes, k, width, height, views) <= have, int(segments))
    if k_fit >= 2:
        fits.append(f"--segments {k_fit}")
    side = _largest(lambda s: memory_needed(scenes, segments, s * width // height or 1, s, views) <= have,
                    int(height))  # fmt: skip
    if side >= 4 and side * width // height >= 4:
        fits.append(f"--width {side * width // height} --height {side}")
    what = " or ".join(fits) if fits else "nothing at these sizes"
    raise ValueError(
        f"{scenes} scenes of {segments} segments and {views} views of {width} x {height} pixels need at "
        f"least {_gib(need)} at once; {where} has {_gib(have)}: what fits is {what}"
    )


def _largest(fits, start: int) -> int:
    """The largest n in [0, start] with ``fits(n)`` (``fits`` monotone), by bisection."""
    lo, hi = 0, max(0, start)
    while lo < hi:
        mid = (lo + hi + 1) // 2
        if fits(mid):
            lo = mid
        else:
            hi = mid - 1
    return lo
