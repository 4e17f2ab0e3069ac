"""hw.config and hw.ros (config, pointcloud2, codec, protocol, server, client): the real bridge and the
real roslibpy client on 127.0.0.1.

Every bridge and client a test starts is stopped by its fixture, also when the test fails; every
wait is bounded. Ports are the OS's free ones (``port=0``), one per bridge.
"""

from __future__ import annotations

import base64
import contextlib
import dataclasses
import json
import threading
import time

import numpy as np
import pytest

roslibpy = pytest.importorskip("roslibpy")
pytest.importorskip("websockets")

from websockets.sync.client import connect as ws_connect  # noqa: E402

from hw.config import load_config  # noqa: E402
from hw.ros import codec  # noqa: E402
from hw.ros import pointcloud2 as pc2  # noqa: E402
from hw.ros import server as hb  # noqa: E402
from hw.ros.client import RosDriver  # noqa: E402
from hw.ros.settings import RosConfig  # noqa: E402
from hw.ros.stamp_clock import StampClock  # noqa: E402
from robots.interface import CommandTimeout, Driver, NotConnected, RobotError, SafetyViolation, StaleData  # noqa: E402

HOST = "127.0.0.1"
CFG = RosConfig(state_rate=50.0, cloud_rate=20.0, connect_timeout=5.0, service_timeout=1.0, cloud_timeout=3.0)


# --------------------------------------------------------------------------- a deterministic driver


class FakeArm:
    """``robots.interface.Driver`` in memory: joints move as ``q_i(t) = 0.1 i + 0.2 sin(t)`` of its own clock
    (which starts at 1000 s, unlike ``time.monotonic``), the wrench and the camera frame are set by
    the test, and every command is recorded."""

    def __init__(self):
        self._lock = threading.Lock()
        self._t0 = time.monotonic()
        self.trajectories: list[tuple[np.ndarray, np.ndarray]] = []
        self.force = np.zeros(6)
        self.pstop = False
        self.stops = self.recovers = 0
        self.stop_delay = 0.0
        self.refuse_recover = False
        self.frame = None  # (points, colors, valid, stamp)
        self.cloud_calls = 0

    def connect(self) -> None: ...

    def close(self) -> None: ...

    def now(self) -> float:
        return 1000.0 + time.monotonic() - self._t0

    @staticmethod
    def joints_at(t: float) -> np.ndarray:
        return 0.1 * np.arange(7) + 0.2 * np.sin(t)

    def joint_state(self):
        t = self.now()
        return self.joints_at(t), t

    def wrench(self):
        with self._lock:
            return self.force.copy(), self.now()

    def protective_stop(self) -> bool:
        return self.pstop

    def send_trajectory(self, joints, times) -> None:
        if joints.shape[0] > 50:
            raise SafetyViolation("too long")
        with self._lock:
            self.trajectories.append((np.array(joints), np.array(times)))

    def stop(self) -> None:
        time.sleep(self.stop_delay)
        self.stops += 1

    def recover(self) -> None:
        if self.refuse_recover:
            raise SafetyViolation("still in contact")
        self.recovers += 1
        self.pstop = False

    def set_frame(self, points, colors, valid) -> float:
        with self._lock:
            self.frame = (points, colors, valid, self.now())
            return self.frame[3]

    def cloud(self, after: float):
        with self._lock:
            self.cloud_calls += 1
            if self.frame is None or not self.frame[3] > after:
                raise StaleData("no new frame")
            return self.frame


def wait_until(cond, timeout: float, what: str, step: float = 0.01):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():
            return
        time.sleep(step)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


@pytest.fixture
def bridge():
    """``bridge(driver, config, port=0) -> BridgeHandle``; all stopped at teardown."""
    handles = []

    def start(driver, config=CFG, port=0):
        h = hb.serve(driver, HOST, port, config)
        handles.append(h)
        return h

    yield start
    for h in handles:
        h.stop()


@pytest.fixture
def client():
    """``client(port, config) -> connected RosDriver``; all closed at teardown."""
    drivers = []

    def make(port, config=CFG, connect=True):
        if isinstance(port, str):  # a url
            d = RosDriver(port, config=config)
        else:
            d = RosDriver(config=config, host=HOST, port=port)
        drivers.append(d)
        if connect:
            d.connect()
        return d

    yield make
    for d in drivers:
        d.close()


@pytest.fixture
def raw():
    """``raw(port) -> websockets sync connection`` (a hand-written client); all closed at teardown."""
    with contextlib.ExitStack() as stack:
        yield lambda port: stack.enter_context(
            ws_connect(f"ws://{HOST}:{port}", open_timeout=5, close_timeout=2, max_size=None)
        )


def recv_until(conn, pred, timeout: float = 3.0):
    """The first message (decoded) with ``pred(msg)``, skipping others."""
    deadline = time.monotonic() + timeout
    while True:
        left = deadline - time.monotonic()
        if left <= 0:
            raise AssertionError("no matching message in time")
        frame = conn.recv(timeout=left)
        msg = codec.decode_cbor(frame) if isinstance(frame, bytes) else json.loads(frame)
        if pred(msg):
            return msg


