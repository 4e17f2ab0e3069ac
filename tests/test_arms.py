"""Arm descriptions with any number of joints (issue 26 item 1): ``robots.description.load`` of the
PA-10, the UR5e and a path, with its errors; the UR5e against UR's published DH table; IK reach of
the arms over the table; every joint array sized from the description (the safety envelope,
``hw.arm_motion``, ``hw.executor.Executor``, ``SimDriver``); ``miil live --robot sim --arm ur5e``
(slow), and ``miil live --robot ros --arm ur5e`` against ``miil bridge --arm ur5e`` through FollowJointTrajectory with
the camera from /tf (issue 26's "done when"), as real subprocesses. The Franka Panda (issue 38 item
2) against Franka's published (modified) DH table and limits, and its session through ``miil bridge
--arm panda --profile franka_ros``."""

from __future__ import annotations

import json
import math
import os
import shutil
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from hw import safety
from robots import description
from robots.interface import Plan, PushCommand, PushStatus, RobotError

ROOT = Path(__file__).resolve().parent.parent
ENV = dict(os.environ, JAX_PLATFORMS="cpu")
UR5E_NAMES = ("shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint", "wrist_1_joint", "wrist_2_joint",
              "wrist_3_joint")  # fmt: skip
PANDA_NAMES = tuple(f"panda_joint{i}" for i in range(1, 8))  # franka_ros
# Franka's published DH table of the Panda, Craig's convention: a, d, alpha per joint, then the flange.
PANDA_DH = [(0.0, 0.333, 0.0), (0.0, 0.0, -math.pi / 2), (0.0, 0.316, math.pi / 2),
            (0.0825, 0.0, math.pi / 2), (-0.0825, 0.384, -math.pi / 2), (0.0, 0.0, math.pi / 2),
            (0.088, 0.0, math.pi / 2)]  # fmt: skip
PANDA_FLANGE = 0.107
PANDA_LOWER = [-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973]  # rad, Franka's specs
PANDA_UPPER = [2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973]
PANDA_SPEED = [2.175] * 4 + [2.61] * 3  # rad/s
PANDA_TORQUE = [87.0] * 4 + [12.0] * 3  # N m
# UR's published DH table of the UR5e: d, a, alpha per joint.
UR5E_DH = [(0.1625, 0.0, math.pi / 2), (0.0, -0.425, 0.0), (0.0, -0.3922, 0.0), (0.1333, 0.0, math.pi / 2),
           (0.0997, 0.0, -math.pi / 2), (0.0996, 0.0, 0.0)]  # fmt: skip


# -- loading -----------------------------------------------------------------------------------
def test_the_known_arms_load_by_name_with_their_numbers():
    pa10, ur5e = description.load("pa10"), description.load("UR5E")
    assert pa10 is description.PA10 and description.load(pa10) is pa10
    assert pa10.num_joints == 7 and pa10.joint_names == tuple(f"joint{i}" for i in range(1, 8))
    np.testing.assert_array_equal(pa10.speed_limits, description.SPEED_LIMITS)
    np.testing.assert_array_equal(pa10.rest_posture, description.REST_POSTURE)
    np.testing.assert_allclose(np.rad2deg(pa10.upper), [177, 94, 174, 137, 255, 165, 255])
    assert ur5e.name == "ur5e" and ur5e.num_joints == 6 and ur5e.joint_names == UR5E_NAMES
    np.testing.assert_allclose(ur5e.lower, -2 * np.pi)  # UR's published ranges: +-360 degrees
    np.testing.assert_allclose(ur5e.upper, 2 * np.pi)
    np.testing.assert_allclose(ur5e.speed_limits, np.pi)  # 180 degrees/s, every joint
    for arm in (pa10, ur5e):  # the NumPy reading of the MJCF is MuJoCo's
        index = description.arm_index(arm.model())
        np.testing.assert_allclose(index.lower, arm.lower, atol=1e-12)
        np.testing.assert_allclose(index.upper, arm.upper, atol=1e-12)
        np.testing.assert_array_equal(index.rest, arm.rest_posture)
        np.testing.assert_array_equal(index.speed_limits, arm.speed_limits)
        assert index.num_joints == arm.num_joints and not arm.lower.flags.writeable


