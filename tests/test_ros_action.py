"""Issue 26 items 2-5 on 127.0.0.1 with the real bridge and the real roslibpy client: the
FollowJointTrajectory action (ROS 1 actionlib topics and ROS 2 action operations), the camera pose
from /tf, and the driver profiles (ur_robot_driver, franka_ros) against a bridge that looks like them.

Every bridge and client is stopped by its fixture, also when a test fails; every wait is bounded.
"""

from __future__ import annotations

import dataclasses
import threading
import time

import numpy as np
import pytest

pytest.importorskip("roslibpy")
pytest.importorskip("websockets")

from hw.ros import server as hb  # noqa: E402
from hw.ros.client import RosDriver  # noqa: E402
from hw.ros.settings import PROFILES, RosConfig  # noqa: E402
from hw.ros.tf import TfBuffer, pose7_to_matrix  # noqa: E402
from robots.interface import Plan, PushStatus, RobotError, SafetyViolation, StaleData  # noqa: E402

HOST = "127.0.0.1"
NAMES6 = tuple(f"j{i}" for i in range(1, 7))
NAMES7 = tuple(f"joint{i}" for i in range(1, 8))  # the PA-10's, for hw.executor.Executor


class Kin:
    """Kinematics stand-in for ``hw.executor.Executor`` (the motions here are given as plans)."""

    arm = "pa10"
    num_joints = 7

    def view_joints(self, position, look_at):
        return np.zeros(7), True

    def camera_pose(self, joints):
        raise AssertionError("the kinematics must not be asked")


def base_config(**kw) -> RosConfig:
    kw.setdefault("joint_names", NAMES6)
    return RosConfig(trajectory_interface="action", state_rate=50.0, connect_timeout=5.0,
                     service_timeout=1.0, command_watchdog=2.0, **kw)  # fmt: skip


class LineArm:
    """A ``Driver`` of ``n`` joints that follows the last trajectory exactly (linear between
    waypoints, on its own clock); ``stop()`` holds where it is; commands are recorded."""

    def __init__(self, n: int):
        self.n = n
        self._lock = threading.Lock()
        self._t0 = time.monotonic()
        self.q = np.linspace(-0.3, 0.3, n)
        self.plan = None  # (start, joints, times)
        self.stops = self.recovers = 0
        self.pstop = False
        self.trajectories = 0

    def connect(self): ...

    def close(self): ...

    def now(self) -> float:
        return 500.0 + time.monotonic() - self._t0

    def _at(self, t: float) -> np.ndarray:
        if self.plan is None:
            return self.q
        start, joints, times = self.plan
        s = t - start
        return np.array([np.interp(s, times, joints[:, j]) for j in range(self.n)])

    def joint_state(self):
        with self._lock:
            t = self.now()
            return self._at(t), t

    def wrench(self):
        return np.zeros(6), self.now()

    def protective_stop(self) -> bool:
        return self.pstop

    def send_trajectory(self, joints, times) -> None:
        if np.any(np.abs(joints) > 3.0):
            raise SafetyViolation("the controller refused the trajectory: beyond 3 rad")
        with self._lock:
            self.q = self._at(self.now())
            self.plan = (self.now(), np.array(joints), np.array(times))
            self.trajectories += 1

    def stop(self) -> None:
        with self._lock:
            self.q = self._at(self.now())
            self.plan = None
            self.stops += 1

    def recover(self) -> None:
        self.recovers += 1
        self.pstop = False

    def cloud(self, after):
        raise StaleData("no camera")


def wait_until(cond, timeout: float, what: str):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():
            return
        time.sleep(0.01)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


@pytest.fixture
def rig():
    """``rig(config, n=None, **serve_kw) -> (arm, handle, connected RosDriver)``; all stopped at teardown."""
    handles, drivers = [], []

    def start(config: RosConfig, n: int | None = None, client_config: RosConfig | None = None, **kw):
        arm = LineArm(n or len(config.joint_names))
        h = hb.serve(arm, HOST, 0, config, **kw)
        handles.append(h)
        d = RosDriver(config=client_config or config, host=HOST, port=h.port)
        drivers.append(d)
        d.connect()
        return arm, h, d

    yield start
    for d in drivers:
        d.close()
    for h in handles:
        h.stop()


def segment(arm: LineArm, driver: RosDriver, delta=0.2, seconds=0.4):
    q, _ = driver.joint_state()
    target = q + delta
    return np.stack([q, target]), np.array([0.0, seconds])