def random_cloud(n: int, seed: int = 0, shape=None):
    rng = np.random.default_rng(seed)
    shape = (n,) if shape is None else shape
    points = rng.normal(size=(*shape, 3)).astype(np.float32)
    colors = rng.random((*shape, 3)).astype(np.float32)
    valid = rng.random(shape) > 0.1
    return points, colors, valid


# --------------------------------------------------------------------------- config


def test_config_defaults_toml_overrides_and_errors(tmp_path):
    c = RosConfig()
    assert c.joint_states_topic == "/joint_states" and c.joint_states_type == "sensor_msgs/JointState"
    assert c.wrench_topic == "/ft_sensor/wrench" and c.cloud_topic == "/camera/depth/points"
    assert c.trajectory_topic == "/arm_controller/joint_trajectory"
    assert (c.stop_service, c.recover_service, c.service_type) == (
        "/robot/stop",
        "/robot/recover",
        "std_srvs/Trigger",
    )
    assert c.protective_stop_topic == "/robot/protective_stop" and c.protective_stop_type == "std_msgs/Bool"
    assert c.joint_names == tuple(f"joint{i}" for i in range(1, 8))
    assert (c.base_frame, c.camera_frame) == ("base_link", "camera_link")

    path = tmp_path / "live.toml"
    path.write_text(
        '[ros]\nport = 9191\nstate_rate = 25\njoint_names = ["a","b","c","d","e","f","g"]\n'
        "[safety]\nmax_force = 15.0\n[live]\nviews = 3\n"
    )
    tables = load_config(path)
    assert tables["safety"] == {"max_force": 15.0} and tables["live"] == {"views": 3}
    r = RosConfig.from_toml(path)
    assert (
        r.port == 9191 and r.state_rate == 25.0 and r.joint_names[0] == "a" and r.cloud_rate == c.cloud_rate
    )

    for text, words in [
        ("[ros]\nprot = 1\n", "unknown key"),
        ('[ros]\nport = "9090"\n', "ros.port must be int"),
        ("[ros]\nstate_rate = -1\n", "positive"),
        ('[ros]\ncompression = "zip"\n', "compression"),
        ('[ros]\njoint_states_topic = "joint_states"\n', "absolute"),
        ("[saftey]\nx = 1\n", "unknown table"),
        ("[ros\n", "not valid TOML"),
    ]:
        path.write_text(text)
        with pytest.raises(ValueError, match=words):
            RosConfig.from_toml(path)
    path.write_text("")
    assert (
        load_config(path) == {"ros": {}, "safety": {}, "live": {}}
        and RosConfig.from_toml(path) == RosConfig()
    )


# --------------------------------------------------------------------------- PointCloud2


def test_pointcloud2_round_trip_100k_json_and_bytes():
    points, colors, valid = random_cloud(100_000)
    for binary in (False, True):
        msg = pc2.encode(points, colors, valid, frame_id="camera_link", stamp=12.25, binary=binary)
        assert msg["is_bigendian"] is False and msg["point_step"] == 16 and msg["row_step"] == 16 * 100_000
        assert msg["height"] == 1 and msg["width"] == 100_000 and msg["is_dense"] is False
        assert isinstance(msg["data"], bytes if binary else str)
        if not binary:
            json.dumps(msg)  # JSON-ready as it is
        c = pc2.decode(msg)
        assert (
            c.points.shape == (100_000, 3) and c.frame_id == "camera_link" and c.stamp == pytest.approx(12.25)
        )
        np.testing.assert_array_equal(c.valid, valid)
        np.testing.assert_array_equal(c.points[valid], points[valid])
        assert np.all(np.isnan(c.points[~valid]))  # invalid points travel as NaN
        assert np.abs(c.colors - colors).max() <= 0.5 / 255 + 1e-6