def test_the_panda_has_frankas_published_limits_names_and_weight():
    import mujoco

    panda = description.load("Panda")
    assert panda.name == "panda" and panda.num_joints == 7 and panda.joint_names == PANDA_NAMES
    np.testing.assert_array_equal(panda.lower, PANDA_LOWER)
    np.testing.assert_array_equal(panda.upper, PANDA_UPPER)
    np.testing.assert_array_equal(panda.speed_limits, PANDA_SPEED)
    model = panda.model()
    index = description.arm_index(model)
    np.testing.assert_allclose(index.lower, panda.lower, atol=1e-12)
    np.testing.assert_array_equal(index.rest, panda.rest_posture)
    forces = [model.actuator_forcerange[i] for i in range(7)]
    assert [model.actuator(i).trnid[0] for i in range(7)] == [model.joint(n).id for n in PANDA_NAMES]
    np.testing.assert_array_equal([f[1] for f in forces], PANDA_TORQUE)
    np.testing.assert_array_equal([f[0] for f in forces], [-t for t in PANDA_TORQUE])
    arm_mass = model.body_subtreemass[model.body("base").id] - model.body_subtreemass[model.body("tool").id]
    assert arm_mass == pytest.approx(18.0, abs=1e-9)  # Franka's specifications: approx. 18 kg
    # Gaz et al. 2019's identified link masses, link 1 to 7
    masses = [model.body_mass[model.body(f"panda_link{i}").id] for i in range(1, 8)]
    np.testing.assert_array_equal(
        masses, [4.970684, 0.646926, 3.228604, 3.587895, 1.225946, 1.666555, 0.735522]
    )
    assert all(model.jnt_limited[model.joint(n).id] for n in PANDA_NAMES)
    assert model.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_LIMIT == 0
    limits = safety.default_limits(arm="panda")  # shrunk by a degree at each end, never widened
    np.testing.assert_allclose(limits.joint_upper, np.array(PANDA_UPPER) - safety.JOINT_MARGIN)
    np.testing.assert_allclose(limits.joint_lower, np.array(PANDA_LOWER) + safety.JOINT_MARGIN)
    assert np.all(panda.rest_posture > limits.joint_lower) and np.all(panda.rest_posture < limits.joint_upper)


def _mdh(q):
    """Franka's forward kinematics, written out from the published (Craig) table, to the flange."""

    def rx(a):
        c, s = math.cos(a), math.sin(a)
        return np.array([[1, 0, 0, 0], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1]])

    def rz(a):
        c, s = math.cos(a), math.sin(a)
        return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])

    def tx(x, z):
        m = np.eye(4)
        m[0, 3], m[2, 3] = x, z
        return m

    t = np.eye(4)
    for qi, (a, d, alpha) in zip(q, PANDA_DH, strict=True):
        t = t @ rx(alpha) @ tx(a, 0.0) @ rz(qi) @ tx(0.0, d)
    return t @ tx(0.0, PANDA_FLANGE)


def test_the_panda_model_is_frankas_dh_table():
    import jax.numpy as jnp

    from robots import kinematics

    panda = description.load("panda")
    chain = description.arm_chain(panda.model())
    rng = np.random.default_rng(0)
    for q in [np.zeros(7), *rng.uniform(panda.lower, panda.upper, (20, 7))]:
        fk = kinematics.forward_kinematics(chain, jnp.asarray(q, jnp.float32))
        t = _mdh(q)
        np.testing.assert_allclose(np.asarray(fk["flange"]), t[:3, 3], atol=2e-6)
        np.testing.assert_allclose(np.asarray(fk["tool_rot"]), t[:3, :3], atol=2e-6)
    # At zero: straight up, 0.333 + 0.316 + 0.384 - 0.107 (the flange turned down), 0.088 forward.
    np.testing.assert_allclose(
        _mdh(np.zeros(7))[:3, 3], [0.088, 0.0, 0.333 + 0.316 + 0.384 - 0.107], atol=1e-12
    )


