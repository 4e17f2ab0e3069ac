"""One validation of an arm description (issue 34, cases 1, 2, 10, 14 and 5's files): every number of
an arm's MJCF finite, each joint's range two numbers inside ``MAX_TURNS`` turns, speed limits and
efforts inside their physical bounds, the file compiled by MuJoCo; each refusal one ``ValueError``
naming the file, the joint (or element) and the attribute. The safety envelope holds its joint limits
to the same bounds (``hw.safety.Limits``, ``joint_ranges``), and ``miil bridge`` and ``miil live``
refuse such a file in one line before anything moves (real subprocesses)."""

from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from hw import safety
from robots import description

ROOT = Path(__file__).resolve().parent.parent
ENV = dict(os.environ, JAX_PLATFORMS="cpu")
PA10 = Path(description.KNOWN["pa10"]).read_text()


def _arm_file(tmp_path, old, new, name="arm.xml"):
    assert old in PA10, old
    path = tmp_path / name
    path.write_text(PA10.replace(old, new, 1))
    return str(path)


JOINT2 = '<joint name="joint2" axis="0 1 0" range="-94 94"/>'


@pytest.mark.parametrize(
    "old, new, words",
    [
        # case 1: NaN ranges (lower >= upper is false for NaN), in any spelling
        (JOINT2, JOINT2.replace("-94 94", "nan nan"), ["joint2", "range", "not finite"]),
        (JOINT2, JOINT2.replace("-94 94", "-nan 94"), ["joint2", "range", "not finite"]),
        (JOINT2, JOINT2.replace("-94 94", "NaN 94"), ["joint2", "range", "not finite"]),
        # case 2: no limits at all, a speed limit that is no limit, radians that are degrees
        (JOINT2, JOINT2.replace("-94 94", "-inf inf"), ["joint2", "range", "not finite"]),
        (JOINT2, JOINT2.replace("-94 94", "-1e400 94"), ["joint2", "range", "not finite"]),
        ('data="1.0 1.0 2.0', 'data="1.0 1e308 2.0', ["joint 'joint2'", "arm_speed_limits", "MAX_JOINT"]),
        ('data="1.0 1.0 2.0', 'data="1.0 31 2.0', ["joint 'joint2'", "arm_speed_limits", "MAX_JOINT"]),
        ('<compiler angle="degree"', '<compiler angle="radian"', ["joint1", "range", "2 turns", "degrees?"]),
        (JOINT2, JOINT2.replace("-94 94", "-94 800"), ["joint2", "range", "2 turns"]),
        ('<position kp="900"', '<position kp="nan"', ["<position>", "kp='nan'", "not finite"]),
        ('<body name="link2" pos="0 0 0.315"', '<body name="link2" pos="0 nan 0.315"',
         ["<body name='link2'>", "pos='0 nan 0.315'", "not finite"]),
        ('forcerange="-300 300"', 'forcerange="-1e9 1e9"', ["<position>", "forcerange", "MAX_JOINT_EFFORT"]),
        ('<position name="act5" joint="joint5" class="pa10" kp="500"',
         '<position name="act5" joint="joint5" class="pa10" kp="inf"', ["<position name='act5'>", "kp='inf"]),
        # case 10: a range of 1 or 3 numbers names the file and the joint
        (JOINT2, JOINT2.replace("-94 94", "94"), ["joint 'joint2' range='94'", "1 number(s), expected 2"]),
        (JOINT2, JOINT2.replace("-94 94", "-94 0 94"), ["joint 'joint2' range='-94 0 94'", "3 number(s)"]),
        # case 5: files that parse but MuJoCo rejects are refused by the description too, in one line
        (JOINT2, JOINT2.replace('axis="0 1 0"', 'axis="0 0 0"'), ["joint 'joint2' axis='0 0 0'"]),
        ('<joint name="joint3"', '<joint name="joint2"', ["joint names repeat"]),
        ("<asset>", '<include file="missing_part.xml"/><asset>', ["missing_part.xml", "does not exist"]),
        ('<geom name="base_geom" type="box"', '<geom name="base_geom" type="nonsense"', ["MuJoCo refuses"]),
    ],
)
def test_an_arm_file_no_arm_could_have_is_refused_naming_file_joint_and_attribute(tmp_path, old, new, words):
    path = _arm_file(tmp_path, old, new)
    with pytest.raises(ValueError) as e:
        description.load(path)
    message = str(e.value)
    assert message.startswith(f"arm description {path}"), message
    assert "\n" not in message, message
    for w in words:
        assert w in message, (w, message)


def test_the_limits_are_documented_numbers_the_known_arms_keep():
    assert description.MAX_ANGLE == pytest.approx(2 * math.pi * description.MAX_TURNS)
    for name in description.KNOWN:
        arm = description.load(name)
        assert np.all(np.abs(arm.lower) <= description.MAX_ANGLE)
        assert np.all(np.abs(arm.upper) <= description.MAX_ANGLE)
        assert np.all(arm.speed_limits <= description.MAX_JOINT_SPEED)


def test_an_arm_built_by_hand_is_held_to_the_same_rules():
    pa10 = description.PA10
    fields = dict(name="x", asset="by-hand", joint_names=pa10.joint_names, lower=pa10.lower, upper=pa10.upper,
                  speed_limits=pa10.speed_limits, rest_posture=pa10.rest_posture)  # fmt: skip
    assert description.Arm(**fields).num_joints == 7
    upper = pa10.upper.copy()
    upper[1] = np.nan
    with pytest.raises(ValueError, match=r"by-hand: joint 'joint2' range: not finite"):
        description.Arm(**{**fields, "upper": upper})
    speed = pa10.speed_limits.copy()
    speed[6] = 1e308
    with pytest.raises(ValueError, match=r"joint 'joint7': 1e\+308 rad/s is not in \(0, MAX_JOINT_SPEED"):
        description.Arm(**{**fields, "speed_limits": speed})
    with pytest.raises(ValueError, match="joint names repeat"):
        description.Arm(**{**fields, "joint_names": ("a",) * 7})


