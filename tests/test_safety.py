"""hw.safety: the envelope's rules, its soundness (property-based), the monitors and the defaults.

Valid plans are built by straight-line interpolation of joints and rod tips between key frames,
timed so that both stay under their speed caps (no IK needed: the envelope does not do FK).
"""

from __future__ import annotations

import dataclasses
import math
import pathlib
import re
import tomllib
import xml.etree.ElementTree as ET

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hw import safety
from robots import description
from robots.interface import Plan, PushCommand, SafetyViolation

# Reproducible and bounded: the same examples on every run, no example database on disk.
SETTINGS = settings(
    derandomize=True,
    database=None,
    max_examples=120,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
)

LIMITS = safety.default_limits()
MJCF = description.ASSET
EPS = 1e-6  # key frames stay this far inside the limits, so interpolation cannot round past one


def xml_joint_ranges(path=MJCF):
    """The joint ranges of pa10.xml in rad, parsed here independently of hw.safety."""
    root = ET.parse(path).getroot()
    assert root.find("compiler").get("angle") == "degree"
    by_name = {j.get("name"): j.get("range") for j in root.iter("joint")}
    ranges = np.array([[float(v) for v in by_name[f"joint{i}"].split()] for i in range(1, 8)])
    return np.deg2rad(ranges[:, 0]), np.deg2rad(ranges[:, 1])


XML_LOWER, XML_UPPER = xml_joint_ranges()


def make_plan(q_keys, tip_keys, *, steps=2, slack=1.5, t0=0.0, limits=LIMITS, timing=("tips", "joints")):
    """Waypoints on straight lines between key frames (`steps` pieces per line), each piece
    `slack` times slower than the slowest cap named in `timing` allows."""
    q_keys, tip_keys = np.asarray(q_keys, float), np.asarray(tip_keys, float)
    joints, tips = [q_keys[0]], [tip_keys[0]]
    for k in range(len(q_keys) - 1):
        for s in np.arange(1, steps + 1) / steps:
            joints.append(q_keys[k] + s * (q_keys[k + 1] - q_keys[k]))
            tips.append(tip_keys[k] + s * (tip_keys[k + 1] - tip_keys[k]))
    joints, tips = np.array(joints), np.array(tips)
    dt = np.full(len(joints) - 1, 1e-3)
    if "tips" in timing:
        dt = np.maximum(dt, np.linalg.norm(np.diff(tips, axis=0), axis=1) / limits.max_cartesian_speed)
    if "joints" in timing:
        dt = np.maximum(dt, np.max(np.abs(np.diff(joints, axis=0)) / limits.joint_speed, axis=1))
    times = t0 + np.concatenate([[0.0], np.cumsum(dt * slack)])
    return Plan(joints=joints, times=times, tips=tips, reached=True)


# The base case of the per-rule tests: a push in front of the robot and a plan above it.
Q_REST = np.array([0.0, 0.45, 0.0, 1.45, 0.0, 1.2416, 0.0])
Q_KEYS = np.array([Q_REST, Q_REST + 0.1, Q_REST + np.array([0.2, -0.1, 0.0, 0.1, 0.0, -0.1, 0.3])])
TIP_KEYS = np.array([[0.55, 0.0, 0.17], [0.55, 0.0, 0.05], [0.71, 0.0, 0.05]])


def base_push(**kw):
    fields = dict(contact=np.array([0.6, 0.0, 0.05]), direction=np.array([1.0, 0.0, 0.0]))
    fields.update(length=0.06, approach=0.05, speed=0.05)
    fields.update(kw)
    return PushCommand(**fields)


def base_plan(**kw):
    return make_plan(Q_KEYS, TIP_KEYS, **kw)


def test_base_case_is_valid():
    assert safety.check(base_push(), base_plan()) == safety.Verdict(True)
    assert safety.check(base_push(), base_plan(), LIMITS, start=Q_REST).ok
    assert safety.check_push(PushCommand(np.array([0.6, 0.1, 0.02]), np.array([0.0, -1.0, 0.0]))).ok