def test_the_ur5e_weighs_what_ur_publishes_and_its_actuators_come_first():
    model = description.load("ur5e").model()
    arm_mass = model.body_subtreemass[model.body("base").id] - model.body_subtreemass[model.body("tool").id]
    assert arm_mass == pytest.approx(20.6, abs=1e-9)  # UR5e technical specifications: 20.6 kg
    assert model.nu == 6 and [model.actuator(i).trnid[0] for i in range(6)] == [
        model.joint(n).id for n in UR5E_NAMES
    ]


def test_an_arm_loads_from_a_path(tmp_path):
    path = tmp_path / "my_arm.xml"
    shutil.copy(description.KNOWN["ur5e"], path)
    arm = description.load(str(path))
    assert arm.name == "my_arm" and arm.asset == str(path) and arm.joint_names == UR5E_NAMES
    assert description.load(path) is arm  # cached by path; a PathLike works too


def _broken(tmp_path, old, new, count=1):
    text = Path(description.KNOWN["ur5e"]).read_text()
    assert text.count(old) >= count, old
    path = tmp_path / "broken.xml"
    path.write_text(text.replace(old, new, count))
    return str(path)


@pytest.mark.parametrize(
    "edit, words",
    [
        (('<body name="tool"', '<body name="hand"'), "no <body name='tool'>"),
        (('name="arm_rest_posture"', 'name="rest"'), "arm_rest_posture"),
        (('data="2.9176 -1.3499', 'data="-1.3499'), "5 values for 6 joints"),
        ((' range="-360 360"/>', "/>"), "explicit range"),
        (('data="2.9176 ', 'data="9.0 '), "outside the joint ranges"),
        (('<site name="rod_tip"', '<site name="tip"'), "no site(s) ['rod_tip']"),
        (('<joint name="elbow_joint" axis="0 0 1"', '<joint name="elbow_joint" type="slide" axis="0 0 1"'),
         "not a hinge"),
    ],
)
def test_a_file_that_breaks_the_conventions_says_what_is_wrong(tmp_path, edit, words):
    with pytest.raises(ValueError, match="conventions") as e:
        description.load(_broken(tmp_path, *edit))
    assert words in str(e.value)


def test_bad_names_and_files_are_clear_errors(tmp_path):
    with pytest.raises(ValueError, match=r"unknown arm 'kuka'; known: pa10, ur5e, panda"):
        description.load("kuka")
    with pytest.raises(ValueError, match=r"does not exist; known arms: pa10, ur5e, panda"):
        description.load(str(tmp_path / "none.xml"))
    (tmp_path / "bad.xml").write_text("<mujoco><worldbody>")
    with pytest.raises(ValueError, match="not valid XML"):
        description.load(str(tmp_path / "bad.xml"))
    (tmp_path / "arm.urdf").write_text('<robot name="r"><link name="base"/></robot>')
    with pytest.raises(ValueError, match="a URDF"):
        description.load(str(tmp_path / "arm.urdf"))
    with pytest.raises(ValueError, match="an arm is a name"):
        description.load(7)


# -- kinematics --------------------------------------------------------------------------------
def _dh(q):
    """UR's DH forward kinematics, written out from the published table (independent of the MJCF)."""
    t = np.eye(4)
    for qi, (d, a, alpha) in zip(q, UR5E_DH, strict=True):
        c, s, ca, sa = math.cos(qi), math.sin(qi), math.cos(alpha), math.sin(alpha)
        row = [[c, -s * ca, s * sa, a * c], [s, c * ca, -c * sa, a * s], [0, sa, ca, d], [0, 0, 0, 1]]
        t = t @ np.array(row)
    return t