def test_pointcloud2_organised_padding_endianness_and_rgb_packing():
    points, colors, valid = random_cloud(0, seed=1, shape=(4, 5))
    msg = pc2.encode(points, colors, valid, binary=True, ros_version=2, stamp=3.5)
    assert (msg["height"], msg["width"], msg["row_step"]) == (4, 5, 80) and msg["header"]["stamp"] == {
        "sec": 3,
        "nanosec": 500_000_000,
    }
    c = pc2.decode(msg)
    assert (c.height, c.width) == (4, 5) and c.stamp == 3.5
    np.testing.assert_array_equal(c.valid.reshape(4, 5), valid)
    np.testing.assert_array_equal(c.points.reshape(4, 5, 3)[valid], points[valid])

    # rgb the ROS (PCL) way: the float32 whose bits are 0x00RRGGBB
    red = pc2.encode(np.zeros((1, 3)), np.array([[1.0, 0.0, 0.0]]), binary=True)
    assert np.frombuffer(red["data"], "<u4")[3] == 0x00FF0000
    np.testing.assert_array_equal(pc2.decode(red).colors, [[1.0, 0.0, 0.0]])

    # a foreign layout: big endian, float64 xyz in another order, uint32 rgba, 8 bytes of padding per row
    h, w = 2, 3
    dt = np.dtype(
        {
            "names": ["z", "x", "y", "rgba"],
            "formats": [">f8", ">f8", ">f8", ">u4"],
            "offsets": [0, 8, 16, 24],
            "itemsize": 32,
        }
    )
    rec = np.zeros((h, w), dt)
    xyz = np.arange(h * w * 3, dtype=np.float64).reshape(h, w, 3)
    rec["x"], rec["y"], rec["z"], rec["rgba"] = xyz[..., 0], xyz[..., 1], xyz[..., 2], 0x00102030
    rec["z"][1, 2] = np.nan
    rows = np.concatenate([rec.view(np.uint8).reshape(h, w * 32), np.zeros((h, 8), np.uint8)], axis=1)
    fields = [
        {"name": n, "offset": o, "datatype": d, "count": 1}
        for n, o, d in [("z", 0, 8), ("x", 8, 8), ("y", 16, 8), ("rgba", 24, 6)]
    ]
    msg = {
        "header": {"stamp": {"secs": 7, "nsecs": 1}, "frame_id": "cam"},
        "height": h,
        "width": w,
        "fields": fields,
        "is_bigendian": True,
        "point_step": 32,
        "row_step": w * 32 + 8,
        "data": base64.b64encode(rows.tobytes()).decode(),
        "is_dense": False,
    }
    c = pc2.decode(msg)
    np.testing.assert_array_equal(c.points[:5], xyz.reshape(-1, 3)[:5].astype(np.float32))
    assert c.valid.tolist() == [True] * 5 + [False] and c.stamp == pytest.approx(7.000000001)
    np.testing.assert_allclose(c.colors[0], np.array([0x10, 0x20, 0x30]) / 255, rtol=1e-6)
    msg["data"] = list(rows.tobytes())  # uint8[] as a list of numbers
    np.testing.assert_array_equal(pc2.decode(msg).valid, c.valid)

    for bad in [
        {**msg, "data": "!!"},
        {**msg, "row_step": 1},
        {**msg, "fields": fields[1:]},
        {**msg, "height": -1},
        "x",
    ]:
        with pytest.raises(ValueError):
            pc2.decode(bad)


def test_stamp_clock_maps_to_local_and_restarts_on_jumps():
    clock = StampClock(window=1.0, jump=1.0)
    for i, delay in enumerate([0.02, 0.005, 0.03]):
        clock.sample(500.0 + i * 0.1, 10.0 + i * 0.1 + delay)  # sender 490 s ahead, 5 ms best delay
    assert clock.to_local(500.3, 99.0) == pytest.approx(10.305)
    clock.sample(1.0, 10.5)  # the sender restarted its clock
    assert clock.to_local(1.1, 99.0) == pytest.approx(10.6)
    assert clock.to_local(0.0, 42.0) == 42.0  # unset stamp: the arrival time


# --------------------------------------------------------------------------- through the bridge


@pytest.mark.parametrize(
    ("compression", "stamp_clock", "ros_version"), [("none", "wall", 1), ("cbor", "driver", 2)]
)
def test_joint_states_wrench_and_protective_stop_flow(bridge, client, compression, stamp_clock, ros_version):
    arm = FakeArm()
    cfg = RosConfig(
        **{**CFG.__dict__, "compression": compression, "stamp_clock": stamp_clock, "ros_version": ros_version}
    )
    h = bridge(arm, cfg)
    ros = client(
        f"ws://{HOST}:{h.port}", cfg.__dict__
    )  # the url and a raw [ros] table, as miil live passes them
    assert isinstance(ros, Driver) and ros.connected and ros.compression == compression
    q0, t0 = ros.joint_state()
    wait_until(lambda: ros.joint_state()[1] > t0 + 0.1, 2.0, "a joint state 0.1 s later")
    q1, t1 = ros.joint_state()
    assert q1.shape == (7,) and not np.allclose(q0, q1)  # moving, stamps increase
    assert ros.now() - 0.5 < t1 <= ros.now()  # stamps on the client's monotonic clock, not the arm's 1000 s
    # joints fit the arm's law at the (mapped) stamp: the mapping is off by the transport delay only
    arm_t = t1 + (arm.now() - time.monotonic())
    np.testing.assert_allclose(q1, arm.joints_at(arm_t), atol=0.2 * 0.05)

    arm.force = np.array([1.0, -2.0, 3.5, 0.1, 0.2, -0.3])
    wait_until(lambda: np.allclose(ros.wrench()[0], arm.force), 2.0, "wrench")
    assert not ros.protective_stop()
    arm.pstop = True
    wait_until(ros.protective_stop, 2.0, "protective stop")
    assert h.clients == 1


@pytest.mark.parametrize("ros_version", [1, 2])
def test_trajectory_reaches_the_driver(bridge, client, ros_version):
    arm = FakeArm()
    h = bridge(arm)
    ros = client(h.port, RosConfig(**{**CFG.__dict__, "ros_version": ros_version}))
    joints = np.linspace(0, 1, 5)[:, None] * np.arange(1, 8)[None] * 0.1
    times = np.array([0.0, 0.25, 0.5, 1.0, 1.5])
    ros.send_trajectory(joints, times)
    wait_until(lambda: arm.trajectories, 2.0, "the trajectory")
    got_j, got_t = arm.trajectories[0]
    np.testing.assert_array_equal(got_j, joints)
    np.testing.assert_allclose(got_t, times, atol=1e-9)
    with pytest.raises(ValueError):
        ros.send_trajectory(joints[:, :6], times)
    ros.send_trajectory(
        np.zeros((60, 7)), np.arange(60.0)
    )  # the driver refuses it: an error status comes back
    wait_until(lambda: any("refused" in s.get("msg", "") for s in ros.statuses), 2.0, "the refusal status")
    assert len(arm.trajectories) == 1