def _with_tip(k, tip):
    keys = TIP_KEYS.copy()
    keys[k] = tip
    return make_plan(Q_KEYS, keys)


def _with_joint(k, i, value):
    keys = Q_KEYS.copy()
    keys[k, i] = value
    return make_plan(keys, TIP_KEYS)


def _replace(plan, **kw):
    return dataclasses.replace(plan, **kw)


def _nan_tip():
    plan = base_plan()
    tips = plan.tips.copy()
    tips[2, 1] = np.nan
    return _replace(plan, tips=tips)


def _times(fn):
    plan = base_plan()
    return _replace(plan, times=fn(plan.times.copy()))


def _equal_times(t):
    t[2] = t[1]
    return t


# rule -> {variant: (push, plan, start)}; each breaks that rule alone (NaN also fails every
# comparison, which `finite` is checked before).
VIOLATIONS = {
    "shape": {
        "joints (T, 6)": (base_push(), _replace(base_plan(), joints=base_plan().joints[:, :6]), None),
        "contact (2,)": (base_push(contact=np.array([0.6, 0.0])), base_plan(), None),
        "start (6,)": (base_push(), base_plan(), Q_REST[:6]),
    },
    "finite": {
        "plan tip": (base_push(), _nan_tip(), None),
        "push speed": (base_push(speed=math.inf), base_plan(), None),
    },
    "unit_direction": {
        "steep": (base_push(direction=np.array([0.3, 0.0, math.sqrt(1 - 0.09)])), base_plan(), None),
        "not unit": (base_push(direction=np.array([2.0, 0.0, 0.0])), base_plan(), None),
        "zero": (base_push(direction=np.zeros(3)), base_plan(), None),
    },
    "push_length": {
        "too long": (base_push(length=0.2), base_plan(), None),
        "zero": (base_push(length=0.0), base_plan(), None),
    },
    "approach_length": {
        "too long": (base_push(approach=0.12), base_plan(), None),
        "negative": (base_push(approach=-0.01), base_plan(), None),
    },
    "speed": {
        "push": (base_push(speed=0.12), base_plan(), None),
        "plan tip": (
            base_push(),
            # the joints barely move, so only the tip's 0.15 m/s breaks a cap
            make_plan(np.stack([Q_REST] * 3), TIP_KEYS, slack=0.1 / 0.15),
            None,
        ),
    },
    "workspace": {
        "push end": (base_push(contact=np.array([0.92, 0.0, 0.05])), base_plan(), None),
        "push start": (base_push(contact=np.array([0.32, 0.0, 0.05])), base_plan(), None),
        "plan tip": (base_push(), _with_tip(0, [0.55, 0.47, 0.17]), None),
    },
    "times": {
        "equal": (base_push(), _times(_equal_times), None),
        "negative start": (base_push(), _times(lambda t: t - 0.5), None),
        "length": (base_push(), _times(lambda t: t[:-1]), None),
        "empty": (
            base_push(),
            Plan(joints=np.zeros((0, 7)), times=np.zeros(0), tips=np.zeros((0, 3)), reached=True),
            None,
        ),
    },
    "ik": {"not reached": (base_push(), _replace(base_plan(), reached=False), None)},
    "joint_position": {
        # inside pa10.xml's range, but inside the 1 degree margin
        "in margin": (base_push(), _with_joint(2, 1, LIMITS.joint_upper[1] + 1e-3), None),
        "below": (base_push(), _with_joint(1, 0, XML_LOWER[0] - 0.1), None),
    },
    "joint_speed": {
        "plan": (
            base_push(),
            make_plan(
                Q_KEYS + np.array([[0.0] * 7, [0.0] * 7, [2.0] + [0.0] * 6]),
                TIP_KEYS,
                slack=1.01,
                timing=("tips",),
            ),
            None,
        ),
        "from start": (base_push(), base_plan(t0=0.1), Q_REST + 0.5),
        "start at t=0": (base_push(), base_plan(), Q_REST + 1e-3),
    },
    "table": {"tip": (base_push(), _with_tip(1, [0.55, 0.0, 0.005]), None)},
}