def test_the_ur5e_model_is_urs_dh_table():
    import jax.numpy as jnp

    from robots import kinematics

    chain = description.arm_chain(description.load("ur5e").model())
    rng = np.random.default_rng(0)
    for q in [np.zeros(6), *rng.uniform(-np.pi, np.pi, (20, 6))]:
        fk = kinematics.forward_kinematics(chain, jnp.asarray(q, jnp.float32))
        t = _dh(q)
        np.testing.assert_allclose(np.asarray(fk["flange"]), t[:3, 3], atol=2e-6)
        np.testing.assert_allclose(np.asarray(fk["tool_rot"]), t[:3, :3], atol=2e-6)
    # At zero: along -x by a2 + a3, out along -y by d4 + d6, down from d1 by d5.
    np.testing.assert_allclose(_dh(np.zeros(6))[:3, 3], [-0.425 - 0.3922, -0.1333 - 0.0996, 0.1625 - 0.0997])


@pytest.mark.parametrize("name", ["pa10", "ur5e", "panda"])
def test_the_chain_is_mujocos_kinematics(name):
    import jax.numpy as jnp
    import mujoco

    from robots import kinematics

    arm = description.load(name)
    model = arm.model()
    data = mujoco.MjData(model)
    chain, index = description.arm_chain(model), description.arm_index(model)
    assert chain.num_joints == arm.num_joints and chain.offsets.shape == (arm.num_joints + 1, 3)
    rng = np.random.default_rng(1)
    for q in rng.uniform(arm.lower / 2, arm.upper / 2, (10, arm.num_joints)):
        data.qpos[index.qpos] = q
        mujoco.mj_kinematics(model, data)
        fk = kinematics.forward_kinematics(chain, jnp.asarray(q, jnp.float32))
        for key, site in (("flange", index.flange), ("rod_tip", index.rod_tip), ("camera", index.camera)):
            np.testing.assert_allclose(np.asarray(fk[key]), data.site_xpos[site], atol=5e-6)


@pytest.mark.parametrize("name", ["pa10", "ur5e", "panda"])
def test_ik_s_jacobian_is_the_derivative_of_the_chain(name):
    """`site_jacobian` (IK's Jacobian from one pass) against `jax.jacfwd` of `forward_kinematics`,
    for every site, at random joints inside the limits."""
    import jax
    import jax.numpy as jnp

    from robots import kinematics

    arm = description.load(name)
    chain = description.arm_chain(arm.model())
    rng = np.random.default_rng(2)
    for q in rng.uniform(arm.lower, arm.upper, (5, arm.num_joints)):
        q = jnp.asarray(q, jnp.float32)
        for site in ("rod_tip", "flange", "camera"):
            pos, axis, jac_pos, jac_axis = kinematics.site_jacobian(chain, q, site)
            fk = kinematics.forward_kinematics(chain, q)
            want = jax.jacfwd(lambda q: kinematics.forward_kinematics(chain, q))(q)  # noqa: B023
            np.testing.assert_allclose(np.asarray(pos), np.asarray(fk[site]), atol=1e-6)
            np.testing.assert_allclose(np.asarray(axis), np.asarray(fk["tool_axis"]), atol=1e-6)
            np.testing.assert_allclose(np.asarray(jac_pos), np.asarray(want[site]), atol=2e-5)
            np.testing.assert_allclose(np.asarray(jac_axis), np.asarray(want["tool_axis"]), atol=2e-5)



# The table in front of both arms where pushes happen: the objects' slots and the approach above
# them (x 0.4-0.75 m, |y| <= 0.35 m, rod tip 0.012-0.2 m up). Neither arm reaches every corner of
# the envelope's workspace box (0.3-0.95 m, |y| <= 0.45 m; docs/hw.md, "Arms").
# The Panda (its shoulder 0.333 m up, 855 mm reach) reaches x 0.4-0.65 m there (docs/hw.md, "Arms").
REACH_X, REACH_Y, REACH_Z = np.linspace(0.4, 0.75, 8), np.linspace(-0.35, 0.35, 8), (0.012, 0.1, 0.2)
REACH_X_OF = {"pa10": REACH_X, "ur5e": REACH_X, "panda": np.linspace(0.4, 0.65, 6)}