def test_stop_and_recover_services(bridge, client):
    arm = FakeArm()
    h = bridge(arm, RosConfig(**{**CFG.__dict__, "service_timeout": 5.0}))
    ros = client(h.port, RosConfig(**{**CFG.__dict__, "service_timeout": 0.3}))
    ros.stop()
    arm.pstop = True
    ros.recover()
    assert (arm.stops, arm.recovers, arm.pstop) == (1, 1, False)
    arm.refuse_recover = True
    with pytest.raises(RobotError, match="still in contact"):
        ros.recover()
    arm.stop_delay = 0.6  # longer than the client's 0.3 s
    with pytest.raises(CommandTimeout):
        ros.stop()
    wait_until(lambda: arm.stops == 2, 2.0, "the slow stop to finish")


@pytest.mark.parametrize("compression", ["none", "cbor"])
def test_point_cloud_of_100k_points_through_the_bridge(bridge, client, compression):
    arm = FakeArm()
    h = bridge(arm)
    ros = client(h.port, RosConfig(**{**CFG.__dict__, "compression": compression, "cloud_idle": 0.3}))
    time.sleep(0.2)
    assert arm.cloud_calls == 0  # nobody looks yet: the bridge leaves the camera alone
    with pytest.raises(StaleData):
        ros.cloud(after=ros.now(), timeout=0.2)  # nothing yet
    points, colors, valid = random_cloud(100_000, seed=3)
    before = ros.now()
    arm.set_frame(points, colors, valid)
    p, c, v, stamp = ros.cloud(after=before)
    assert before < stamp <= ros.now()
    np.testing.assert_array_equal(v, valid)
    np.testing.assert_array_equal(p[valid], points[valid])
    assert np.abs(c - colors).max() <= 0.5 / 255 + 1e-6
    assert ros.cloud(after=before)[3] == stamp  # the same frame again, decoded once
    with pytest.raises(StaleData):
        ros.cloud(after=stamp, timeout=0.3)  # no newer frame comes
    time.sleep(1.0)  # cloud_idle after the last call: the client unsubscribes, the bridge stops asking
    calls = arm.cloud_calls
    time.sleep(0.3)
    assert arm.cloud_calls == calls


def test_malformed_messages_get_error_status_and_the_server_goes_on(bridge, client, raw):
    arm = FakeArm()
    h = bridge(arm)
    ros = client(h.port)
    ws = raw(h.port)
    traj = CFG.trajectory_topic
    cases = [
        ("not json {", None, "malformed"),
        ("[1, 2]", None, "object"),
        ('{"no": "op"}', None, "op"),
        ('{"op": 5, "id": "n"}', "n", "op"),
        ('{"op": "dance", "id": "d"}', "d", "unknown op"),
        ('{"op": "auth", "id": "a"}', "a", "not supported"),
        ('{"op": "subscribe", "id": "s"}', "s", "topic"),
        (
            '{"op": "subscribe", "id": "s2", "topic": "/joint_states", "type": "std_msgs/String"}',
            "s2",
            "type",
        ),
        (
            '{"op": "subscribe", "id": "s3", "topic": "/joint_states", "throttle_rate": "fast"}',
            "s3",
            "throttle_rate",
        ),
        ('{"op": "publish", "id": "p", "topic": "/elsewhere", "msg": {}}', "p", "advertise"),
        (
            json.dumps(
                {"op": "publish", "id": "t1", "topic": traj, "msg": {"joint_names": ["a"], "points": []}}
            ),
            "t1",
            "joint_names",
        ),
        (
            json.dumps(
                {
                    "op": "publish",
                    "id": "t2",
                    "topic": traj,
                    "msg": {
                        "joint_names": list(CFG.joint_names),
                        "points": [{"positions": [0.0] * 6, "time_from_start": {"secs": 0, "nsecs": 0}}],
                    },
                }
            ),
            "t2",
            "positions",
        ),
        (json.dumps({"op": "publish", "id": "t3", "topic": traj, "msg": "x"}), "t3", "msg"),
        ('{"op": "call_service", "id": "c", "service": "/nope"}', "c", "unknown service"),
        ('{"op": "set_level", "id": "l", "level": "loud"}', "l", "level"),
        ('{"op": "fragment", "id": "f", "data": "x", "num": 3, "total": 2}', "f", "fragment"),
        (b"\xff\x00garbage", None, "malformed"),
    ]
    for frame, id_, words in cases:
        ws.send(frame)
        status = recv_until(ws, lambda m: m.get("op") == "status")
        assert status["level"] == "error" and words in status["msg"], (frame, status)
        assert status.get("id") == id_
    assert arm.trajectories == []
    # the same connection still works: a fragmented subscribe, a throttled JSON stream, then CBOR
    sub = json.dumps({"op": "subscribe", "id": "js", "topic": "/joint_states", "throttle_rate": 200})
    ws.send(json.dumps({"op": "fragment", "id": "fr", "data": sub[:20], "num": 0, "total": 2}))
    ws.send(json.dumps({"op": "fragment", "id": "fr", "data": sub[20:], "num": 1, "total": 2}))
    first = recv_until(ws, lambda m: m.get("op") == "publish")
    assert first["topic"] == "/joint_states" and len(first["msg"]["position"]) == 7
    t0, n = time.monotonic(), 0
    while time.monotonic() - t0 < 1.0:
        recv_until(ws, lambda m: m.get("op") == "publish")
        n += 1
    assert 3 <= n <= 7  # throttle_rate 200 ms: about 5 a second, not the 50 of state_rate
    ws.send(json.dumps({"op": "unsubscribe", "id": "js", "topic": "/joint_states"}))
    ws.send(json.dumps({"op": "subscribe", "id": "w", "topic": "/ft_sensor/wrench", "compression": "cbor"}))
    frame = None
    deadline = time.monotonic() + 3
    while not isinstance(frame, bytes) and time.monotonic() < deadline:
        frame = ws.recv(timeout=3)  # drain JSON still in flight
    msg = codec.decode_cbor(frame)
    assert msg["op"] == "publish" and msg["topic"] == "/ft_sensor/wrench" and "force" in msg["msg"]["wrench"]
    ws.send(json.dumps({"op": "call_service", "id": "ok", "service": "/robot/stop"}))
    resp = recv_until(ws, lambda m: m.get("op") == "service_response")
    assert resp["id"] == "ok" and resp["result"] is True and resp["values"]["success"] is True
    assert ros.connected and arm.stops == 1  # the other client never noticed


