"""Benchmark: point clouds through the rosbridge bridge (hw.ros.server) into RosDriver (hw.ros.client).

End to end, per compression ("none" = JSON text frames with base64 data, "cbor" = binary CBOR
frames with raw bytes): the bridge, in its own process by default, takes a new camera frame of
--points points from a driver as fast as it can (``--cloud-rate`` 1000 Hz), encodes it as a
sensor_msgs/PointCloud2, sends it over a websocket on 127.0.0.1; the RosDriver (roslibpy) receives
it and ``RosDriver.cloud(after)`` decodes it to arrays. Reported: clouds decoded per second,
megabytes per second on the wire, and the latency from the frame's stamp to the decoded arrays
(median and 95th percentile; both processes share CLOCK_MONOTONIC). Clouds the client was too slow
for are dropped by the bridge (newest frame wins), so clouds/s is the sustained end-to-end rate.

Also, in this process, per cloud: pointcloud2.encode, the JSON / CBOR envelope encoding, parsing
it back and pointcloud2.decode (medians over --repeats).

Prints one JSON object. Example::

    python benchmarks/bench_bridge.py                       # 100,000 points, 5 s per compression
    python benchmarks/bench_bridge.py --seconds 10 --compression none
    python benchmarks/bench_bridge.py --same-process        # bridge and client under one GIL
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import platform
import statistics
import time

import numpy as np

from hw.ros import codec
from hw.ros import pointcloud2 as pc2
from hw.ros import server as hb
from hw.ros.client import RosDriver
from hw.ros.settings import RosConfig
from robots.interface import StaleData

HOST = "127.0.0.1"


class CameraDriver:
    """A driver whose camera has a new frame (the same points, a new stamp) whenever asked."""

    def __init__(self, points: int, seed: int = 0):
        rng = np.random.default_rng(seed)
        self.points = rng.normal(size=(points, 3)).astype(np.float32)
        self.colors = rng.random((points, 3)).astype(np.float32)
        self.valid = rng.random(points) > 0.05

    def connect(self) -> None: ...

    def close(self) -> None: ...

    def now(self) -> float:
        return time.monotonic()

    def joint_state(self):
        return np.zeros(7), self.now()

    def wrench(self):
        return np.zeros(6), self.now()

    def protective_stop(self) -> bool:
        return False

    def send_trajectory(self, joints, times) -> None: ...

    def stop(self) -> None: ...

    def recover(self) -> None: ...

    def cloud(self, after: float):
        t = self.now()
        if not t > after:
            raise StaleData("no new frame")
        return self.points, self.colors, self.valid, t


CONFIG = RosConfig(state_rate=50.0, cloud_rate=1000.0, cloud_timeout=5.0, connect_timeout=10.0)


def bridge_config(cloud_rate: float) -> RosConfig:
    return RosConfig(**{**CONFIG.__dict__, "cloud_rate": cloud_rate})


def wire_bytes(points: int, compression: str) -> int:
    """Size of one cloud's publish message on the wire."""
    cam = CameraDriver(points)
    env = {
        "op": "publish",
        "topic": CONFIG.cloud_topic,
        "msg": pc2.encode(cam.points, cam.colors, cam.valid, binary=True),
    }
    return len(codec.encode_cbor(env) if compression == "cbor" else codec.encode_json(env))


def _serve_child(points: int, cloud_rate: float, conn, lifetime: float) -> None:
    """The bridge process: serve, report the port, stop when told (or after ``lifetime`` s)."""
    handle = hb.serve(CameraDriver(points), HOST, 0, bridge_config(cloud_rate))
    try:
        conn.send(handle.port)
        conn.poll(lifetime)
    finally:
        handle.stop()


def end_to_end(port: int, compression: str, seconds: float, points: int) -> dict:
    cfg = RosConfig(**{**CONFIG.__dict__, "compression": compression})
    wire = wire_bytes(points, compression)
    driver = RosDriver(config=cfg, host=HOST, port=port)
    driver.connect()
    try:
        after = driver.now()
        driver.cloud(after)  # warm up: the subscription is up and frames flow
        lat, n = [], 0
        t0 = time.monotonic()
        while time.monotonic() - t0 < seconds:
            p, c, v, stamp = driver.cloud(after)
            # latency from the mapped capture stamp (hw.ros.client: late by the least transport delay, ~1 ms)
            lat.append(time.monotonic() - stamp)
            assert p.shape == (points, 3) and v.shape == (points,)
            after, n = stamp, n + 1
        dt = time.monotonic() - t0
    finally:
        driver.close()
    lat_ms = sorted(1e3 * x for x in lat)
    return {
        "clouds_per_s": round(n / dt, 2),
        "clouds": n,
        "seconds": round(dt, 2),
        "wire_mb_per_cloud": round(wire / 1e6, 3),
        "wire_mb_per_s": round(n * wire / dt / 1e6, 1),
        "latency_ms_median": round(statistics.median(lat_ms), 1) if lat_ms else None,
        "latency_ms_p95": round(lat_ms[int(0.95 * (len(lat_ms) - 1))], 1) if lat_ms else None,
    }