@pytest.mark.parametrize("ros_version", [1, 2])
def test_a_goal_succeeds_with_feedback(rig, ros_version):
    arm, h, ros = rig(base_config(ros_version=ros_version))
    joints, times = segment(arm, ros, seconds=0.6)
    ros.send_trajectory(joints, times)
    result = ros.wait_trajectory(4.0)
    assert result.state == "SUCCEEDED" and result.error_code == 0, result
    assert ros.trajectory_refused() == ""
    assert arm.trajectories == 1
    wait_until(lambda: np.abs(ros.joint_state()[0] - joints[-1]).max() < 1e-6, 2.0, "the arm at the goal")
    assert ros.feedback is not None and len(ros.feedback["actual"]["positions"]) == 6


@pytest.mark.parametrize("ros_version", [1, 2])
def test_the_controller_aborts_a_goal_and_the_arm_reports_it_rejected_with_the_reason(rig, ros_version):
    """A controller that gives up mid-goal (PATH_TOLERANCE_VIOLATED) -> ``hw.executor.Executor`` ends the motion
    ``rejected`` with ``controller: goal aborted: PATH_TOLERANCE_VIOLATED (-4): ...`` at once."""
    from hw.executor import Executor

    arm, h, ros = rig(base_config(ros_version=ros_version, joint_names=NAMES7))
    joints, times = segment(arm, ros, seconds=3.0)
    plan = Plan(joints, times, np.zeros((2, 3)), True)
    robot = Executor(ros, kinematics=Kin())
    robot._connected = True
    timer = threading.Timer(0.5, h.abort_goal, (-4, "joint 2 left the path (test)"))
    timer.start()
    try:
        t0 = time.monotonic()
        report = robot._follow(plan, watch_force=False)
    finally:
        timer.cancel()
        timer.join()
    assert report.status is PushStatus.REJECTED, report
    assert (
        report.reason
        == "controller: goal aborted: PATH_TOLERANCE_VIOLATED (-4): joint 2 left the path (test)"
    )
    assert time.monotonic() - t0 < 2.0 and report.moved_arm
    assert ros.trajectory_result().state == "ABORTED"


@pytest.mark.parametrize("ros_version", [1, 2])
def test_path_tolerance_and_goal_tolerance_violations_abort(rig, ros_version):
    """The bridge's own checks: an arm stuck mid-way violates a path tolerance (-4); one that stops
    short of the goal past goal_time_tolerance violates the goal tolerance (-5)."""
    cfg = base_config(ros_version=ros_version, path_tolerance=0.01, goal_time_tolerance=0.2)
    arm, h, ros = rig(cfg)
    joints, times = segment(arm, ros, seconds=1.0)
    ros.send_trajectory(joints, times)
    time.sleep(0.2)
    arm.stop()  # the arm stops behind the bridge's back: it falls off the path
    result = ros.wait_trajectory(3.0)
    assert result.state == "ABORTED" and result.error_code == -4, result
    assert "from the path" in ros.trajectory_refused()
    ros2 = RosDriver(config=dataclasses.replace(cfg, path_tolerance=0.0), host=HOST, port=h.port)
    try:
        ros2.connect()
        joints, times = segment(arm, ros2, seconds=0.3)
        ros2.send_trajectory(joints, times)
        time.sleep(0.1)
        arm.stop()
        result = ros2.wait_trajectory(3.0)
        assert result.state == "ABORTED" and result.error_code == -5, result
        assert "GOAL_TOLERANCE_VIOLATED (-5)" in ros2.trajectory_refused()
    finally:
        ros2.close()


@pytest.mark.parametrize("ros_version", [1, 2])
def test_ctrl_c_mid_goal_cancels_it_and_the_arm_stops(rig, ros_version):
    """Ctrl-C (``Arm.cancel``) mid-motion: ``Executor`` stops the driver, which cancels the goal; the
    bridge sees the cancel (the goal ends preempted, the arm holds) and it is no refusal."""
    from hw.executor import Executor

    cfg = base_config(ros_version=ros_version, stop_service="", joint_names=NAMES7)  # the cancel is the stop
    arm, h, ros = rig(cfg)
    joints, times = segment(arm, ros, seconds=3.0)
    robot = Executor(ros, kinematics=Kin())
    robot._connected = True
    timer = threading.Timer(0.4, robot.cancel.set)
    timer.start()
    try:
        with pytest.raises(KeyboardInterrupt):
            robot._follow(Plan(joints, times, np.zeros((2, 3)), True), watch_force=False)
    finally:
        timer.cancel()
        timer.join()
    result = ros.wait_trajectory(2.0)
    assert result.state == "PREEMPTED" and result.canceled and ros.trajectory_refused() == ""
    goals = [g for g in h.bridge.goals.values() if g.kind == "trajectory"]
    assert [g.status for g in goals] == ["PREEMPTED"] and goals[0].text == "canceled by the client"
    assert arm.stops == 1 and arm.plan is None
    time.sleep(0.2)  # joint states sent before the stop have arrived
    q0, _ = ros.joint_state()
    time.sleep(0.3)
    assert np.abs(ros.joint_state()[0] - q0).max() < 1e-9  # held
    assert np.abs(q0 - joints[-1]).max() > 0.05  # well before the end