def test_plain_roslibpy_client_topics_services_and_rosapi(bridge):
    arm = FakeArm()
    h = bridge(arm)
    ros = roslibpy.Ros(HOST, h.port)
    got = threading.Event()
    try:
        ros.run(timeout=5)
        assert (
            "/joint_states" in ros.get_topics()
            and ros.get_topic_type("/robot/protective_stop") == "std_msgs/Bool"
        )
        assert "/robot/stop" in ros.get_services()
        topic = roslibpy.Topic(
            ros, "/joint_states", "sensor_msgs/JointState", throttle_rate=50, queue_length=2
        )
        topic.subscribe(lambda m: got.set() if len(m["position"]) == 7 else None)
        assert got.wait(3)
        resp = roslibpy.Service(ros, "/robot/recover", "std_srvs/Trigger").call(
            roslibpy.ServiceRequest(), timeout=3
        )
        assert resp["success"] and arm.recovers == 1
        mine = roslibpy.Topic(ros, "/chatter", "std_msgs/String")  # client-to-client topics are fanned out
        heard = threading.Event()
        mine.subscribe(lambda m: heard.set() if m.get("data") == "hi" else None)
        time.sleep(0.2)
        mine.publish(roslibpy.Message({"data": "hi"}))
        assert heard.wait(3)
    finally:
        ros.close(timeout=2)


def test_server_stopped_mid_stream_reads_as_not_connected(bridge, client):
    arm = FakeArm()
    h = bridge(arm)
    ros = client(h.port)
    assert ros.connected
    h.stop()
    t0 = time.monotonic()
    wait_until(lambda: not ros.connected, 2.0, "connected to turn false")
    assert time.monotonic() - t0 < CFG.stale_after + 0.5
    with pytest.raises(NotConnected):
        ros.send_trajectory(np.zeros((2, 7)), np.array([0.0, 1.0]))
    with pytest.raises(NotConnected):
        ros.stop()
    assert arm.trajectories == [] and arm.stops == 0


def test_restarted_server_on_the_same_port_and_the_client_reconnects(bridge, client):
    arm = FakeArm()
    h = bridge(arm)
    port = h.port
    ros = client(port)
    h.stop()
    wait_until(lambda: not ros.connected, 2.0, "the drop")
    arm2 = FakeArm()
    bridge(arm2, port=port)  # same port, a fresh bridge and arm (its clock restarts at 1000 s)
    restarted = ros.now()
    wait_until(lambda: ros.connected, 10.0, "the reconnection", step=0.05)
    assert ros.reconnects == 1
    q, t = ros.joint_state()
    assert restarted < t <= ros.now()  # a joint state of the new connection, on the client's clock
    np.testing.assert_allclose(q, arm2.joints_at(t + arm2.now() - time.monotonic()), atol=0.2 * 0.05)
    ros.send_trajectory(np.zeros((2, 7)), np.array([0.0, 1.0]))
    wait_until(lambda: arm2.trajectories, 2.0, "a trajectory on the new server")
    ros.stop()
    assert arm2.stops == 1 and arm.trajectories == []


def test_connect_to_nothing_raises_not_connected(client):
    with hb.serve(FakeArm(), HOST, 0, CFG) as h:
        port = h.port  # a port that was free a moment ago and has nobody now
    ros = client(port, RosConfig(**{**CFG.__dict__, "connect_timeout": 0.5}), connect=False)
    with pytest.raises(NotConnected):
        ros.connect()
    assert not ros.connected


def test_main_serves_for_a_while():
    """``miil bridge``'s command (``studies.bridge.main``) serves any driver it is given."""
    from studies import bridge

    out = {}

    def run():
        out["rc"] = bridge.main(["--port", "0", "--duration", "0.3"], make_driver=lambda args: FakeArm(),
                                make_transforms=None)  # fmt: skip

    t = threading.Thread(target=run)
    t.start()
    t.join(10)
    assert not t.is_alive() and out["rc"] == 0
    with pytest.raises(SystemExit):
        bridge.main(["--port", "0", "--profile", "kuka"], make_driver=lambda args: FakeArm())  # unknown


