"""``sensor_msgs/PointCloud2`` as rosbridge dicts, to and from NumPy, without per-point Python loops.

    msg = encode(points, colors, valid, frame_id="camera_link", stamp=12.5)      # data as base64 (JSON)
    msg = encode(points, colors, valid, binary=True)                             # data as bytes (CBOR)
    cloud = decode(msg)       # DecodedCloud: points (N, 3), colors (N, 3) in [0, 1] or None, valid (N,), ...

The layout written is the usual one of depth cameras: ``x, y, z`` FLOAT32 at offsets 0, 4, 8 and
``rgb`` at 12 as a FLOAT32 whose bits are the ``uint32`` ``0x00RRGGBB`` (PCL's packing),
``point_step`` 16, ``is_bigendian`` false, ``is_dense`` false when a point is invalid. An invalid
point is written as NaN ``x, y, z``; on reading, a point with any non-finite coordinate is invalid.
``points`` of shape ``(H, W, 3)`` give an organised cloud (``height`` H, ``width`` W); ``(N, 3)``
gives ``height`` 1.

``decode`` reads any cloud with ``x, y, z`` fields of a numeric type (the fields' offsets, the
byte order, ``point_step`` and a ``row_step`` with padding are honoured) and an optional ``rgb`` or
``rgba`` field (FLOAT32 or UINT32 bits). ``data`` may be a base64 string (rosbridge JSON), bytes
(rosbridge CBOR) or a list of byte values. Header stamps are read with ROS 1 (``secs``/``nsecs``)
or ROS 2 (``sec``/``nanosec``) names.
"""

from __future__ import annotations

import base64
import binascii
from dataclasses import dataclass

import numpy as np

__all__ = [
    "DATATYPES",
    "DecodedCloud",
    "decode",
    "encode",
    "make_header",
    "pack_rgb",
    "stamp_from_seconds",
    "stamp_to_seconds",
    "unpack_rgb",
]

# sensor_msgs/PointField datatypes -> NumPy kinds (byte order added when reading)
DATATYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
_FLOAT32 = 7

_XYZRGB = [
    {"name": "x", "offset": 0, "datatype": _FLOAT32, "count": 1},
    {"name": "y", "offset": 4, "datatype": _FLOAT32, "count": 1},
    {"name": "z", "offset": 8, "datatype": _FLOAT32, "count": 1},
    {"name": "rgb", "offset": 12, "datatype": _FLOAT32, "count": 1},
]
_XYZRGB_DTYPE = np.dtype(
    {"names": ["x", "y", "z", "rgb"], "formats": ["<f4", "<f4", "<f4", "<u4"], "itemsize": 16}
)


@dataclass(frozen=True)
class DecodedCloud:
    """A decoded ``PointCloud2``: flat arrays in row-major order of the ``(height, width)`` grid."""

    points: np.ndarray  # (N, 3) float32, the message's frame; invalid rows may hold NaN
    colors: np.ndarray | None  # (N, 3) float32 sRGB in [0, 1], or None without an rgb field
    valid: np.ndarray  # (N,) bool: all three coordinates finite
    height: int
    width: int
    frame_id: str
    stamp: float  # s, the header stamp as one float (its own clock)


INT32_MIN, INT32_MAX = -(2**31), 2**31 - 1  # ROS's seconds of a time or duration are an int32


def stamp_to_seconds(stamp: dict) -> float:
    """``header.stamp`` (or a duration) as seconds: ROS 1 ``{secs, nsecs}`` or ROS 2 ``{sec, nanosec}``.

    The schema of ROS's time and duration: whole seconds that fit an int32, whole nanoseconds in
    ``[0, 10^9)``; anything else (``nsecs = 1e30``, ``secs = 0.5``, NaN) is a ``ValueError``."""
    shown = repr(stamp) if len(repr(stamp)) <= 120 else repr(stamp)[:117] + "..."
    if not isinstance(stamp, dict):
        raise ValueError(f"stamp must be an object, got {type(stamp).__name__}")
    if "secs" in stamp or "nsecs" in stamp:
        s, ns = stamp.get("secs", 0), stamp.get("nsecs", 0)
    elif "sec" in stamp or "nanosec" in stamp:
        s, ns = stamp.get("sec", 0), stamp.get("nanosec", 0)
    else:
        raise ValueError(f"stamp needs secs/nsecs (ROS 1) or sec/nanosec (ROS 2), got keys {sorted(stamp)}")
    for v in (s, ns):
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise ValueError(f"stamp fields must be numbers, got {shown}")
        if isinstance(v, float) and not v.is_integer():  # NaN and infinity are not integers either
            raise ValueError(f"stamp fields must be whole numbers (seconds, nanoseconds), got {shown}")
    if not INT32_MIN <= s <= INT32_MAX:
        raise ValueError(f"stamp seconds must fit an int32 ({INT32_MIN}..{INT32_MAX}), got {shown}")
    if not 0 <= ns < 1_000_000_000:
        raise ValueError(f"stamp nanoseconds must be in 0..999999999, got {shown}")
    return float(s) + float(ns) * 1e-9