CASES = [(rule, name, *case) for rule, variants in VIOLATIONS.items() for name, case in variants.items()]


def test_every_rule_has_a_violation_test():
    assert set(VIOLATIONS) == set(safety.RULES)
    assert len(safety.RULES) == len(set(safety.RULES))


@pytest.mark.parametrize("rule, name, push, plan, start", CASES, ids=[f"{c[0]}-{c[1]}" for c in CASES])
def test_each_rule_rejects_its_violation(rule, name, push, plan, start):
    verdict = safety.check(push, plan, LIMITS, start=start)
    assert not verdict.ok and not verdict
    assert verdict.rule == rule, verdict
    assert verdict.reason
    with pytest.raises(SafetyViolation, match=rule):
        verdict.require()


def test_reason_names_the_value_and_the_limit():
    v = safety.check(base_push(length=0.2), base_plan())
    assert "0.2000" in v.reason and "0.1500" in v.reason
    v = safety.check(base_push(), _with_tip(1, [0.55, 0.0, 0.005]))
    assert "0.0050" in v.reason and "0.0100" in v.reason


def test_check_push_and_check_plan_split_the_rules():
    assert safety.check_push(base_push(length=0.2)).rule == "push_length"
    assert safety.check_plan(base_push(length=0.2), base_plan()).ok  # the push's own rules are check_push's
    assert safety.check_plan(base_push(), base_plan(), start=Q_REST).ok
    assert safety.check_plan(base_push(speed=math.nan), base_plan()).rule == "finite"
    # a motion without a push: the plan's rules alone
    assert safety.check_motion(base_plan(), LIMITS, start=Q_REST).ok
    for rule in ("table", "workspace", "joint_position", "joint_speed", "times", "ik"):
        for push, plan, start in VIOLATIONS[rule].values():
            if safety.check_push(push).ok:
                assert safety.check_motion(plan, LIMITS, start=start).rule == rule


# Property-based: generated cases, valid by construction, and mutations of them.


@st.composite
def valid_cases(draw):
    unit = st.floats(0.0, 1.0)
    contact = np.array([draw(st.floats(0.55, 0.7)), draw(st.floats(-0.2, 0.2)), draw(st.floats(0.0, 0.35))])
    theta, elevation = draw(st.floats(-math.pi, math.pi)), draw(st.floats(-1.0, 1.0))  # cos(1) > 0.5
    direction = np.array(
        [math.cos(theta) * math.cos(elevation), math.sin(theta) * math.cos(elevation), math.sin(elevation)]
    )
    push = PushCommand(
        contact=contact,
        direction=direction,
        length=draw(st.floats(0.001, LIMITS.max_push_length)),
        approach=draw(st.floats(0.0, LIMITS.max_approach)),
        speed=draw(st.floats(0.001, LIMITS.max_cartesian_speed)),
    )
    k = draw(st.integers(2, 4))
    q_lo, q_hi = LIMITS.joint_lower + EPS, LIMITS.joint_upper - EPS
    q_keys = np.array([q_lo + (q_hi - q_lo) * np.array([draw(unit) for _ in range(7)]) for _ in range(k)])
    t_lo = LIMITS.workspace_lower + EPS
    t_lo[2] = LIMITS.table_height + LIMITS.tip_margin + EPS
    t_hi = LIMITS.workspace_upper - EPS
    tip_keys = np.array([t_lo + (t_hi - t_lo) * np.array([draw(unit) for _ in range(3)]) for _ in range(k)])
    plan = make_plan(
        q_keys,
        tip_keys,
        steps=draw(st.integers(1, 3)),
        slack=draw(st.floats(1.01, 3.0)),
        t0=draw(st.floats(0.0, 1.0)),
    )
    return push, plan


