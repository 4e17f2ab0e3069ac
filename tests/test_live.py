"""The live planner on the simulated PA-10: the arm (``hw.Arm`` over ``sims.physics.driver.SimDriver``), its
faults, and ``miil live`` as a real subprocess (log, resume, Ctrl-C).

The simulator runs ``SPEED`` times faster than real time; one module-scoped arm serves the fault
tests (the kinematics compile once).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("mujoco")

from hw import safety  # noqa: E402
from hw.arm import Arm  # noqa: E402
from robots.interface import Driver, PushCommand, PushStatus, Robot, SafetyViolation, StaleData  # noqa: E402
from sims.physics.driver import SimDriver  # noqa: E402

pytestmark = pytest.mark.usefixtures("mjx_rank_promotion")
SPEED = 8.0
ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def arm(mjx_rank_promotion):
    robot = Arm(SimDriver(seed=0, speed=SPEED))
    robot.connect()
    try:
        yield robot
    finally:
        robot.close()


# Seed 0 puts objects 0 and 1 at y < 0 (front, back), 2 and 3 at y > 0: pushing each one outwards,
# away from the others, keeps the rod's approach clear of the neighbours.
OUTWARDS = {0: -1.0, 1: -1.0, 2: 1.0, 3: 1.0}


def _object_push(arm, obj=0, **kw):
    """A push of object ``obj`` at the middle of its inner face, outwards along y (ground truth)."""
    lower, upper = arm.driver.object_boxes()[obj]
    sign = OUTWARDS[obj]
    contact = np.array([(lower[0] + upper[0]) / 2, lower[1] if sign > 0 else upper[1], 0.03])
    return PushCommand(contact, np.array([0.0, sign, 0.0]), **kw)


def test_a_push_moves_the_object_and_reports_done(arm):
    assert isinstance(arm, Robot) and isinstance(arm.driver, Driver)  # the interfaces, structurally
    before = arm.driver.object_positions()
    report = arm.execute(_object_push(arm, 3))
    assert report.status is PushStatus.DONE, report.reason
    moved = np.linalg.norm(arm.driver.object_positions() - before, axis=1)
    assert moved[3] > 0.02 and (moved[:3] < 0.01).all()
    assert report.trajectory.shape[1] == 7 and report.trajectory.shape[0] > 10
    assert 0 < report.peak_force < arm.limits.force_limit


@pytest.mark.parametrize(
    ("contact", "direction", "rule"),
    [
        ((np.nan, 0.0, 0.03), (0.0, 1.0, 0.0), "finite"),
        ((2.0, 0.0, 0.03), (0.0, 1.0, 0.0), "workspace"),
        ((0.6, 0.0, 0.03), (0.0, 0.0, 1.0), "unit_direction"),
    ],
)
def test_a_bad_push_is_rejected_and_nothing_is_sent(arm, contact, direction, rule):
    sent = []
    original = arm.driver.send_trajectory
    arm.driver.send_trajectory = lambda *a: sent.append(a)  # record whether anything is sent
    try:
        report = arm.execute(PushCommand(np.array(contact), np.array(direction)))
    finally:
        arm.driver.send_trajectory = original
    assert report.status is PushStatus.REJECTED and report.reason.startswith(rule), report.reason
    assert sent == []


def _in_contact(arm, push):
    """Simulated seconds from now until the rod is in the push phase of ``push``."""
    plan = arm.kinematics.plan_push(push, arm.driver.joint_state()[0])
    return float(plan.times[np.argmax(plan.pushing)]) + 0.2


def test_a_single_force_spike_does_not_stop_a_push_but_a_sustained_one_does(arm):
    push = _object_push(arm, 2)
    # One step over the limit (with the contact force, the filtered mean stays below it).
    arm.driver.inject("force_spike", duration=0.004, force=60.0, after=_in_contact(arm, push))
    report = arm.execute(push)
    assert report.status is PushStatus.DONE, report.reason
    push = _object_push(arm, 2)
    arm.driver.inject("force_spike", duration=1.0, force=80.0, after=_in_contact(arm, push))  # sustained
    report = arm.execute(push)
    assert report.status is PushStatus.FORCE_STOP, report.reason
    assert report.peak_force > arm.limits.force_limit
    assert arm.driver.joint_state()[0] is not None and arm.state().ok  # lifted, ready for the next


def test_stale_state_ends_the_push_comms_lost_and_stops_the_arm(arm):
    push = _object_push(arm, 1)
    arm.driver.inject("stale_state", duration=0.5, after=_in_contact(arm, push))
    report = arm.execute(push)
    assert report.status is PushStatus.COMMS_LOST, report.reason
    assert "no fresh joint state" in report.reason
    time.sleep(1.0)  # the state stream is back
    q0, _ = arm.driver.joint_state()
    time.sleep(0.5)
    q1, _ = arm.driver.joint_state()
    assert np.abs(q1 - q0).max() < 1e-3  # held where it was stopped
    assert arm.state().ok


def test_an_arm_that_does_not_move_ends_the_push_at_its_deadline(arm):
    arm.driver.inject("ignore_commands", duration=1000.0)  # trajectories are dropped
    try:
        report = arm.execute(_object_push(arm, 3))
    finally:
        arm.driver.inject("ignore_commands", duration=0.0)  # clears it
    assert report.status is PushStatus.TIMEOUT, report.reason
    assert arm.execute(_object_push(arm, 3)).status is PushStatus.DONE  # the next one goes through


def test_protective_stop_needs_an_explicit_recover(arm):
    arm.driver.inject("protective_stop")
    report = arm.execute(_object_push(arm, 0))
    assert report.status is PushStatus.PROTECTIVE_STOP
    assert arm.execute(_object_push(arm, 0)).status is PushStatus.PROTECTIVE_STOP  # never automatic
    assert not arm.state().ok
    arm.recover()
    arm.stop()
    arm.stop()  # idempotent
    report = arm.execute(_object_push(arm, 0))
    assert report.status is PushStatus.DONE, report.reason


def test_a_stale_camera_is_an_error_not_an_old_cloud(arm):
    arm.driver.inject("stale_camera", duration=60.0)
    try:
        with pytest.raises(StaleData):
            arm.observe([(0.3, 0.0, 0.6)])
    finally:
        arm.driver.inject("stale_camera", duration=0.0)  # clears it
    assert arm.state().ok


def test_observe_returns_base_frame_clouds_of_the_table(arm):
    cloud = arm.observe([(0.3, 0.0, 0.6)])
    assert cloud.points.shape[:2] == cloud.valid.shape == (1, 64 * 48)
    pts = cloud.points[cloud.valid]
    assert pts.shape[0] > 1000
    assert np.median(pts[:, 2]) == pytest.approx(0.0, abs=0.01)  # most of what it sees is the table
    with pytest.raises(SafetyViolation):
        arm.observe([(3.0, 0.0, 0.5)])  # out of reach


def _live(out, *extra, timeout=600, rerun=False):
    cmd = [sys.executable, "-m", "studies.cli", "live", "--robot", "sim", "--speed", str(SPEED),
           "--segments", "12", "--out", str(out), *([] if rerun else ["--no-rerun"]), *extra]  # fmt: skip
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env, cwd=ROOT)


def _records(out):
    return [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]


def test_miil_live_ctrl_c_during_a_push_then_resume(tmp_path):
    """``miil live --robot sim`` as a user runs it: a SIGINT during the first push stops the arm and
    leaves a complete log; the same command again is refused (never overwrites a session);
    ``--resume`` continues and finishes with the curve, the PNGs and a Rerun recording."""
    out = tmp_path / "live"
    cmd = [sys.executable, "-m", "studies.cli", "live", "--robot", "sim", "--speed", "1", "--segments", "12",
           "--actions", "2", "--out", str(out), "--no-png"]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT,
                            env=dict(os.environ, JAX_PLATFORMS="cpu"))  # fmt: skip
    try:
        deadline = time.monotonic() + 300
        while not (out / "log.jsonl").exists() or not (out / "log.jsonl").read_text().strip():
            assert proc.poll() is None, proc.stderr.read()[-3000:]
            assert time.monotonic() < deadline
            time.sleep(0.2)
        time.sleep(3.0)  # the first push is under way (real time)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130, err[-3000:]
    assert "arm was stopped" in err
    records = _records(out)  # every line is complete JSON
    assert [r["kind"] for r in records] == ["begin"]
    assert (out / "session.rrd").read_bytes()[:4] == b"RRF2"  # a Rerun recording
    again = _live(out, "--actions", "2")
    assert again.returncode == 2 and "not empty" in again.stderr  # never overwrites a session
    resumed = _live(out, "--actions", "2", "--resume")
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert "step 2/2" in resumed.stdout
    records = _records(out)
    assert [r["kind"] for r in records] == ["begin", "step", "step"]
    assert [r["step"] for r in records[1:]] == [1, 2]
    summary = json.loads((out / "summary.json").read_text())
    assert len(summary["error"]) == 3 and all(0 <= e <= 1 for e in summary["error"])
    assert (out / "curves.csv").exists() and (out / "steps" / "step_02.png").exists()


def test_safety_defaults_are_the_pa10s():
    limits = safety.default_limits()
    assert np.all(limits.joint_lower < 0) and np.all(limits.joint_upper > 0)
