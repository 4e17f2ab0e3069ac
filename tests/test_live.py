"""The live planner on the simulated PA-10: the arm (``hw.executor.Executor`` over
``sims.physics.driver.SimDriver``), its faults, and ``miil live`` as a real subprocess (log, resume,
Ctrl-C).

The simulator runs ``SPEED`` times faster than real time; one module-scoped arm serves the fault
tests (the kinematics compile once).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("mujoco")

from hw import safety  # noqa: E402
from hw.executor import Executor  # noqa: E402
from miil_jax.perception import SIDE_AIM  # noqa: E402
from robots.interface import Driver, PushCommand, PushStatus, Robot, SafetyViolation, StaleData  # noqa: E402
from sims.physics.driver import SimDriver  # noqa: E402
from studies import live  # noqa: E402
from studies.live_options import LiveOptions, check_options, ros_table  # noqa: E402
from studies.live_session import VIEWS, passed_over  # noqa: E402

pytestmark = pytest.mark.usefixtures("mjx_rank_promotion")
SPEED = 8.0
ROOT = Path(__file__).resolve().parent.parent


def _live(out, *extra, timeout=600, rerun=False):
    cmd = [sys.executable, "-m", "studies.cli", "live", "--robot", "sim", "--speed", str(SPEED),
           "--out", str(out), *([] if rerun else ["--no-rerun"]), *extra]  # fmt: skip
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env, cwd=ROOT)


def _records(out):
    return [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]


def _args(out, *extra):
    """``miil live``'s options as its parser reads them."""
    parser = argparse.ArgumentParser()
    live.add_arguments(parser)
    return parser.parse_args(
        ["--robot", "sim", "--speed", str(SPEED), "--out", str(out), "--no-rerun", *extra]
    )


def _options(out, *extra):
    """The same options, frozen as the command freezes them."""
    return LiveOptions.from_args(_args(out, *extra))


AIMED = {"friction cone", "start blocked", "neighbour"}  # the reasons only an aimed push has


def test_resume_continues_in_the_world_the_last_step_left_with_aimed_pushes(tmp_path):
    """Item 1 and 9 of issue 20: ``--resume`` restores the simulated world's exact state of the last
    logged step (the objects do not jump back to the seed's start), observes afresh without
    learning, and every push is aimed from the cloud like the study's, the reasons on the console
    and in the log; summary.json's seconds add up all invocations."""
    out = tmp_path / "live"
    # Six objects: a crowded table, so that some pushes are rejected by the aim (with four, every
    # push of seed 0 has been feasible since the camera of issue 35).
    first = _live(out, "--actions", "1", "--no-png", "--objects", "6")
    assert first.returncode == 0, first.stderr[-3000:]
    assert "Failed to import" not in first.stdout  # MJX's note about mujoco_warp (issue 20 item 8)
    feasible = r"step 1/1: .* \d+ of 30 pushes feasible \(rejected: .*(friction cone|neighbour)"
    assert re.search(feasible, first.stdout), first.stdout
    records = _records(out)
    aim = json.loads(json.dumps(SIDE_AIM._asdict()))
    assert records[0]["episode_config"]["aim"] == aim  # the study's
    step1 = records[2]
    assert records[1] == {**records[1], "kind": "push", "step": 1, "pushed": step1["pushed"]}  # before it ran
    assert len(step1["reasons"]) == 30 and step1["reasons"][step1["pushed"]] == "ok"
    assert AIMED & set(step1["reasons"])  # rejections that only aimed pushes make
    start, after1 = np.array(records[0]["object_positions"]), np.array(step1["object_positions"])
    assert np.linalg.norm(after1 - start, axis=1).max() > 0.01  # step 1 moved an object
    resumed = _live(out, "--actions", "2", "--resume", "--no-png", "--objects", "6")
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert "observed afresh before step 2 (resume)" in resumed.stdout and "step 2/2" in resumed.stdout
    records = _records(out)
    assert [r["kind"] for r in records] == ["begin", "push", "step", "observe", "push", "step"]
    seen = np.array(records[3]["object_positions"])
    np.testing.assert_allclose(seen, after1, atol=1e-3)  # the world as step 1 left it, not the start
    assert not records[3].get("learnt")  # a baseline: nothing credited to a push
    summary = json.loads((out / "summary.json").read_text())
    assert summary["steps"] == 2 and len(summary["invocations"]) == 2
    assert summary["seconds"] == pytest.approx(sum(summary["invocations"]))
    assert summary["invocations"][0] == pytest.approx(records[2]["wall"]["elapsed_s"])