def components(points: int, repeats: int) -> dict:
    cam = CameraDriver(points)

    def median_ms(fn) -> float:
        ts = []
        for _ in range(repeats):
            t = time.perf_counter()
            fn()
            ts.append(time.perf_counter() - t)
        return round(1e3 * statistics.median(ts), 2)

    msg = pc2.encode(cam.points, cam.colors, cam.valid, binary=True)
    env = {"op": "publish", "topic": "/camera/depth/points", "msg": msg}
    js, cb = codec.encode_json(env), codec.encode_cbor(env)
    out = {
        "pointcloud2_encode_ms": median_ms(
            lambda: pc2.encode(cam.points, cam.colors, cam.valid, binary=True)
        ),
        "json": {
            "envelope_encode_ms": median_ms(lambda: codec.encode_json(env)),
            "parse_ms": median_ms(lambda: json.loads(js)),
            "decode_ms": median_ms(lambda: pc2.decode(json.loads(js)["msg"])),
        },
        "cbor": {
            "envelope_encode_ms": median_ms(lambda: codec.encode_cbor(env)),
            "parse_ms": median_ms(lambda: codec.decode_cbor(cb)),
            "decode_ms": median_ms(lambda: pc2.decode(codec.decode_cbor(cb)["msg"])),
        },
    }
    out["json"]["decode_ms"] = round(out["json"]["decode_ms"] - out["json"]["parse_ms"], 2)  # decode alone
    out["cbor"]["decode_ms"] = round(out["cbor"]["decode_ms"] - out["cbor"]["parse_ms"], 2)
    return out


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0] + " Prints clouds per second end to end, JSON vs CBOR, as JSON.",
        epilog="Everything stays on 127.0.0.1; the bridge process is stopped at the end, also on errors.",
    )
    parser.add_argument("--points", type=int, default=100_000, help="points per cloud (default 100000)")
    parser.add_argument(
        "--seconds", type=float, default=5.0, help="measuring time per compression (default 5)"
    )
    parser.add_argument(
        "--compression",
        nargs="+",
        default=["none", "cbor"],
        choices=["none", "cbor"],
        help="which to measure (default both)",
    )
    parser.add_argument(
        "--cloud-rate",
        type=float,
        default=1000.0,
        help="the bridge's cloud_rate, Hz (default 1000: as fast as it goes; 5 is the bridge's default)",
    )
    parser.add_argument("--repeats", type=int, default=10, help="repeats of the in-process component timings")
    parser.add_argument(
        "--same-process", action="store_true", help="run the bridge in this process (one GIL for both)"
    )
    args = parser.parse_args(argv)
    if "cbor" in args.compression and not codec.HAS_CBOR:
        parser.error("cbor needs the cbor2 package")

    result = {
        "benchmark": "bridge point clouds",
        "points": args.points,
        "bridge": "same process" if args.same_process else "own process",
        "cloud_rate_hz": args.cloud_rate,
        "machine": {
            "cpus": os.cpu_count(),
            "python": platform.python_version(),
            "processor": platform.processor() or platform.machine(),
        },
        "end_to_end": {},
    }
    lifetime = 60.0 + 2 * args.seconds * len(args.compression)
    for comp in args.compression:
        if args.same_process:
            with hb.serve(CameraDriver(args.points), HOST, 0, bridge_config(args.cloud_rate)) as handle:
                result["end_to_end"][comp] = end_to_end(handle.port, comp, args.seconds, args.points)
            continue
        ctx = mp.get_context("spawn")
        parent, child = ctx.Pipe()
        proc = ctx.Process(
            target=_serve_child, args=(args.points, args.cloud_rate, child, lifetime), daemon=True
        )
        proc.start()
        try:
            if not parent.poll(30):
                raise TimeoutError("the bridge process did not start within 30 s")
            port = parent.recv()
            result["end_to_end"][comp] = end_to_end(port, comp, args.seconds, args.points)
        finally:
            try:
                parent.send("stop")
            except OSError:
                pass
            proc.join(10)
            if proc.is_alive():
                proc.terminate()
                proc.join(5)
    result["components"] = components(args.points, args.repeats)
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