@pytest.mark.parametrize("ros_version", [1, 2])
def test_invalid_joints_and_a_refused_goal_are_rejected(rig, ros_version):
    cfg = base_config(ros_version=ros_version)
    arm, h, ros = rig(cfg)
    joints, times = segment(arm, ros)
    ros.config = dataclasses.replace(cfg, joint_names=tuple(f"x{i}" for i in range(6)))  # other names
    ros.send_trajectory(joints, times)
    result = ros.wait_trajectory(2.0)
    assert result.state == "REJECTED" and result.error_code == -2, result
    assert ros.trajectory_refused().startswith("goal rejected: INVALID_JOINTS (-2): ")
    ros.config = cfg
    far = joints.copy()
    far[-1, 0] = 3.5  # beyond the controller's own limit
    ros.send_trajectory(far, times)
    result = ros.wait_trajectory(2.0)
    assert result.state == "REJECTED" and result.error_code == -1
    assert "beyond 3 rad" in ros.trajectory_refused() and arm.trajectories == 0


def test_topic_interface_without_stop_service_stops_with_an_empty_trajectory(rig):
    cfg = dataclasses.replace(base_config(stop_service=""), trajectory_interface="topic")
    arm, h, ros = rig(cfg)
    joints, times = segment(arm, ros, seconds=3.0)
    ros.send_trajectory(joints, times)
    wait_until(lambda: arm.trajectories == 1, 2.0, "the trajectory")
    ros.stop()
    wait_until(lambda: arm.stops == 1, 2.0, "the stop (an empty JointTrajectory)")


# --------------------------------------------------------------------------- /tf


def _rot(axis: int, angle: float) -> np.ndarray:
    m = np.eye(4)
    c, s = np.cos(angle), np.sin(angle)
    i, j = [(1, 2), (0, 2), (0, 1)][axis]
    m[i, i], m[i, j], m[j, i], m[j, j] = c, -s, s, c
    return m


def _flange(joints):
    m = _rot(2, float(joints[0])) @ _rot(1, float(joints[1]))
    m[:3, 3] = [0.3 + 0.1 * joints[2], 0.0, 0.5]
    return m


CAM = pose7_to_matrix([0.02, -0.01, 0.05, 0.5, -0.5, 0.5, 0.5])  # flange -> camera (optical)


def tf_config(**kw) -> RosConfig:
    return base_config(camera_pose="tf", base_frame="base_link", camera_frame="camera_optical", **kw)


def test_camera_pose_from_tf_a_moving_link_and_a_static_one(rig):
    cfg = tf_config()
    arm, h, ros = rig(cfg, transforms=lambda q: [("base_link", "flange", _flange(q))],
                      static_transforms=[("flange", "camera_optical", CAM)])  # fmt: skip
    wait_until(lambda: {"camera_optical", "base_link"} <= set(ros.tf.frames()), 3.0, "/tf and /tf_static")
    time.sleep(0.1)
    q, stamp = ros.joint_state()
    pose = ros.camera_pose(stamp)
    np.testing.assert_allclose(pose, _flange(q) @ CAM, atol=1e-6)
    with pytest.raises(StaleData, match="no sample within 0.2 s"):
        ros.camera_pose(stamp - 30.0)  # long before the buffer: stale, and no fallback


def test_camera_pose_falls_back_on_camera_transform_or_says_what_is_missing(rig):
    fallback = (0.1, 0.2, 0.9, 0.0, 0.0, 0.0, 1.0)
    cfg = tf_config(camera_transform=fallback)
    arm, h, ros = rig(cfg, transforms=lambda q: [("base_link", "flange", _flange(q))])  # no camera link
    wait_until(lambda: "flange" in ros.tf.frames(), 3.0, "/tf")
    np.testing.assert_allclose(ros.camera_pose(ros.now()), pose7_to_matrix(fallback))
    ros.config = dataclasses.replace(cfg, camera_transform=())
    with pytest.raises(
        StaleData, match=r"no tf chain base_link -> camera_optical.*no \[ros\] camera_transform"
    ):
        ros.camera_pose(ros.now())
    ros.config = dataclasses.replace(cfg, camera_pose="kinematics")
    assert ros.camera_pose(ros.now()) is None  # the arm's kinematics decide