def test_an_arm_path_naming_a_folder_says_so(tmp_path):
    """Case 14: ``--arm`` naming a directory is not "does not exist"."""
    folder = tmp_path / "arms"
    folder.mkdir()
    with pytest.raises(ValueError, match=r"is a folder, not an MJCF file"):
        description.load(str(folder))
    with pytest.raises(ValueError, match=r"is a folder, not an MJCF file"):
        description.load(str(folder) + os.sep)


def test_the_safety_envelope_holds_its_joint_limits_to_the_arms_bounds(tmp_path):
    """No ``[safety]`` table and no MJCF switches a joint check off."""
    limits = safety.default_limits()
    with pytest.raises(ValueError, match=r"Limits.joint_speed: joint 1: 1e\+308 rad/s"):
        safety.override(limits, joint_speed=[1, 1e308, 2, 2, 2, 6.28, 6.28])
    with pytest.raises(ValueError, match=r"\[safety\]: Limits.joint_lower/joint_upper: joint \[1\] reaches"):
        safety.limits_from_toml({"joint_upper": [3, 100, 3, 2, 4, 2, 4]})
    with pytest.raises(ValueError, match=r"Limits.joint_speed"):
        safety.Limits(joint_speed=np.full(7, np.inf))
    path = _arm_file(tmp_path, JOINT2, JOINT2.replace("-94 94", "nan nan"), "ranges.xml")
    with pytest.raises(ValueError, match=r"ranges.xml: joint 'joint2' range: not finite"):
        safety.joint_ranges(path)
    path = _arm_file(tmp_path, JOINT2, JOINT2.replace("-94 94", "94"), "short.xml")
    with pytest.raises(ValueError, match=r"short.xml: joint 'joint2' range='94': 1 number"):
        safety.default_limits(path)


def _miil(*args, timeout=300):
    cmd = [sys.executable, "-m", "studies.cli", *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=ENV, cwd=ROOT)


def test_miil_bridge_refuses_an_arm_file_without_limits_in_one_line(tmp_path):
    """Case 1 end to end: the bridge never serves an arm whose joint2 has no limits."""
    path = _arm_file(tmp_path, JOINT2, JOINT2.replace("-94 94", "nan nan"))
    run = _miil("bridge", "--host", "127.0.0.1", "--port", "0", "--arm", path, "--duration", "1")
    assert run.returncode == 2, run.stderr
    assert "serving" not in run.stdout
    lines = run.stderr.strip().splitlines()
    assert "Traceback" not in run.stderr, run.stderr
    assert "joint2" in lines[-1] and "range='nan nan' is not finite" in lines[-1], run.stderr


@pytest.mark.parametrize(
    "old, new, words",
    [
        (JOINT2, JOINT2.replace('axis="0 1 0"', 'axis="0 0 0"'), "axis='0 0 0'"),
        ('<joint name="joint3"', '<joint name="joint2"', "joint names repeat"),
        ("<asset>", '<include file="missing_part.xml"/><asset>', "missing_part.xml"),
    ],
)
def test_miil_bridge_reports_a_file_mujoco_rejects_in_one_line(tmp_path, old, new, words):
    """Case 5: arm files that parse but MuJoCo rejects."""
    run = _miil("bridge", "--port", "0", "--arm", _arm_file(tmp_path, old, new), "--duration", "1")
    assert run.returncode == 2 and "Traceback" not in run.stderr, run.stderr
    assert words in run.stderr.strip().splitlines()[-1], run.stderr


def test_miil_live_refuses_a_folder_as_the_arm(tmp_path):
    run = _miil("live", "--robot", "sim", "--arm", str(tmp_path), "--out", str(tmp_path / "out"))
    assert run.returncode == 2 and "Traceback" not in run.stderr, run.stderr
    assert "is a folder, not an MJCF file" in run.stderr.strip().splitlines()[-1]
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(
    "old, new, words",
    [
        (JOINT2, JOINT2.replace("/>", ' limited="false"/>'), ["joint 'joint2'", "limited='false'", "hard"]),
        ('<joint damping="8"', '<joint limited="false" damping="8"', ["joint 'joint1'", "limited='false'"]),
        (
            'integrator="implicitfast"/>',
            'integrator="implicitfast"><flag limit="disable"/></option>',
            ['<flag limit="disable"/>', "every joint limit off"],
        ),
        (
            'forcerange="-300 300"',
            'forcerange="-300 300" forcelimited="false"',
            ["<actuator name='act1'>", "joint 'joint1'", "no torque limit"],
        ),
        (' forcerange="-300 300"', "", ["<actuator name='act1'>", "no torque limit"]),
    ],
)
def test_an_arm_file_cannot_switch_a_limit_off_in_mujoco(tmp_path, old, new, words):
    """The audit of issue 34: a range or forcerange MuJoCo does not apply (``limited="false"`` on a
    joint or its default class, ``<flag limit="disable"/>``, ``forcelimited="false"``, no forcerange)
    is a limit switched off, refused in one line like the numbers above."""
    pytest.importorskip("mujoco")
    path = _arm_file(tmp_path, old, new)
    with pytest.raises(ValueError) as e:
        description.load(path)
    message = str(e.value)
    assert message.startswith(f"arm description {path}"), message
    assert "\n" not in message, message
    for w in words:
        assert w in message, (w, message)