def test_a_push_whose_look_fails_is_logged_unknown_and_observed_again(tmp_path, capsys):
    """Item 2 of issue 20: the camera drops the first frame after push 1; the push is logged (it
    ran), its outcome unknown and not learnt from; the scene is observed afresh before push 2."""
    drivers = []

    def make_driver(args):
        driver = SimDriver(args.seed, objects=args.objects, speed=args.speed)
        driver.inject("drop_frames", skip=len(VIEWS), frames=1)  # the look after push 1 fails
        drivers.append(driver)
        return driver

    out = tmp_path / "live"
    summary = live.run(_args(out, "--actions", "2"), make_driver=make_driver)
    records = _records(out)
    assert [r["kind"] for r in records] == ["begin", "push", "step", "observe", "push", "step"]
    step1, look, step2 = (r for r in records[1:] if r["kind"] != "push")
    assert step1["outcome"] == "unknown" and not step1["learnt"] and step1["report"]["status"] == "done"
    assert "StaleData" in step1["look_error"] and not any(step1["moved"])
    assert look["why"] == "unknown outcome" and look["before_step"] == 2
    assert step2["outcome"] == "observed" and step2["learnt"]
    assert summary["outcomes"] == {"observed": 1, "rejected": 0, "unknown": 1, "interrupted": 0}
    assert step2["counts_digest"] != step1["counts_digest"]  # learnt from step 2 only
    pictures = sorted(p.name for p in (out / "steps").iterdir())
    assert pictures == ["step_00.png", "step_02.png"]  # the first look, and each push seen (not the unknown)
    printed = capsys.readouterr().out
    assert "outcome unknown, observed again first" in printed


@pytest.mark.slow  # 60 s on the 2-core CI machine; the UR5e's ROS session checks every candidate in CI
def test_every_candidate_is_checked_by_the_arm_and_the_next_most_informative_is_pushed(tmp_path, capsys):
    """Issue 38 item 1 (the paper's III-F): every push the aim kept is planned and checked by the
    arm before the choice (here a [safety] workspace that ends at x 0.62 m refuses the far
    objects' pushes, which the aim, with the study's larger box, keeps); a refused push is never
    chosen, the log names each refusal (``arm_refusals``, reason ``envelope``) and every more
    informative push passed over with why (``passed_over``), and the console counts them."""
    config = tmp_path / "live.toml"
    config.write_text("[safety]\nworkspace_upper = [0.62, 0.45, 0.4]\n")
    out = tmp_path / "live"
    live.run(_args(out, "--actions", "2", "--no-png", "--config", str(config)))
    steps = [r for r in _records(out) if r["kind"] == "step"]
    assert len(steps) == 2
    refused_any = False
    for r in steps:
        refusals, reasons, v = r["arm_refusals"], r["reasons"], r["pushed"]
        assert len(refusals) == 30 and refusals[v] == "" and reasons[v] == "ok"
        for i, (why, reason) in enumerate(zip(refusals, reasons, strict=True)):
            if why is None:  # not a candidate: the aim (or, "ok", the controller earlier) rejected it
                assert reason not in ("envelope", "unreachable") and not r["feasible"][i]
            elif why:
                refused_any = True
                assert reason == ("unreachable" if why.startswith("ik:") else "envelope")
                assert why.startswith(("workspace:", "ik:", "joint_", "table:", "speed:")), why
        gains = np.array(r["scores"])
        passed = {p["segment"]: p for p in r["passed_over"]}
        more = [i for i in range(30) if gains[i] > gains[v] and not r["feasible"][i]]
        assert set(more) <= set(passed), (more, passed)
        for i in more:
            assert passed[i]["why"].startswith(reasons[i])
    assert refused_any  # the narrowed envelope refused some of the aim's pushes
    printed = capsys.readouterr().out
    assert re.search(r"\d+ of 30 pushes feasible \(rejected: .*\d+ envelope", printed), printed