def stamp_from_seconds(t: float, ros_version: int = 1) -> dict:
    """Seconds as a ``header.stamp`` with the field names of ROS ``ros_version`` (nanoseconds rounded)."""
    total = int(round(float(t) * 1e9))
    s, ns = divmod(total, 1_000_000_000)  # floor: nanoseconds always in [0, 1e9)
    return {"secs": s, "nsecs": ns} if ros_version == 1 else {"sec": s, "nanosec": ns}


def make_header(frame_id: str, stamp: float, ros_version: int = 1, seq: int = 0) -> dict:
    """A ``std_msgs/Header`` dict (ROS 1 has ``seq``, ROS 2 has not)."""
    header = {"stamp": stamp_from_seconds(stamp, ros_version), "frame_id": frame_id}
    if ros_version == 1:
        header = {"seq": int(seq), **header}
    return header


def pack_rgb(colors: np.ndarray) -> np.ndarray:
    """sRGB in [0, 1] ``(..., 3)`` -> ``uint32`` ``0x00RRGGBB`` ``(...)`` (view as float32 for ``rgb``)."""
    c = np.clip(np.rint(np.asarray(colors, np.float32) * 255.0), 0, 255).astype(np.uint32)
    return (c[..., 0] << 16) | (c[..., 1] << 8) | c[..., 2]


def unpack_rgb(packed: np.ndarray) -> np.ndarray:
    """``uint32`` ``0x00RRGGBB`` ``(...)`` -> sRGB in [0, 1] ``(..., 3)`` float32."""
    p = np.asarray(packed, np.uint32)
    rgb = np.stack([(p >> 16) & 0xFF, (p >> 8) & 0xFF, p & 0xFF], axis=-1)
    return rgb.astype(np.float32) / np.float32(255.0)