class _GarbledArm(FakeArm):
    """A driver whose joint states come out of schema (3 positions for 7 joints) after a while."""

    garbled = False

    def joint_state(self):
        q, t = super().joint_state()
        return (q[:3], t) if self.garbled else (q, t)


def test_out_of_schema_messages_from_the_server_are_dropped_and_counted(bridge, client):
    """The client never crashes on what the server sends: a JointState that does not fit its type
    is dropped (counted in ``bad_messages``), and the state then goes stale instead of wrong."""
    arm = _GarbledArm()
    h = bridge(arm)
    ros = client(h.port)
    wait_until(lambda: ros.joint_state()[1] > 0, 2.0, "a first joint state")
    arm.garbled = True
    wait_until(lambda: ros.bad_messages > 0, 3.0, "a dropped message")
    time.sleep(CFG.stale_after + 0.2)
    q, stamp = ros.joint_state()
    assert q.shape == (7,) and ros.now() - stamp > CFG.stale_after  # the last good one, now stale
    assert not ros.connected  # a stale joint stream reads as no link (the Arm then ends a push comms_lost)
    arm.garbled = False
    wait_until(lambda: ros.connected and ros.now() - ros.joint_state()[1] < 0.2, 3.0, "fresh states again")


# --------------------------------------------------------------------------- issue 20: the robot's side


def test_clients_cannot_publish_on_the_bridges_own_topics(bridge, client, raw):
    """Issue 20 item 7: advertising or publishing on an output topic (/joint_states,
    /robot/protective_stop, ...) gets an error status, and no subscriber sees the spoofed message."""
    arm = FakeArm()
    h = bridge(arm)
    ros = client(h.port)
    ws = raw(h.port)
    for topic, type_ in ((CFG.joint_states_topic, CFG.joint_states_type),
                         (CFG.protective_stop_topic, CFG.protective_stop_type)):  # fmt: skip
        ws.send(json.dumps({"op": "advertise", "id": "a", "topic": topic, "type": type_}))
        msg = recv_until(ws, lambda m: m.get("op") == "status" and m.get("id") == "a")
        assert msg["level"] == "error" and "the bridge publishes it" in msg["msg"]
    spoof = {"header": {"stamp": {"secs": 0, "nsecs": 0}, "frame_id": ""}, "name": list(CFG.joint_names),
             "position": [9.0] * 7, "velocity": [], "effort": []}  # fmt: skip
    ws.send(json.dumps({"op": "publish", "id": "p", "topic": CFG.joint_states_topic, "msg": spoof}))
    msg = recv_until(ws, lambda m: m.get("op") == "status" and m.get("id") == "p")
    assert msg["level"] == "error" and "clients may not" in msg["msg"]
    stop = {"op": "publish", "id": "s", "topic": CFG.protective_stop_topic, "msg": {"data": True}}
    ws.send(json.dumps(stop))
    recv_until(ws, lambda m: m.get("op") == "status" and m.get("id") == "s")
    for _ in range(20):  # what the real client reads is the arm's, never the spoof
        q, _ = ros.joint_state()
        assert np.all(np.abs(q) < 2.0) and not ros.protective_stop()
        time.sleep(0.02)


@pytest.fixture(scope="module")
def sim_bridge(mjx_rank_promotion):
    """The simulated PA-10 (its controller stepping in a thread) behind a real bridge, 8x real time."""
    pytest.importorskip("mujoco")
    from sims.physics.driver import SimDriver

    driver = SimDriver(seed=0, speed=8.0)
    driver.connect()
    config = RosConfig(connect_timeout=5.0, service_timeout=2.0, command_watchdog=1.0)
    handle = hb.serve(driver, HOST, 0, config)
    try:
        yield driver, handle, config
    finally:
        handle.stop()
        driver.close()


COMMANDER = """
import sys, time
import numpy as np
from hw.ros.client import RosDriver
ros = RosDriver(sys.argv[1], config={"command_watchdog": 1.0})
ros.connect()
q, _ = ros.joint_state()
target = q.copy()
target[0] += 0.5
ros.send_trajectory(np.stack([q, target]), np.array([0.0, 60.0]))  # 60 simulated s: slow
print("sent", flush=True)
time.sleep(600)
"""


def _moving(ros, seconds=0.5) -> float:
    q0, _ = ros.joint_state()
    time.sleep(seconds)
    q1, _ = ros.joint_state()
    return float(np.abs(q1 - q0).max())


@pytest.mark.parametrize("how", ["SIGSTOP", "SIGKILL"])
def test_the_arm_stops_when_its_commander_goes_silent_or_away(sim_bridge, client, how):
    """Issue 20 item 6: a client that sent a trajectory and then freezes (SIGSTOP: no pong within
    ``command_watchdog``) or dies (SIGKILL: the connection closes) stops the arm mid-trajectory."""
    import signal
    import subprocess
    import sys

    driver, h, config = sim_bridge
    ros = client(h.port, config)
    proc = subprocess.Popen([sys.executable, "-c", COMMANDER, h.url], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)  # fmt: skip
    try:
        assert proc.stdout.readline().strip() == "sent", proc.stderr.read()
        wait_until(lambda: _moving(ros, 0.2) > 1e-3, 5.0, "the arm to follow the trajectory")
        proc.send_signal(getattr(signal, how))
        time.sleep(config.command_watchdog + 1.0)
        assert _moving(ros, 1.0) < 1e-3  # held, 6 s before the trajectory's end
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait(timeout=30)
        proc.stdout.close()
        proc.stderr.close()