@pytest.mark.parametrize(
    ("option", "value", "words"),
    [
        ("--push-speed", "nan", "--push-speed must be a finite"),
        ("--push-speed", "0.5", "max_cartesian_speed"),
        ("--speed", "inf", "--speed must be a finite"),
        ("--actions", "0", "--actions must be >= 1"),
        ("--objects", "0", "--objects must be >= 1"),
        ("--reconnect-timeout", "nan", "--reconnect-timeout"),
    ],
)
def test_every_live_option_is_checked_before_anything_starts(tmp_path, option, value, words):
    with pytest.raises(ValueError, match=re.escape(words)):
        check_options(_options(tmp_path / "x", option, value), {})
    with pytest.raises(ValueError, match="ws://"):
        check_options(_options(tmp_path, "--robot", "ros", "--url", "http://127.0.0.1:9090"), {})
    with pytest.raises(ValueError, match="unknown keys"):
        check_options(_options(tmp_path), {"live": {"episode": {"aim": {"reach2": 1.0}}}})


def test_a_driver_profile_sets_the_ros_table_under_the_config_and_is_checked_first(tmp_path):
    """``--profile``: the vendor driver's names (its joint names over the arm's), ``[ros]`` keys of
    ``--config`` over the profile's; an unknown profile, or one without ``--robot ros``, refused."""
    from hw.ros.settings import RosConfig
    from robots import description

    table = ros_table({"ros": {"wrench_topic": "/mine"}}, "ur5e", "ur_robot_driver")
    cfg = RosConfig.from_table(table)
    assert cfg.trajectory_interface == "action" and cfg.camera_pose == "tf" and cfg.wrench_topic == "/mine"
    assert cfg.joint_names[0] == "shoulder_pan_joint"
    assert ros_table({}, "pa10")["joint_names"] == list(description.load("pa10").joint_names)
    with pytest.raises(ValueError, match="unknown ROS driver profile 'kuka'"):
        check_options(_options(tmp_path, "--robot", "ros", "--profile", "kuka"), {})
    with pytest.raises(ValueError, match="needs --robot ros"):
        check_options(_options(tmp_path, "--profile", "ur_robot_driver"), {})


def test_miil_live_refuses_a_nan_push_speed_before_anything_starts(tmp_path):
    out = tmp_path / "live"
    run = _live(out, "--push-speed", "nan", timeout=120)
    assert run.returncode == 2 and "--push-speed must be a finite number" in run.stderr, run.stderr[-2000:]
    assert not out.exists()  # nothing was made
    assert "Failed to import" not in run.stdout


@pytest.fixture(scope="module")
def arm(mjx_rank_promotion):
    robot = Executor(SimDriver(seed=0, speed=SPEED))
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


def test_check_answers_what_execute_would_do_and_moves_nothing(arm):
    """Issue 38 item 1: ``Executor.check`` is ``execute``'s plan and envelope without sending: "" for a
    push it would send, the same ``rule: reason`` as ``execute``'s rejection otherwise."""
    good = _object_push(arm)
    before = arm.state().joints
    assert arm.check(good) == ""
    far = PushCommand(np.array([0.9, 0.44, 0.03]), np.array([0.0, 1.0, 0.0]))  # its end past the box
    fast = PushCommand(good.contact, good.direction, speed=0.5)
    for bad, rule in ((far, "workspace:"), (fast, "speed:")):
        why = arm.check(bad)
        assert why.startswith(rule), why
        report = arm.execute(bad)
        assert report.status is PushStatus.REJECTED and report.reason == why
    np.testing.assert_allclose(arm.state().joints, before, atol=1e-3)  # nothing moved