def encode(
    points: np.ndarray,
    colors: np.ndarray | None = None,
    valid: np.ndarray | None = None,
    *,
    frame_id: str = "camera_link",
    stamp: float = 0.0,
    ros_version: int = 1,
    seq: int = 0,
    binary: bool = False,
) -> dict:
    """A ``sensor_msgs/PointCloud2`` dict of ``points`` ``(N, 3)`` or ``(H, W, 3)``.

    ``colors`` like ``points`` in [0, 1] (black if None); ``valid`` like ``points[..., 0]`` (all
    finite points if None; invalid points are written as NaN). ``binary`` keeps ``data`` as
    ``bytes`` (rosbridge CBOR); otherwise it is base64 text (rosbridge JSON).
    """
    pts = np.asarray(points)
    if pts.ndim not in (2, 3) or pts.shape[-1] != 3:
        raise ValueError(f"points must be (N, 3) or (H, W, 3), got {pts.shape}")
    height, width = (1, pts.shape[0]) if pts.ndim == 2 else pts.shape[:2]
    flat = pts.reshape(-1, 3)
    n = flat.shape[0]
    ok = np.all(np.isfinite(flat), axis=1)
    if valid is not None:
        v = np.asarray(valid, bool)
        if v.shape != pts.shape[:-1]:
            raise ValueError(f"valid must be {pts.shape[:-1]}, got {v.shape}")
        ok &= v.reshape(-1)
    rec = np.zeros(n, _XYZRGB_DTYPE)
    xyz = np.where(ok[:, None], flat, np.nan).astype(np.float32)
    rec["x"], rec["y"], rec["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    if colors is not None:
        c = np.asarray(colors)
        if c.shape != pts.shape:
            raise ValueError(f"colors must be {pts.shape}, got {c.shape}")
        rec["rgb"] = pack_rgb(c.reshape(-1, 3))
    raw = rec.tobytes()
    return {
        "header": make_header(frame_id, stamp, ros_version, seq),
        "height": int(height),
        "width": int(width),
        "fields": [dict(f) for f in _XYZRGB],
        "is_bigendian": False,
        "point_step": _XYZRGB_DTYPE.itemsize,
        "row_step": _XYZRGB_DTYPE.itemsize * int(width),
        "data": raw if binary else base64.b64encode(raw).decode("ascii"),
        "is_dense": bool(ok.all()),
    }


def _data_bytes(data) -> bytes | memoryview:
    if isinstance(data, str):
        try:
            return base64.b64decode(data, validate=True)
        except binascii.Error as e:
            raise ValueError(f"PointCloud2 data is not valid base64: {e}") from e
    if isinstance(data, bytes | bytearray | memoryview):
        return data
    if isinstance(data, list):  # rosbridge also accepts uint8[] as a list of numbers
        arr = np.asarray(data)
        if arr.ndim != 1 or (arr.size and (arr.min() < 0 or arr.max() > 255)):
            raise ValueError("PointCloud2 data as a list must hold byte values 0..255")
        return arr.astype(np.uint8).tobytes()
    raise ValueError(f"PointCloud2 data must be base64 text, bytes or a list, got {type(data).__name__}")


def _int_field(msg: dict, key: str) -> int:
    v = msg.get(key)
    if isinstance(v, bool) or not isinstance(v, int) or v < 0:
        raise ValueError(f"PointCloud2 {key} must be a non-negative integer, got {v!r}")
    return v


def decode(msg: dict) -> DecodedCloud:
    """A ``PointCloud2`` dict (rosbridge JSON or CBOR form) as arrays; ``ValueError`` if malformed."""
    if not isinstance(msg, dict):
        raise ValueError(f"PointCloud2 must be an object, got {type(msg).__name__}")
    height, width = _int_field(msg, "height"), _int_field(msg, "width")
    point_step, row_step = _int_field(msg, "point_step"), _int_field(msg, "row_step")
    big = bool(msg.get("is_bigendian", False))
    order = ">" if big else "<"
    fields = msg.get("fields")
    if not isinstance(fields, list):
        raise ValueError("PointCloud2 fields must be a list")
    by_name = {}
    for f in fields:
        if not isinstance(f, dict) or not isinstance(f.get("name"), str):
            raise ValueError(f"bad PointField {f!r}")
        dt = f.get("datatype")
        if dt not in DATATYPES:
            raise ValueError(f"PointField {f['name']!r} has unknown datatype {dt!r}")
        off = f.get("offset")
        if isinstance(off, bool) or not isinstance(off, int) or off < 0:
            raise ValueError(f"PointField {f['name']!r} has a bad offset {off!r}")
        size = np.dtype(DATATYPES[dt]).itemsize
        if off + size > point_step:
            raise ValueError(f"PointField {f['name']!r} ends past point_step {point_step}")
        by_name[f["name"]] = (off, DATATYPES[dt])
    missing = [k for k in "xyz" if k not in by_name]
    if missing:
        raise ValueError(f"PointCloud2 has no field(s) {missing}")
    n = height * width
    if row_step < width * point_step:
        raise ValueError(f"row_step {row_step} < width * point_step {width * point_step}")
    raw = _data_bytes(msg.get("data"))
    if len(raw) < height * row_step:
        raise ValueError(
            f"PointCloud2 data has {len(raw)} bytes, needs height * row_step = {height * row_step}"
        )

    layout = {name: (by_name[name][0], order + by_name[name][1]) for name in "xyz"}
    rgb_name = "rgb" if "rgb" in by_name else ("rgba" if "rgba" in by_name else None)
    if rgb_name is not None:
        off, kind = by_name[rgb_name]
        if np.dtype(kind).itemsize != 4:
            raise ValueError(f"PointField {rgb_name!r} must be 4 bytes (FLOAT32 or UINT32)")
        layout["rgb"] = (off, order + "u4")  # the bits, whatever the declared type
    dtype = np.dtype(
        {
            "names": list(layout),
            "formats": [k for _, k in layout.values()],
            "offsets": [o for o, _ in layout.values()],
            "itemsize": point_step,
        }
    )

    if n == 0:
        rec = np.zeros(0, dtype)
    else:
        rows = np.frombuffer(raw, np.uint8, count=height * row_step).reshape(height, row_step)
        rows = rows[:, : width * point_step]  # drop row padding (a copy only if there is padding)
        rec = np.ascontiguousarray(rows).reshape(-1).view(dtype)
    pts = np.empty((n, 3), np.float32)
    for i, name in enumerate("xyz"):
        pts[:, i] = rec[name]
    valid = np.all(np.isfinite(pts), axis=1)
    colors = unpack_rgb(rec["rgb"]) if rgb_name is not None else None
    header = msg.get("header") or {}
    if not isinstance(header, dict):
        raise ValueError("PointCloud2 header must be an object")
    stamp = stamp_to_seconds(header["stamp"]) if "stamp" in header else 0.0
    frame_id = header.get("frame_id", "")
    return DecodedCloud(
        points=pts,
        colors=colors,
        valid=valid,
        height=int(height),
        width=int(width),
        frame_id=str(frame_id),
        stamp=stamp,
    )