MUTATIONS = (
    "scale_times",
    "shift_times",
    "swap_times",
    "tip",
    "joint",
    "tip_edge",
    "joint_edge",
    "nonfinite",
    "push_number",
    "direction",
    "contact",
    "reached",
)


@st.composite
def mutated_cases(draw):
    push, plan = draw(valid_cases())
    joints, times, tips = plan.joints.copy(), plan.times.copy(), plan.tips.copy()
    reached = True
    fields = {}
    for kind in draw(st.lists(st.sampled_from(MUTATIONS), min_size=1, max_size=3)):
        t = draw(st.integers(0, len(times) - 1))
        if kind == "scale_times":
            times = times * draw(st.floats(0.05, 2.0))
        elif kind == "shift_times":
            times = times + draw(st.floats(-1.5, 1.0))
        elif kind == "swap_times":
            s = draw(st.integers(0, len(times) - 1))
            times[[t, s]] = times[[s, t]]
        elif kind == "tip":
            tips[t, draw(st.integers(0, 2))] += draw(st.floats(-0.1, 0.1))
        elif kind == "joint":
            joints[t, draw(st.integers(0, 6))] += draw(st.floats(-0.3, 0.3))
        elif kind == "tip_edge":  # slide every tip (speeds unchanged) onto a face, or just past it
            axis, top = draw(st.integers(0, 2)), draw(st.booleans())
            edge = LIMITS.workspace_upper[axis] if top else LIMITS.workspace_lower[axis]
            if axis == 2 and not top:
                edge = LIMITS.table_height + LIMITS.tip_margin
            extreme = tips[:, axis].max() if top else tips[:, axis].min()
            tips[:, axis] += edge - extreme + draw(st.floats(-1e-3, 1e-3))
        elif kind == "joint_edge":  # the same for one joint and its range
            j, top = draw(st.integers(0, 6)), draw(st.booleans())
            edge = LIMITS.joint_upper[j] if top else LIMITS.joint_lower[j]
            extreme = joints[:, j].max() if top else joints[:, j].min()
            joints[:, j] += edge - extreme + draw(st.floats(-0.02, 0.02))
        elif kind == "nonfinite":
            target = draw(st.sampled_from(("joints", "times", "tips")))
            value = draw(st.sampled_from((math.nan, math.inf, -math.inf)))
            {"joints": joints, "times": times, "tips": tips}[target].reshape(-1)[t] = value
        elif kind == "push_number":
            fields[draw(st.sampled_from(("length", "approach", "speed")))] = draw(st.floats(-0.05, 0.3))
        elif kind == "direction":
            fields["direction"] = np.array([draw(st.floats(-1.5, 1.5)) for _ in range(3)])
        elif kind == "contact":
            fields["contact"] = np.array(
                [draw(st.floats(0.2, 1.05)), draw(st.floats(-0.55, 0.55)), draw(st.floats(-0.1, 0.5))]
            )
        elif kind == "reached":
            reached = False
    push = dataclasses.replace(push, **fields)
    return push, Plan(joints=joints, times=times, tips=tips, reached=reached)