def test_a_commander_whose_planner_hangs_stops_the_arm_within_the_watchdog(sim_bridge, client):
    """Issue 38 item 5: the application-level heartbeat beside the websocket ping. A commander that
    heartbeats from its own thread (as ``hw.executor.Executor``'s watch loop does) keeps the arm moving past the
    watchdog; once that thread stops (a hung planner) while roslibpy's network thread goes on
    answering pings, the bridge stops the arm within ``command_watchdog`` and the link stays up."""
    driver, h, config = sim_bridge
    watcher = client(h.port, config)
    ros = client(h.port, config)
    ros.heartbeat()
    q, _ = ros.joint_state()
    target = q.copy()
    target[0] += 0.5
    ros.send_trajectory(np.stack([q, target]), np.array([0.0, 60.0]))  # 60 simulated s: slow
    alive = time.monotonic() + 2 * config.command_watchdog
    while time.monotonic() < alive:  # the planner alive: heartbeats from this thread
        ros.heartbeat()
        time.sleep(0.02)
    assert _moving(watcher, 0.2) > 1e-3  # still following the trajectory, twice the watchdog on
    hung = time.monotonic()  # from here on no heartbeat: the planner hangs
    wait_until(lambda: _moving(watcher, 0.1) < 1e-4, config.command_watchdog + 1.0, "the arm to stop")
    assert time.monotonic() - hung < config.command_watchdog + 1.0
    assert ros.connected and ros.joint_state()[1] > hung  # the pings alone kept the link: it is up
    assert _moving(watcher, 0.5) < 1e-4  # held


def test_the_controller_refuses_out_of_limit_trajectories_with_the_reason(sim_bridge, client):
    """Issue 20 item 6: a 1.5 rad step of joint1 in 1 s (limit 1 rad/s) and a target beyond joint2's
    range are refused by the simulated controller; the reason comes back as an error status."""
    driver, h, config = sim_bridge
    ros = client(h.port, config)
    q, _ = ros.joint_state()
    fast, far = q.copy(), q.copy()
    fast[0] += 1.5
    far[1] = 3.0
    for target, words in ((fast, "over its speed limit 1.0 rad/s"), (far, "joint2 at waypoint 1")):
        ros.statuses.clear()
        ros.send_trajectory(np.stack([q, target]), np.array([0.0, 1.0] if target is fast else [0.0, 30.0]))
        wait_until(lambda: any(s.get("level") == "error" for s in ros.statuses), 3.0, "the refusal")
        status = next(s for s in ros.statuses if s.get("level") == "error")
        assert "the controller refused the trajectory" in status["msg"] and words in status["msg"]
        assert _moving(ros, 0.3) < 1e-3 and not ros.protective_stop()  # nothing moved


def test_recover_clears_a_joint_limit_stop_or_refuses_saying_why(sim_bridge, client):
    """Issue 20 item 5: a joint-limit protective stop is cleared by /robot/recover, which moves the
    joint back inside its range (the stop does not come back); with a force still over the
    protective limit, recover refuses and says why."""
    driver, h, config = sim_bridge
    ros = client(h.port, config)
    driver.inject("at_limit")  # joint1 turned against its upper hard stop
    wait_until(ros.protective_stop, 3.0, "the joint-limit stop")
    ros.recover()
    time.sleep(1.5)  # the back-off (0.5 simulated s or more) is over
    assert not ros.protective_stop() and not driver.protective_stop()
    q, _ = ros.joint_state()
    assert q[0] <= driver.index.upper[0] - 0.01  # back inside
    driver.inject("force_spike", duration=1000.0, force=400.0)  # something presses on the arm
    wait_until(ros.protective_stop, 3.0, "the force stop")
    with pytest.raises(RobotError, match="cannot recover: the force is"):
        ros.recover()
    assert ros.protective_stop()
    driver.inject("force_spike", duration=0.0)  # freed
    time.sleep(0.3)
    ros.recover()
    time.sleep(0.5)
    assert not ros.protective_stop()


def test_arm_over_ros_reports_a_trajectory_the_controller_refused_as_rejected(sim_bridge, client):
    """Issue 20 item 6 through ``hw.executor.Executor``: an envelope widened to the hard joint range lets a move
    within 5 mrad of joint7's stop through; the simulated controller refuses it, the bridge says
    why, and the move ends ``rejected`` with the controller's reason at once (not at its deadline)."""
    from hw import safety
    from hw.executor import Executor
    from robots.interface import PushStatus

    driver, h, config = sim_bridge
    lower, upper = safety.joint_ranges()
    hard = safety.override(  # the earlier tests may have left the arm anywhere (joint1 near its stop)
        safety.default_limits(), joint_lower=lower - 0.1, joint_upper=upper + 0.1,
        motion_lower=(-2.0, -2.0, -1.0), motion_upper=(2.0, 2.0, 2.0),
    )  # fmt: skip
    arm = Executor(client(h.port, config, connect=False), limits=hard)
    arm.connect()
    q, _ = arm.driver.joint_state()
    target = q.copy()
    target[6] = driver.index.upper[6] - 0.002  # wrist roll: in the hard range, not the controller's margin
    t0 = time.monotonic()
    report = arm.move_to(target)
    assert report.status is PushStatus.REJECTED, report.reason
    assert report.reason.startswith("controller:") and "outside its range" in report.reason, report.reason
    assert "joint7" in report.reason
    assert time.monotonic() - t0 < 3.0