def test_passed_over_names_every_more_informative_push_and_why():
    scores = np.array([0.1, 0.9, 0.5, 0.7, 0.5])
    feasible = np.array([True, False, True, False, True])
    reasons = ["ok", "unreachable", "ok", "friction cone", "ok"]
    refusals = ["", "ik: waypoint 3 not reached", "", None, ""]
    passed = passed_over(2, scores, feasible, reasons, refusals, np.zeros(5, bool))
    assert [p["segment"] for p in passed] == [1, 3]  # most informative first; 4 ties with 2: not passed
    assert (
        passed[0]["why"] == "unreachable: ik: waypoint 3 not reached" and passed[1]["why"] == "friction cone"
    )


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
    size = arm.driver.camera.width * arm.driver.camera.height  # the study's camera (CameraConfig())
    assert cloud.points.shape[:2] == cloud.valid.shape == (1, size)
    pts = cloud.points[cloud.valid]
    assert pts.shape[0] > 1000
    assert np.median(pts[:, 2]) == pytest.approx(0.0, abs=0.01)  # most of what it sees is the table
    with pytest.raises(SafetyViolation):
        arm.observe([(3.0, 0.0, 0.5)])  # out of reach


def test_the_force_trace_is_on_the_joint_states_clock(arm):
    """Issue 20 item 8: ``PushReport.forces`` has one filtered force per joint reading (``times``),
    zero until the force is tared above the push start, so a plot of forces against ``times`` (the
    Rerun trace) is not early."""
    push = _object_push(arm, 3)
    tare_at = float(arm.kinematics.plan_push(push, arm.driver.joint_state()[0]).tare_at)
    report = arm.execute(push)
    assert report.status in (PushStatus.DONE, PushStatus.FORCE_STOP), report.reason
    assert report.forces.shape == report.times.shape == (report.trajectory.shape[0],)
    loaded = report.times[report.forces > 0]
    assert loaded.size and loaded.min() >= tare_at - 0.05  # nothing before the tare
    assert report.forces.max() == pytest.approx(report.peak_force, rel=0.2)


def test_move_to_needs_seven_finite_joint_angles(arm):
    with pytest.raises(ValueError, match="7 finite joint angles"):
        arm.move_to(np.zeros(6))
    with pytest.raises(ValueError, match="non-finite"):
        arm.move_to(np.array([0.0, np.nan, 0, 0, 0, 0, 0]))


def test_the_simulated_world_is_saved_and_restored_exactly(arm):
    """``SimDriver.world_state`` / ``restore_world``: a new driver of the seed, restored, is the
    world the first one left (objects moved by a push, the arm where it held)."""
    report = arm.execute(_object_push(arm, 3))
    assert report.status in (PushStatus.DONE, PushStatus.FORCE_STOP), report.reason
    saved = json.loads(json.dumps(arm.driver.world_state()))  # as the log keeps it
    positions, joints = arm.driver.object_positions(), arm.driver.joint_state()[0]
    fresh = SimDriver(seed=0, speed=SPEED)
    assert np.abs(fresh.object_positions() - positions).max() > 0.01  # the seed's start differs
    fresh.restore_world(saved)
    np.testing.assert_allclose(fresh.object_positions(), positions, atol=1e-5)  # read while it ran on
    again = SimDriver(seed=0, speed=SPEED)
    again.restore_world(saved)
    np.testing.assert_array_equal(again.object_positions(), fresh.object_positions())  # exactly
    np.testing.assert_allclose(fresh.joint_state()[0], joints, atol=1e-3)
    assert fresh.joint_state()[1] == pytest.approx(saved["mujoco"][0])  # the clock goes on
    with pytest.raises(ValueError, match="not of this scene"):
        SimDriver(seed=0, objects=3, speed=SPEED).restore_world(saved)