def assert_in_envelope(push, plan, limits=LIMITS):
    """The envelope re-stated plainly, point by point, without hw.safety's code."""
    c, d = np.asarray(push.contact, float), np.asarray(push.direction, float)
    q, t, p = plan.joints, plan.times, plan.tips
    numbers = [*c, *d, push.length, push.approach, push.speed, *q.ravel(), *t, *p.ravel()]
    assert all(math.isfinite(x) for x in numbers)
    assert plan.reached
    assert len(t) == len(q) == len(p) >= 1 and q.shape[1] == 7 and p.shape[1] == 3
    assert t[0] >= 0 and all(t[i + 1] > t[i] for i in range(len(t) - 1))
    assert abs(math.sqrt(d[0] ** 2 + d[1] ** 2 + d[2] ** 2) - 1) <= 1e-3
    assert math.hypot(d[0], d[1]) >= limits.min_horizontal * math.sqrt(d @ d)
    assert 0 < push.length <= limits.max_push_length and 0 <= push.approach <= limits.max_approach
    assert 0 < push.speed <= limits.max_cartesian_speed
    h = math.hypot(d[0], d[1])
    ux, uy = d[0] / h, d[1] / h
    points = [c, c - push.approach * np.array([ux, uy, 0]), c + push.length * np.array([ux, uy, 0]), *p]
    for point in points:
        for axis in range(3):
            assert limits.workspace_lower[axis] <= point[axis] <= limits.workspace_upper[axis]
    for tip in p:
        assert tip[2] >= limits.table_height + limits.tip_margin
    for row in q:
        for j in range(7):
            assert limits.joint_lower[j] <= row[j] <= limits.joint_upper[j]
            assert XML_LOWER[j] < row[j] < XML_UPPER[j]  # the model's own range, strictly
    for i in range(len(t) - 1):
        dt = t[i + 1] - t[i]
        assert math.dist(p[i + 1], p[i]) / dt <= limits.max_cartesian_speed
        for j in range(7):
            assert abs(q[i + 1, j] - q[i, j]) / dt <= limits.joint_speed[j]


@settings(SETTINGS, max_examples=400)
@given(mutated_cases())
def test_accepted_cases_stay_in_the_envelope(case):
    push, plan = case
    verdict = safety.check(push, plan, LIMITS)
    if verdict.ok:
        assert_in_envelope(push, plan)
    else:
        assert verdict.rule in safety.RULES and verdict.reason


@SETTINGS
@given(valid_cases(), st.floats(1.0, 3.0), st.floats(0.0, 2.0), st.floats(0.0, 0.9), st.floats(0.0, 0.9))
def test_valid_cases_stay_valid_when_moved_inward(case, slower, later, tip_pull, joint_pull):
    """Valid by construction, and still valid slowed down, started later, and with tips and
    joints pulled towards the middle of their ranges (every speed shrinks, every point stays in)."""
    push, plan = case
    assert safety.check(push, plan, LIMITS).ok
    centre = (LIMITS.workspace_lower + LIMITS.workspace_upper) / 2
    middle = (LIMITS.joint_lower + LIMITS.joint_upper) / 2
    moved = Plan(
        joints=plan.joints + joint_pull * (middle - plan.joints),
        times=plan.times * slower + later,
        tips=plan.tips + tip_pull * (centre - plan.tips),
        reached=True,
    )
    verdict = safety.check(push, moved, LIMITS)
    assert verdict.ok, verdict
    assert_in_envelope(push, moved)


# The monitors.


def test_force_filter_ignores_a_spike_but_trips_on_a_sustained_excess():
    limit, dt = LIMITS.force_limit, 0.001  # a 1 kHz sensor, 80 readings per window
    f = safety.ForceFilter(LIMITS.force_filter_s)
    t = 0.0
    for _ in range(100):
        t += dt
        assert f.update(np.array([6.0, 8.0, 0.0]), t) == pytest.approx(10.0)
    t += dt
    spike = f.update(np.array([0.0, 0.0, 5 * limit]), t)  # one reading 5 times over the limit
    assert spike < limit and not f.exceeded(limit)
    for _ in range(100):  # the spike leaves the window
        t += dt
        f.update(np.array([0.0, 10.0, 0.0]), t)
        assert not f.exceeded(limit)
    assert f.value == pytest.approx(10.0)
    assert f.peak == pytest.approx(spike)
    start = t
    while not f.exceeded(limit):  # 60 N from now on
        t += dt
        f.update(np.array([0.0, 0.0, 60.0]), t)
        assert t - start < LIMITS.force_filter_s + dt
    assert t - start > 10 * dt  # not on the first reading over the limit
    f.reset()
    assert f.value == 0.0 and not f.exceeded(limit)