@pytest.mark.parametrize("name", ["pa10", "ur5e", "panda"])
def test_ik_reaches_the_table_with_the_rod_vertical(name):
    import jax
    import jax.numpy as jnp

    from robots import kinematics

    model = description.load(name).model()
    chain, index = description.arm_chain(model), description.arm_index(model)
    down = jnp.array([0.0, 0.0, -1.0], jnp.float32)
    rest = jnp.asarray(index.rest, jnp.float32)
    fk = kinematics.forward_kinematics(chain, rest)  # the rest posture: the rod down, over the table
    assert float(fk["tool_axis"][2]) < -0.999 and 0.45 < float(fk["rod_tip"][0]) < 0.75
    solve = jax.jit(jax.vmap(lambda t: kinematics.solve_ik(chain, rest, t, down, index)))
    targets = np.array([(x, y, z) for x in REACH_X_OF[name] for y in REACH_Y for z in REACH_Z], np.float32)
    result = solve(jnp.asarray(targets))
    assert bool(np.all(result.reached)), targets[~np.asarray(result.reached)]
    tips = jax.vmap(lambda q: kinematics.forward_kinematics(chain, q)["rod_tip"])(result.q)
    assert float(np.max(np.linalg.norm(np.asarray(tips) - targets, axis=1))) < 1e-3  # the PA-10 tests' mm
    assert float(np.max(result.axis_error)) < 1e-2
    q = np.asarray(result.q)
    assert np.all(q >= index.lower) and np.all(q <= index.upper)
    far = solve(jnp.asarray([[1.3, 0.0, 0.05], [0.0, 0.0, 1.8]], jnp.float32))
    assert not np.any(far.reached)  # out of reach: too far out, too high


# -- sizes everywhere --------------------------------------------------------------------------
@pytest.fixture(scope="module")
def ur5e_kinematics():
    pytest.importorskip("mujoco")
    from hw.arm_motion import Kinematics

    return Kinematics(arm="ur5e")


def test_a_six_joint_plan_passes_the_ur5es_envelope_and_not_the_pa10s(ur5e_kinematics):
    kin = ur5e_kinematics
    limits = safety.default_limits(arm="ur5e")
    assert limits.num_joints == 6
    np.testing.assert_allclose(limits.joint_upper, 2 * np.pi - safety.JOINT_MARGIN)
    np.testing.assert_allclose(limits.joint_speed, np.pi)
    push = PushCommand(np.array([0.6, 0.1, 0.03]), np.array([0.0, 1.0, 0.0]))
    plan = kin.plan_push(push, kin.rest)
    assert plan.joints.shape[1] == 6 and plan.reached
    assert safety.check(push, plan, limits, start=kin.rest).ok
    verdict = safety.check(push, plan, safety.default_limits())  # the PA-10's envelope: 7 joints
    assert verdict.rule == "shape" and "(T, 7)" in verdict.reason
    seven = Plan(np.zeros((3, 7)), np.arange(3.0), np.tile([0.6, 0.0, 0.2], (3, 1)), True)
    assert safety.check_motion(seven, limits).rule == "shape"
    assert safety.check_motion(plan, limits, start=np.zeros(7)).rule == "shape"
    # Every rule on the sixth joint: over its range, then too fast.
    bad = Plan(plan.joints.copy(), plan.times, plan.tips, True, plan.pushing)
    bad.joints[5, 5] = 2 * np.pi
    assert safety.check_motion(bad, limits).reason.startswith("waypoint 5 joint6 = 6.2832 rad > joint_upper")
    fast = safety.override(limits, joint_speed=np.full(6, 0.05))
    assert safety.check_motion(plan, fast).rule == "joint_speed"