def _signal_during_first_push(cmd, marker: str, signum):
    """Runs ``cmd`` (a ``miil live`` command line), sends ``signum`` 1 s after the console printed
    ``marker`` (the first push is under way: the transfer alone takes seconds), and returns
    ``(returncode, stdout, stderr)``; the process is killed in any case before returning."""
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT,
                            env=dict(os.environ, JAX_PLATFORMS="cpu"))  # fmt: skip
    lines = []
    reader = threading.Thread(target=lambda: lines.extend(proc.stdout), daemon=True)
    reader.start()
    try:
        deadline = time.monotonic() + 300
        while not any(marker in line for line in lines):
            assert proc.poll() is None, proc.stderr.read()[-3000:]
            assert time.monotonic() < deadline
            time.sleep(0.1)
        time.sleep(1.0)
        proc.send_signal(signum)
        proc.wait(timeout=60)
        err = proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        reader.join(timeout=10)
        proc.stdout.close()
        proc.stderr.close()
    return proc.returncode, "".join(lines), err


def test_miil_live_ctrl_c_during_a_push_then_resume(tmp_path):
    """``miil live --robot sim`` as a user runs it: a SIGINT during the first push stops the arm and
    leaves a complete log; the same command again is refused (never overwrites a session);
    ``--resume`` continues and finishes with the curve, the PNGs and a Rerun recording."""
    out = tmp_path / "live"
    cmd = [sys.executable, "-m", "studies.cli", "live", "--robot", "sim", "--speed", "1",
           "--actions", "2", "--out", str(out), "--no-png"]  # fmt: skip
    returncode, out_text, err = _signal_during_first_push(cmd, "step 1/2: pushing segment", signal.SIGINT)
    assert returncode == 130, out_text[-2000:] + err[-3000:]
    assert "arm was stopped" in err
    records = _records(out)  # every line is complete JSON
    assert [r["kind"] for r in records] == ["begin", "push", "step"]  # the push that ran is logged
    assert records[2]["outcome"] == "interrupted" and not records[2]["learnt"]
    assert (out / "session.rrd").read_bytes()[:4] == b"RRF2"  # a Rerun recording
    again = _live(out, "--actions", "2")
    assert again.returncode == 2 and "holds a session" in again.stderr  # never overwrites a session
    resumed = _live(out, "--actions", "2", "--resume")
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert "step 2/2" in resumed.stdout
    records = _records(out)
    assert [r["kind"] for r in records] == ["begin", "push", "step", "observe", "push", "step"]
    assert [r["step"] for r in records if r["kind"] == "step"] == [1, 2]  # every push exactly once
    summary = json.loads((out / "summary.json").read_text())
    assert len(summary["error"]) == 3 and all(0 <= e <= 1 for e in summary["error"])
    assert (out / "curves.csv").exists()
    # A step's PNG is drawn when its push was observed (a refused side push, say, has none).
    assert (out / "steps" / "step_02.png").exists() == (records[-1]["outcome"] == "observed"), records[-1]


def test_miil_live_sigterm_during_a_push_stops_the_arm_and_exits_143(tmp_path):
    """Issue 38 item 3: SIGTERM (a service manager's stop, ``docker stop``) as Ctrl-C: a real
    ``miil live`` process sent SIGTERM during its first push stops the arm, logs the push
    ``interrupted`` and exits 143, the log complete JSON to its last line."""
    out = tmp_path / "live"
    cmd = [sys.executable, "-m", "studies.cli", "live", "--robot", "sim", "--speed", "1",
           "--actions", "1", "--out", str(out), "--no-png", "--no-rerun"]  # fmt: skip
    returncode, out_text, err = _signal_during_first_push(cmd, "step 1/1: pushing segment", signal.SIGTERM)
    assert returncode == 143, out_text[-2000:] + err[-3000:]
    assert "terminated (SIGTERM); the arm was stopped" in err and "Traceback" not in err, err[-3000:]
    records = _records(out)
    assert [r["kind"] for r in records] == ["begin", "push", "step"]
    assert records[2]["outcome"] == "interrupted" and not records[2]["learnt"]
    assert not (out / "summary.json").exists()  # the session did not end: --resume continues it


def test_safety_defaults_are_the_pa10s():
    limits = safety.default_limits()
    assert np.all(limits.joint_lower < 0) and np.all(limits.joint_upper > 0)