def test_force_filter_tare_wrench_nonfinite_and_order():
    f = safety.ForceFilter(0.08, tare=np.array([0.0, 0.0, -5.0, 0.1, 0.1, 0.1]))
    assert f.update(np.array([3.0, 4.0, -5.0, 9.0, 9.0, 9.0]), 1.0) == pytest.approx(5.0)  # (6,) wrench
    f.update(np.array([math.nan, 0.0, 0.0]), 1.001)
    assert f.exceeded(1e9)  # a non-finite reading fails safe
    with pytest.raises(ValueError, match="before"):
        f.update(np.zeros(3), 0.5)
    with pytest.raises(ValueError):
        safety.ForceFilter(0.0)


def test_watchdog_expires_without_feeding():
    w = safety.Watchdog(LIMITS.watchdog_s, start=0.0)
    assert not w.expired(0.05) and not w.expired(0.1)
    assert w.expired(0.11)
    w.feed(0.2)
    assert not w.expired(0.25)
    w.feed(0.1)  # an old stamp does not renew it
    assert w.expired(0.31)
    assert safety.Watchdog(0.1).expired(0.0)  # never fed: expired
    assert w.expired(math.nan)


def test_deadline_passes():
    d = safety.Deadline(2.0, start=10.0)
    assert not d.passed(10.0) and not d.passed(12.0)
    assert d.passed(12.01)
    assert d.remaining(11.5) == pytest.approx(0.5)
    plan = base_plan()
    seconds = safety.push_deadline(plan, LIMITS)
    assert seconds == pytest.approx(plan.times[-1] * LIMITS.deadline_factor + LIMITS.deadline_margin_s)
    assert seconds > plan.times[-1]


# The defaults and the config section.


def test_default_limits_read_pa10_joint_ranges():
    lower, upper = safety.joint_ranges()
    np.testing.assert_allclose(lower, XML_LOWER, rtol=0, atol=1e-12)
    np.testing.assert_allclose(upper, XML_UPPER, rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.rad2deg(upper), [177, 94, 174, 137, 255, 165, 255])
    limits = safety.default_limits()
    np.testing.assert_allclose(limits.joint_lower, XML_LOWER + math.radians(1.0), atol=1e-12)
    np.testing.assert_allclose(limits.joint_upper, XML_UPPER - math.radians(1.0), atol=1e-12)
    np.testing.assert_allclose(safety.Limits().joint_upper, limits.joint_upper)
    exact = safety.default_limits(joint_margin=0.0)
    np.testing.assert_allclose(exact.joint_lower, XML_LOWER, atol=1e-12)
    np.testing.assert_allclose(limits.workspace_lower, [0.3, -0.45, -0.05])
    np.testing.assert_allclose(limits.workspace_upper, [0.95, 0.45, 0.4])


def test_default_limits_from_another_model(tmp_path):
    # An arm file (robots.description's rules: the hinges from base to tool) whose joint i has the
    # range +-i/2 rad: pa10.xml with its seven ranges replaced (in its degrees).
    path = tmp_path / "arm.xml"
    text = pathlib.Path(MJCF).read_text()
    for i in range(1, 8):
        degrees = math.degrees(i / 2)
        text, n = re.subn(
            rf'(<joint name="joint{i}"[^>]*range=)"[^"]*"', rf'\1"-{degrees!r} {degrees!r}"', text
        )
        assert n == 1
    path.write_text(text)
    limits = safety.default_limits(str(path), joint_margin=0.0)
    np.testing.assert_allclose(limits.joint_upper, np.arange(1, 8) / 2)


def test_joint_speed_and_ranges_are_the_descriptions():
    pytest.importorskip("mujoco")
    from robots import description

    np.testing.assert_array_equal(LIMITS.joint_speed, description.SPEED_LIMITS)
    index = description.arm_index(description.load_arm_model())
    np.testing.assert_allclose(LIMITS.joint_upper, index.upper - safety.JOINT_MARGIN)