def test_limits_must_agree_on_the_number_of_joints():
    with pytest.raises(ValueError, match="joint_upper: shape"):
        safety.Limits(joint_lower=-np.ones(6), joint_upper=np.ones(7), joint_speed=np.ones(6))
    with pytest.raises(ValueError, match="joint_speed: shape"):
        safety.Limits(joint_lower=-np.ones(6), joint_upper=np.ones(6))  # the default speeds are the PA-10's 7
    table = {"joint_speed": [1.0] * 6}
    assert safety.limits_from_toml(table, base=safety.default_limits(arm="ur5e")).num_joints == 6
    with pytest.raises(ValueError, match=r"\[safety\].*joint_speed"):
        safety.limits_from_toml(table)  # the PA-10's envelope: 7 speeds
    with pytest.raises(ValueError, match="not both"):
        safety.default_limits(description.ASSET, arm="pa10")


class _SixJoints:
    """A controller that answers with six joints (a UR driver), for the mismatch check only."""

    connected = True

    def connect(self):
        pass

    def close(self):
        self.closed = True

    def now(self):
        return 1.0

    def joint_state(self):
        return np.zeros(6), 1.0


def test_an_arm_whose_driver_has_another_number_of_joints_does_not_connect(ur5e_kinematics):
    from hw.executor import Executor

    driver = _SixJoints()
    with pytest.raises(RobotError, match=r"shape \(6,\), but the arm 'pa10' has 7 joints"):
        Executor(driver).connect()
    assert driver.closed
    with pytest.raises(ValueError, match="has 6 joints, but the kinematics have 6 and the safety limits 7"):
        Executor(driver, kinematics=ur5e_kinematics, limits=safety.default_limits())


@pytest.fixture(scope="module")
def ur5e_arm(ur5e_kinematics):
    from hw.executor import Executor
    from sims.physics.driver import SimDriver

    driver = SimDriver(0, speed=8.0, arm="ur5e")
    with Executor(driver, kinematics=ur5e_kinematics) as arm:
        yield arm


def test_the_simulated_ur5e_pushes_an_object(ur5e_arm):
    arm, driver = ur5e_arm, ur5e_arm.driver
    assert arm.description.name == "ur5e" and driver.joint_names == UR5E_NAMES and arm.limits.num_joints == 6
    assert arm.state().joints.shape == (6,)
    lower, upper = driver.object_boxes()[3]
    before = driver.object_positions()
    contact = np.array([(lower[0] + upper[0]) / 2, lower[1], 0.03])
    report = arm.execute(PushCommand(contact, np.array([0, 1.0, 0])))
    assert report.status is PushStatus.DONE, report.reason
    assert report.trajectory.shape[1] == 6 and report.trajectory.shape[0] == report.times.shape[0] > 10
    moved = driver.object_positions() - before
    assert moved[3, 1] > 0.01 and np.all(np.abs(moved[:3]) < 0.005)  # that object, along +y
    with pytest.raises(ValueError, match="move_to needs 6 finite joint angles"):
        arm.move_to(np.zeros(7))
    assert "(T, 6)" in driver.check_trajectory(np.zeros((2, 7)), np.array([0.0, 1.0]))
    fast = np.stack([driver.joint_state()[0]] * 2)
    fast[1, 4] += 1.0
    assert driver.check_trajectory(fast, np.array([1.0, 1.1])).startswith("wrist_2_joint at 10.000 rad/s")
    cloud = arm.observe(np.array([[0.3, 0.0, 0.6]]))  # the wrist camera through the UR5e's kinematics
    table = cloud.points[0][cloud.valid[0]]
    assert len(table) > 500 and abs(float(np.median(table[:, 2]))) < 0.01