# ------------------------------------------------------------- issue 34: what the bridge will not read


def _long_trajectory(points: int, ros_version: int = 1) -> dict:
    joints = np.tile(0.1 * np.arange(7), (points, 1))
    return codec.trajectory_message(joints, 0.5 + 0.01 * np.arange(points), CFG.joint_names, ros_version)


def test_a_message_too_large_to_read_is_answered_and_the_link_stays(bridge, raw):
    """Issue 34, case 12: a 10^5-point trajectory (16 MB of JSON) held the bridge's loop past the
    keepalive and the client was dropped (close 1011) with no word. Now a frame over
    ``max_message_bytes`` is answered unread: an error ``status`` with its ``id`` (on the topic), an
    ``action_result`` ABORTED and the status (as a ROS 2 goal); the connection goes on."""
    arm = FakeArm()
    h = bridge(arm)
    ws = raw(h.port)
    body = _long_trajectory(100_000)
    frame = json.dumps({"op": "publish", "id": "big", "topic": CFG.trajectory_topic, "msg": body})
    assert len(frame) > CFG.max_message_bytes == 4 * 1024 * 1024
    t0 = time.monotonic()
    ws.send(frame)
    status = recv_until(ws, lambda m: m.get("op") == "status" and m.get("id") == "big", timeout=10.0)
    assert status["level"] == "error" and "not read: larger than max_message_bytes" in status["msg"], status
    assert time.monotonic() - t0 < 5.0 and not arm.trajectories
    goal = {"op": "send_action_goal", "id": "g1", "action": CFG.trajectory_action,
            "action_type": CFG.trajectory_action_type, "args": {"trajectory": body}}  # fmt: skip
    ws.send(json.dumps(goal))
    result = recv_until(ws, lambda m: m.get("op") == "action_result" and m.get("id") == "g1", timeout=10.0)
    assert result["result"] is False and result["status"] == 6
    assert "max_message_bytes" in result["values"]["error_string"]
    recv_until(ws, lambda m: m.get("op") == "status" and m.get("id") == "g1", timeout=10.0)
    small = {"op": "publish", "id": "small", "topic": CFG.trajectory_topic, "msg": _long_trajectory(5)}
    ws.send(json.dumps(small))  # the same connection goes on
    wait_until(lambda: len(arm.trajectories) == 1, 5.0, "the short trajectory")
    assert h.clients == 1


def test_roslibpy_is_told_why_its_trajectory_was_not_read(bridge, client):
    """Case 12 through RosDriver (roslibpy): ``trajectory_refused()`` says why, the link stays up.

    The bridge's limit is lowered to 64 KiB so that a trajectory of 2,000 points exceeds it: one
    over the default 4 MiB (100,000 points) took the driver's thread long enough to build that, on a
    loaded 2-core CI machine, the joint states it had not read made the link stale (0.5 s) before it
    sent, and the test failed for that instead of the refusal."""
    h = bridge(FakeArm(), dataclasses.replace(CFG, max_message_bytes=64 * 1024))
    ros = client(h.port)
    ros.send_trajectory(np.tile(0.1 * np.arange(7), (2_000, 1)), 0.5 + 0.01 * np.arange(2_000))
    wait_until(lambda: ros.trajectory_refused() != "", 10.0, "the refusal")
    assert "larger than max_message_bytes" in ros.trajectory_refused()
    assert ros.connected


@pytest.mark.parametrize(
    "stamp, words",
    [
        ({"secs": 0, "nsecs": 1e30}, "nanoseconds must be in 0..999999999"),
        ({"secs": 0, "nsecs": -5}, "nanoseconds must be in 0..999999999"),
        ({"secs": 2**40, "nsecs": 0}, "seconds must fit an int32"),
        ({"secs": 0.5, "nsecs": 0}, "whole numbers"),
        ({"sec": 1, "nanosec": 1e9}, "nanoseconds must be in 0..999999999"),
    ],
)
def test_a_time_out_of_rostime_schema_is_an_error_status(bridge, raw, stamp, words):
    """Issue 34, case 13: ``nsecs = 1e30`` was taken silently (a waypoint 10^21 s away)."""
    arm = FakeArm()
    h = bridge(arm)
    ws = raw(h.port)
    body = _long_trajectory(2)
    body["points"][1]["time_from_start"] = stamp
    ws.send(json.dumps({"op": "publish", "id": "late", "topic": CFG.trajectory_topic, "msg": body}))
    status = recv_until(ws, lambda m: m.get("op") == "status" and m.get("id") == "late", timeout=5.0)
    assert status["level"] == "error" and "points[1].time_from_start" in status["msg"], status
    assert words in status["msg"]
    assert not arm.trajectories
    with pytest.raises(ValueError, match=words):
        pc2.stamp_to_seconds(stamp)