def test_limits_from_toml():
    doc = tomllib.loads(
        "[safety]\nforce_limit = 30\nmax_push_length = 0.1\njoint_speed = [1, 1, 1, 1, 1, 1, 1]\n"
    )
    limits = safety.limits_from_toml(doc["safety"])
    assert limits.force_limit == 30.0 and limits.max_push_length == 0.1
    np.testing.assert_array_equal(limits.joint_speed, np.ones(7))
    np.testing.assert_allclose(limits.joint_lower, LIMITS.joint_lower)  # the rest keeps the defaults
    assert safety.check(base_push(length=0.12), base_plan(), limits).rule == "push_length"
    assert safety.limits_from_toml({}).force_limit == LIMITS.force_limit
    with pytest.raises(ValueError, match="unknown key.*force_limt"):
        safety.limits_from_toml({"force_limt": 30})
    with pytest.raises(ValueError, match="joint_speed"):
        safety.limits_from_toml({"joint_speed": [1, 2]})
    with pytest.raises(ValueError, match="force_limit"):
        safety.limits_from_toml({"force_limit": -1})
    with pytest.raises(ValueError, match="max_approach"):
        safety.limits_from_toml({"max_approach": "far"})
    with pytest.raises(ValueError, match="unknown"):
        safety.override(LIMITS, speed=1.0)
    assert safety.default_limits(force_limit=20.0).force_limit == 20.0


def test_limits_are_validated_and_read_only():
    with pytest.raises(ValueError, match="workspace_lower"):
        safety.Limits(workspace_lower=np.array([1.0, 0.0, 0.0]), workspace_upper=np.array([0.5, 1.0, 1.0]))
    with pytest.raises(ValueError, match="deadline_factor"):
        safety.Limits(deadline_factor=0.5)
    with pytest.raises(ValueError):
        LIMITS.joint_lower[0] = 0.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        LIMITS.force_limit = 1.0


def test_free_motion_has_its_own_box_and_speed_cap():
    """Waypoints off the push (plan.pushing False: camera moves, transfers) may leave the workspace
    box for the larger motion box and move the tip faster, up to max_transfer_speed; pushing
    waypoints may not."""
    high = np.array([[0.3, 0.0, 0.6], [0.4, 0.0, 0.5], [0.55, 0.0, 0.2]])  # a camera move, above the box
    plan = make_plan(Q_KEYS, high, timing=("joints",), slack=4.0)
    speed = np.linalg.norm(np.diff(plan.tips, axis=0), axis=1) / np.diff(plan.times)
    assert speed.max() > LIMITS.max_cartesian_speed  # faster than a push may be
    free = _replace(plan, pushing=np.zeros(len(plan.times), bool))
    assert safety.check_motion(free, LIMITS).ok
    assert (
        safety.check_motion(_replace(plan, pushing=np.ones(len(plan.times), bool)), LIMITS).rule
        == "workspace"
    )
    assert safety.check_motion(plan, LIMITS).rule == "workspace"  # no mask: every waypoint counts as pushing
    too_high = high.copy()
    too_high[0, 2] = LIMITS.motion_upper[2] + 0.1
    out = make_plan(Q_KEYS, too_high, timing=("joints",), slack=1.05)
    assert safety.check_motion(_replace(out, pushing=np.zeros(5, bool)), LIMITS).rule == "workspace"
    # Joints at the fastest any arm's may be (robots.description.MAX_JOINT_SPEED), the tip over 1 m/s.
    fast_limits = safety.override(LIMITS, joint_speed=np.full(7, description.MAX_JOINT_SPEED))
    joint_speed = np.abs(np.diff(free.joints, axis=0)) / np.diff(free.times)[:, None]
    hurried = _replace(free, times=free.times * joint_speed.max() / description.MAX_JOINT_SPEED)
    assert (np.linalg.norm(np.diff(hurried.tips, axis=0), axis=1) / np.diff(hurried.times)).max() > 1.0
    verdict = safety.check_motion(hurried, fast_limits)
    assert verdict.rule == "speed" and "max_transfer_speed" in verdict.reason