def test_the_scene_of_another_arm_and_the_pa10s_default():
    from sims.physics import scene

    model, info = scene.make_scene(2, "ur5e")
    assert info.arm.num_joints == 6 and list(info.arm.qpos) == list(range(6))
    first = int(np.flatnonzero(model.jnt_qposadr == info.object_qpos[0])[0])
    assert model.joint(first).name == "object1_free"
    assert scene.scene_xml(2) == scene.scene_xml(2, "pa10")
    assert 'model="pa10"' in scene.scene_xml(2) and 'model="ur5e"' in scene.scene_xml(2, "ur5e")


# -- the commands ------------------------------------------------------------------------------
@pytest.mark.slow  # the UR5e's session over ROS below runs the same arm through the same Arm in CI
def test_miil_live_drives_the_simulated_ur5e(tmp_path):
    out = tmp_path / "live"
    # The default 30 segments, as tests/test_live.py: with few segments the first look may offer no
    # feasible push at all, and the session ends without a step.
    cmd = [sys.executable, "-m", "studies.cli", "live", "--robot", "sim", "--arm", "ur5e", "--actions", "1",
           "--speed", "8", "--out", str(out), "--no-rerun", "--no-png"]  # fmt: skip
    run = subprocess.run(cmd, capture_output=True, text=True, timeout=900, env=ENV, cwd=ROOT)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    records = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    begin = records[0]
    assert begin["setting"]["arm"] == "ur5e" and begin["arm"]["joint_names"] == list(UR5E_NAMES)
    assert [r["kind"] for r in records] == ["begin", "push", "step"], run.stdout + run.stderr[-3000:]
    assert records[2]["step"] == 1 and records[2]["report"]["status"] == "done"
    assert "step 1/1: pushed" in run.stdout


def test_miil_live_names_the_known_arms_for_a_bad_one(tmp_path):
    cmd = [sys.executable, "-m", "studies.cli", "live", "--robot", "sim", "--arm", "kuka",
           "--out", str(tmp_path)]  # fmt: skip
    run = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=ENV, cwd=ROOT)
    assert run.returncode != 0 and "unknown arm 'kuka'; known: pa10, ur5e, panda" in run.stderr
    assert not any(tmp_path.iterdir())  # nothing started


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _bridge(args: list[str]):
    """``miil bridge ARGS`` as a subprocess on 127.0.0.1: ``(process, port)`` once it serves."""
    port = _free_port()
    cmd = [sys.executable, "-m", "studies.cli", "bridge", "--host", "127.0.0.1", "--port", str(port), *args]
    proc = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT, env=ENV
    )
    line = ""
    deadline = time.monotonic() + 120
    while "serving" not in line and time.monotonic() < deadline and proc.poll() is None:
        line = proc.stdout.readline()
    return proc, port, line


def _stop(proc) -> None:
    proc.terminate()
    try:
        proc.wait(timeout=30)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(timeout=30)
    proc.stdout.close()


# Each arm's ROS session (below): the arm, its driver profile, its base frame, the profile's action.
SESSIONS = {
    "ur5e": ("ur_robot_driver", "base", "/scaled_pos_joint_traj_controller/follow_joint_trajectory",
             UR5E_NAMES),
    "panda": ("franka_ros", "panda_link0", "/position_joint_trajectory_controller/follow_joint_trajectory",
              PANDA_NAMES),
}  # fmt: skip