def test_arm_observe_uses_the_drivers_camera_pose():
    """``hw.executor.Executor.observe`` takes ``driver.camera_pose(stamp)`` when there is one."""
    from hw.executor import Executor

    pose = pose7_to_matrix([0.5, 0.0, 1.0, 1.0, 0.0, 0.0, 0.0])

    class Drv(LineArm):
        def cloud(self, after):
            return np.array([[0.0, 0.0, 1.0]]), np.zeros((1, 3)), np.ones(1, bool), self.now()

        def camera_pose(self, stamp):
            return pose

    robot = Executor(Drv(7), kinematics=Kin())
    robot.move_to = lambda q: type("R", (), {"status": PushStatus.DONE, "reason": ""})()
    cloud = robot.observe(np.array([[0.5, 0.0, 0.8]]))
    np.testing.assert_allclose(cloud.points[0, 0], [0.5, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(cloud.camera_poses[0], pose)


def test_tf_buffer_composes_through_a_common_ancestor():
    rng = np.random.default_rng(0)
    a, b, c = (pose7_to_matrix([*rng.normal(size=3), *rng.normal(size=4)]) for _ in range(3))
    buf = TfBuffer()
    buf.add("world", "base", a, static=True)
    buf.add("world", "arm", b, stamp=10.0)
    buf.add("arm", "cam", c, static=True)
    np.testing.assert_allclose(buf.lookup("base", "cam", 10.1), np.linalg.inv(a) @ b @ c, atol=1e-9)
    buf.add("world", "arm", np.eye(4), stamp=11.0)
    np.testing.assert_allclose(buf.lookup("world", "cam", 10.9), c, atol=1e-12)  # the nearest sample


# --------------------------------------------------------------------------- profiles


def test_profiles_load_by_name_or_path_and_errors_are_clear(tmp_path):
    assert set(PROFILES) == {"ur_robot_driver", "franka_ros"}
    ur = RosConfig.from_profile("ur_robot_driver", overrides={"port": 9191})
    assert ur.port == 9191 and len(ur.joint_names) == 6 and ur.protective_stop_ok == (1, 2)
    fr = RosConfig.from_profile(hb.__file__.replace("server.py", "profiles/franka_ros.toml"))
    assert fr.recover_action == "/franka_control/error_recovery" and len(fr.joint_names) == 7
    with pytest.raises(ValueError, match="unknown ROS driver profile 'kuka'"):
        RosConfig.from_profile("kuka")
    bad = tmp_path / "bad.toml"
    bad.write_text('[ros]\ntrajectory_interface = "service"\n')
    with pytest.raises(ValueError, match="trajectory_interface must be one of"):
        RosConfig.from_profile(bad)
    with pytest.raises(ValueError, match="camera_transform must be 7 finite numbers"):
        RosConfig(camera_transform=(1.0, 2.0))
    with pytest.raises(ValueError, match="recover_service or recover_action"):
        RosConfig(recover_service="")
    with pytest.raises(ValueError, match="trajectory_action must be an absolute name"):
        RosConfig(trajectory_action="ctrl/follow")


@pytest.mark.parametrize("profile", PROFILES)
def test_each_profile_against_a_bridge_that_looks_like_that_driver(rig, profile):
    """The bridge takes the profile too: the vendor's names and joints, a goal that succeeds, the
    protective stop read from the vendor's mode field, recovery its way (UR: dashboard unlock then
    play; Franka: the error recovery action), stop() by cancel, the camera pose from /tf."""
    cfg = RosConfig.from_profile(profile, overrides={"service_timeout": 1.0, "connect_timeout": 5.0})
    cam = pose7_to_matrix([0.4, 0.0, 0.8, 1.0, 0.0, 0.0, 0.0])
    arm, h, ros = rig(cfg, static_transforms=[(cfg.base_frame, cfg.camera_frame, cam)])
    b = h.bridge
    assert cfg.trajectory_action + "/goal" in b.subscribed and cfg.protective_stop_topic in b.published
    joints, times = segment(arm, ros, seconds=0.4)
    ros.send_trajectory(joints, times)
    assert ros.wait_trajectory(3.0).state == "SUCCEEDED"
    arm.pstop = True
    wait_until(ros.protective_stop, 2.0, f"the stop on {cfg.protective_stop_topic}")
    ros.recover()
    assert arm.recovers == 1
    wait_until(lambda: not ros.protective_stop(), 2.0, "the stop to clear")
    joints, times = segment(arm, ros, seconds=3.0)
    ros.send_trajectory(joints, times)
    time.sleep(0.3)
    ros.stop()  # no stop service in either profile: the cancel
    assert ros.wait_trajectory(2.0).state == "PREEMPTED" and arm.stops == 1
    wait_until(lambda: cfg.camera_frame in ros.tf.frames(), 2.0, "/tf_static")
    np.testing.assert_allclose(ros.camera_pose(ros.now()), cam, atol=1e-9)
    if profile == "franka_ros":
        arm.recover = lambda: (_ for _ in ()).throw(SafetyViolation("reflex still active"))
        with pytest.raises(RobotError, match="error_recovery failed: ABORTED.*reflex still active"):
            ros.recover()