# The Panda's session is as long as the UR5e's (80 s on the 2-core CI machine): slow, beside it.
@pytest.mark.parametrize("name", ["ur5e", pytest.param("panda", marks=pytest.mark.slow)])
def test_miil_live_drives_an_arm_over_ros_through_the_action_with_the_camera_from_tf(tmp_path, name):
    """Issue 26's "done when" (the UR5e) and issue 38's (the Panda): ``miil live --robot ros --arm
    ARM`` against ``miil bridge --arm ARM``, both ``--profile`` of the arm's driver (ur_robot_driver:
    UR's joint names, the scaled controller's FollowJointTrajectory action; franka_ros: Franka's
    names, the position trajectory controller's action; the camera pose from /tf and no configured
    fallback: a session without /tf could not see). The served /tf chain is the arm's kinematics;
    the push's goal ends SUCCEEDED on the action's result topic, where the live client's goal is
    the only one; the session's pushes are the study's (side pushes, every candidate checked by the
    arm)."""
    roslibpy = pytest.importorskip("roslibpy")
    import jax.numpy as jnp

    from hw.ros.tf import TfBuffer, transform_to_matrix
    from robots import kinematics

    profile, base, action, names = SESSIONS[name]
    ur = ["--arm", name, "--profile", profile]
    proc, port, line = _bridge([*ur, "--speed", "4", "--duration", "900"])
    reader = None
    try:
        assert "serving SimDriver" in line, line
        reader = threading.Thread(target=proc.stdout.read, daemon=True)  # a full pipe would block the bridge
        reader.start()
        ros = roslibpy.Ros(host="127.0.0.1", port=port)
        ros.run(timeout=10)
        joints, tf, results = [], TfBuffer(), []
        seen = threading.Event()

        def on_tf(msg, static):
            for t in msg["transforms"]:
                stamp = t["header"]["stamp"]["secs"] + 1e-9 * t["header"]["stamp"]["nsecs"]
                tf.add(t["header"]["frame_id"], t["child_frame_id"], transform_to_matrix(t["transform"]),
                       stamp, static)  # fmt: skip

        def on_joints(m):
            stamp = m["header"]["stamp"]["secs"] + 1e-9 * m["header"]["stamp"]["nsecs"]
            joints.append((list(m["name"]), np.array(m["position"]), stamp))
            seen.set()

        topics = [
            roslibpy.Topic(ros, "/joint_states", "sensor_msgs/JointState"),
            roslibpy.Topic(ros, "/tf", "tf2_msgs/TFMessage"),
            roslibpy.Topic(ros, "/tf_static", "tf2_msgs/TFMessage"),
            roslibpy.Topic(ros, f"{action}/result", "control_msgs/FollowJointTrajectoryActionResult"),
        ]
        topics[0].subscribe(on_joints)
        topics[1].subscribe(lambda m: on_tf(m, False))
        topics[2].subscribe(lambda m: on_tf(m, True))
        topics[3].subscribe(results.append)
        assert seen.wait(20)
        time.sleep(1.0)  # a few /tf samples
        served_names, q, stamp = joints[-1]
        assert served_names == list(names) and len(q) == len(names)
        chain = description.arm_chain(description.load(name).model())
        served = tf.lookup(base, "camera_depth_optical_frame", stamp, 0.5)
        want = kinematics.camera_pose(chain, jnp.asarray(q, jnp.float32))
        np.testing.assert_allclose(served, np.asarray(want), atol=2e-5)

        out = tmp_path / "live"
        url = f"ws://127.0.0.1:{port}"
        cmd = [sys.executable, "-m", "studies.cli", "live", "--robot", "ros", *ur, "--url", url,
               "--actions", "1", "--out", str(out), "--no-rerun", "--no-png"]  # fmt: skip
        run = subprocess.run(cmd, capture_output=True, text=True, timeout=900, env=ENV, cwd=ROOT)
        assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
        records = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
        assert records[0]["setting"]["arm"] == name and records[0]["arm"]["joint_names"] == list(names)
        assert records[0]["episode_config"]["aim"]["headings"] == 9  # the study's side aim
        assert [r["kind"] for r in records] == ["begin", "push", "step"], run.stdout + run.stderr[-3000:]
        assert records[2]["report"]["status"] in ("done", "force_stop"), records[2]["report"]
        assert records[0]["points"] > 100 and records[2]["points"] > 100  # the clouds, placed by /tf
        assert results and all(r["status"]["status"] == 3 for r in results), results  # SUCCEEDED
        for t in topics:
            t.unsubscribe()
        ros.close()
    finally:
        _stop(proc)
        if reader is not None:
            reader.join(timeout=10)
