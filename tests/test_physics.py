"""Physics simulation: PA-10 model, IK, pushes, NaN detection, ray-cast camera (the study as a
whole: test_physics_study.py).

MJX compiles slowly on CPU, so every compiled function is built once per module (fixtures).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

mujoco = pytest.importorskip("mujoco")
mjx = pytest.importorskip("mujoco.mjx")
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from robots import description, kinematics  # noqa: E402
from sims.physics import camera, env, scene  # noqa: E402

# MJX broadcasts implicitly (conftest.mjx_rank_promotion): every test here runs under 'allow'.
pytestmark = pytest.mark.usefixtures("mjx_rank_promotion")

LINKS = (0.315, 0.45, 0.5, 0.08)


@pytest.fixture(scope="module")
def arm_model():
    model = description.load_arm_model()
    return model, description.arm_index(model), description.arm_chain(model)


def test_arm_loads_in_mujoco_and_mjx(arm_model):
    model, index, _ = arm_model
    assert [model.joint(i).name for i in range(model.njnt)] == list(description.JOINT_NAMES)
    limits = np.rad2deg(index.upper)
    np.testing.assert_allclose(limits, [177, 94, 174, 137, 255, 165, 255], atol=1e-6)
    np.testing.assert_allclose(index.lower, -index.upper)
    masses = [model.body(f"link{i}").mass[0] for i in range(1, 8)]
    np.testing.assert_allclose(masses, [9.8, 8.4, 3.5, 4.3, 3.5, 1.5, 0.24])
    m = mjx.put_model(model)
    d = jax.jit(mjx.kinematics)(m, mjx.make_data(m))
    np.testing.assert_allclose(d.site_xpos[index.flange], [0, 0, sum(LINKS)], atol=1e-5)


@pytest.mark.parametrize(
    "q, flange",
    [
        (np.zeros(7), (0.0, 0.0, sum(LINKS))),
        # Shoulder pitch 90 degrees: the whole arm horizontal at shoulder height.
        (np.array([0, np.pi / 2, 0, 0, 0, 0, 0]), (sum(LINKS[1:]), 0.0, LINKS[0])),
        # Elbow 90 degrees: forearm and flange horizontal at elbow height.
        (np.array([0, 0, 0, np.pi / 2, 0, 0, 0]), (LINKS[2] + LINKS[3], 0.0, LINKS[0] + LINKS[1])),
        # Base yaw 90 degrees and shoulder 90 degrees: the arm along +y.
        (np.array([np.pi / 2, np.pi / 2, 0, 0, 0, 0, 0]), (0.0, sum(LINKS[1:]), LINKS[0])),
    ],
)
def test_forward_kinematics_matches_link_lengths(arm_model, q, flange):
    _, _, chain = arm_model
    fk = kinematics.forward_kinematics(chain, jnp.asarray(q, jnp.float32))
    np.testing.assert_allclose(fk["flange"], flange, atol=1e-5)


def test_chain_matches_mujoco_kinematics(arm_model):
    model, index, chain = arm_model
    data = mujoco.MjData(model)
    rng = np.random.default_rng(0)
    for _ in range(5):
        q = rng.uniform(index.lower, index.upper)
        data.qpos[:] = q
        mujoco.mj_kinematics(model, data)
        fk = kinematics.forward_kinematics(chain, jnp.asarray(q, jnp.float32))
        for name, site in (("flange", "flange"), ("rod_tip", "rod_tip"), ("camera", "camera_site")):
            np.testing.assert_allclose(fk[name], data.site(site).xpos, atol=2e-5)
        np.testing.assert_allclose(fk["tool_rot"], data.xmat[model.body("tool").id].reshape(3, 3), atol=2e-5)


@pytest.fixture(scope="module")
def ik(arm_model):
    _, index, chain = arm_model
    rest = jnp.asarray(description.REST_POSTURE, jnp.float32)
    return jax.jit(lambda p, a: kinematics.solve_ik(chain, rest, p, a, index))


@pytest.mark.parametrize("target", [(0.6, 0.1, 0.03), (0.45, -0.3, 0.05), (0.8, 0.25, 0.2)])
def test_ik_reaches_reachable_target_to_a_millimetre(arm_model, ik, target):
    _, _, chain = arm_model
    down = jnp.array([0.0, 0.0, -1.0])
    result = ik(jnp.asarray(target), down)
    assert bool(result.reached)
    tip = kinematics.forward_kinematics(chain, result.q)["rod_tip"]
    assert float(jnp.linalg.norm(tip - jnp.asarray(target))) < 1e-3


@pytest.mark.parametrize("target", [(1.6, 0.0, 0.03), (0.0, 0.0, -0.5)])
def test_ik_reports_unreachable_target(ik, target):
    result = ik(jnp.asarray(target), jnp.array([0.0, 0.0, -1.0]))
    assert not bool(result.reached)
    assert float(result.position_error) > 1e-2


# ---------------------------------------------------------------------------------------------
# Pushes, a batch of two scenes (one compile of the vmapped step).


@pytest.fixture(scope="module")
def push_env():
    return env.PushEnv(env.default_config(objects=4))


@pytest.fixture(scope="module")
def mjx_batch(push_env):
    """``(reset, step)`` over a batch of two scenes, jitted once for every test of the module."""
    return jax.jit(jax.vmap(push_env.reset)), jax.jit(jax.vmap(push_env.step))


@pytest.fixture(scope="module")
def pushed(push_env, mjx_batch):
    keys = jax.random.split(jax.random.key(3), 2)
    reset, step = mjx_batch
    states = reset(keys)
    start = np.asarray(states.obs["part_pos"])  # (2, parts, 3)
    info = push_env.info
    # Scene 0: push the hinged object's first part from the side facing away from its second part.
    hinged = info.kinds.index("hinged") + 1
    parts = np.where(info.part_object == hinged)[0]
    p0, p1 = start[0, parts[0]], start[0, parts[1]]
    direction = (p1 - p0) * np.array([1, 1, 0])
    direction /= np.linalg.norm(direction)
    contact = p0 - 0.04 * direction  # the outer face, at the part centre height
    actions = np.zeros((2, 6), np.float32)
    actions[0] = np.concatenate([contact, direction])
    actions[1] = actions[0]
    # Scene 1: a corrupted state must be reported as unstable for that scene only.
    qvel = states.data.qvel.at[1, int(info.object_dof[0])].set(jnp.nan)
    states = dataclasses.replace(states, data=states.data.replace(qvel=qvel))
    after = step(states, jnp.asarray(actions))
    return start, np.asarray(after.obs["part_pos"]), after, hinged


def test_engines_agree_on_the_same_pushes(push_env, mjx_batch):
    """The same scenes and pushes on MJX and on native MuJoCo (``sims.physics.native``): moved or not
    (the pushed part's point > 2 cm) and force stop or not agree on at least 90 % of the pushes, and
    the displacements differ by little. 4 scenes x 3 side pushes, on MJX as six batches of two (the
    module's one compile); deterministic (fixed keys), so a failure is a change in one engine, not
    chance."""
    from sims.physics import native

    n = 4
    info = push_env.info
    keys = jax.random.split(jax.random.key(11), n)
    params = jax.device_get(jax.vmap(lambda k: scene.randomize(k, push_env.mj_model, info))(keys))
    hinged = info.kinds.index("hinged") + 1
    geoms = info.object_geoms[info.part_object == hinged]
    first = native.Scenes(push_env.config, native.split_scenes(params))
    centres = np.stack([d.geom_xpos[geoms] for d in first.datas])
    # Three pushes per scene: the hinged object's side push, and the same push shifted 2 cm left
    # and right along the face.
    shifts = (0.0, 0.02, -0.02)
    actions, scene_of, waypoints = [], [], []
    for i in range(n):
        p0, p1 = centres[i]
        u = (p1 - p0) * np.array([1.0, 1.0, 0.0])
        u /= np.linalg.norm(u)
        side = np.array([-u[1], u[0], 0.0])
        for s in shifts:
            contact = p0 - 0.03 * u + s * side
            contact[2] = 0.02
            actions.append(np.concatenate([contact, u]).astype(np.float32))
            scene_of.append(i)
            path = push_env.plan(jnp.asarray(actions[-1][:3]), jnp.asarray(actions[-1][3:]))
            waypoints.append(np.asarray(path.waypoints))
    scene_of, actions = np.asarray(scene_of), np.stack(actions)
    rows = jax.tree.map(lambda x: np.asarray(x)[scene_of], params)
    with native.World(push_env.config, rows, workers=1) as world:
        before = world.frames()
        native_metrics = world.push(np.stack(waypoints))
        native_after = world.frames()
    reset, step = mjx_batch
    mjx_keys = jnp.asarray(keys)[scene_of]
    starts, afters = [], []
    for j in range(0, len(actions), 2):
        states = reset(mjx_keys[j : j + 2])
        starts.append(states)
        afters.append(step(states, jnp.asarray(actions[j : j + 2])))
    states, after = (jax.tree.map(lambda *x: np.concatenate(x), *b) for b in (starts, afters))
    mjx_before = np.asarray(states.data.xpos)
    np.testing.assert_allclose(mjx_before, before[0], atol=1e-5)  # the same scenes
    bodies = info.part_body[np.where(info.part_object == hinged)[0][0]]

    def moved(b, a):
        return np.linalg.norm(a[:, bodies] - b[:, bodies], axis=-1)

    d_native = moved(before[0], native_after[0])
    d_mjx = moved(mjx_before, np.asarray(after.data.xpos))
    same_stop = native_metrics["stopped"] == np.asarray(after.metrics["stopped"])
    agree = ((d_native > 0.02) == (d_mjx > 0.02)) & same_stop
    assert not np.asarray(after.metrics["unstable"]).any() and not native_metrics["unstable"].any()
    assert agree.mean() >= 0.9, (d_native, d_mjx)
    assert np.median(np.abs(d_native - d_mjx)) < 0.01, (d_native, d_mjx)


def test_push_moves_pushed_object_and_not_a_distant_one(push_env, pushed):
    start, end, after, hinged = pushed
    info = push_env.info
    assert bool(after.metrics["reached"][0])
    moved = np.linalg.norm(end[0] - start[0], axis=-1)  # (parts,)
    centre = start[0, info.part_object == hinged].mean(0)
    far = max(
        range(1, info.num_objects + 1),
        key=lambda o: np.linalg.norm(start[0, info.part_object == o][0] - centre),
    )
    assert moved[info.part_object == hinged].min() > 0.01
    assert moved[info.part_object == far].max() < 0.002


def test_parts_of_an_object_move_together(push_env, pushed):
    start, end, _, hinged = pushed
    info = push_env.info
    for o in range(1, info.num_objects + 1):
        idx = np.where(info.part_object == o)[0]
        if len(idx) < 2 or info.kinds[o - 1] == "hinged":
            continue
        d_start = np.linalg.norm(start[0, idx[0]] - start[0, idx[1:]], axis=-1)
        d_end = np.linalg.norm(end[0, idx[0]] - end[0, idx[1:]], axis=-1)
        # Rigid parts keep their distances (the hinged pair may fold; both of its parts moving is
        # checked by the push test).
        np.testing.assert_allclose(d_end, d_start, atol=1e-3)


def test_unstable_state_is_reported_per_scene(pushed):
    _, end, after, _ = pushed
    assert not bool(after.metrics["unstable"][0])
    assert bool(after.metrics["unstable"][1])
    assert np.isfinite(end[0]).all()


def test_the_rod_touched_the_pushed_object_and_not_a_distant_one(push_env, pushed):
    start, _, after, hinged = pushed
    info = push_env.info
    touched = np.asarray(after.metrics["touched"][0])  # (objects + 1,): table, then the objects
    assert touched.shape == (info.num_objects + 1,)
    assert touched[hinged] and not touched[0]  # the rod never reaches the table (min_height)
    centre = start[0, info.part_object == hinged].mean(0)
    far = max(
        range(1, info.num_objects + 1),
        key=lambda o: np.linalg.norm(start[0, info.part_object == o][0] - centre),
    )
    assert not touched[far]


def test_push_phases_and_config_checks():
    legacy = env.default_config(**env.LEGACY_PUSH)
    assert legacy.push_steps() == (0, 184)  # 11 cm at 0.15 m/s in 4 ms steps, one phase
    cfg = env.default_config(pre_distance=0.03, approach_speed=0.15, push_distance=0.05, push_speed=0.05)
    assert cfg.push_steps() == (50, 250)
    assert cfg.phase_steps()[1] == 300
    for bad in ({"push_speed": 0}, {"max_lead": -1.0}, {"force_filter": float("nan")}, {"cone": "round"},
                {"contact_timeconst": 0.0}, {"rod_friction": -0.1}):  # fmt: skip
        with pytest.raises(ValueError, match=next(iter(bad))):
            env.default_config(**bad)


def _mj_scene(push_env, key):
    """The scene of `key` in plain MuJoCo (no MJX compile): model fields set, forward run."""
    params = jax.tree_util.tree_map(np.asarray, scene.randomize(key, push_env.mj_model, push_env.info))
    m = mujoco.MjModel.from_xml_string(scene.scene_xml(push_env.info.num_objects))
    fields = ("geom_size", "geom_pos", "geom_rbound", "body_pos", "body_ipos", "body_mass", "body_inertia")
    for name in fields:
        getattr(m, name)[:] = getattr(params, name)
    d = mujoco.MjData(m)
    d.qpos[:] = params.qpos
    mujoco.mj_forward(m, d)
    return params, m, d


def test_scene_sizes_are_randomised_and_objects_rest_apart(push_env):
    info = push_env.info
    nominal = push_env.mj_model
    scales = []
    for seed in range(6):
        params, m, d = _mj_scene(push_env, jax.random.key(seed))
        scales.append(params.scale)
        assert ((params.scale >= 0.85) & (params.scale <= 1.15)).all()
        s = params.scale[info.part_object - 1]
        np.testing.assert_allclose(
            params.geom_size[info.object_geoms], nominal.geom_size[info.object_geoms] * s[:, None], rtol=1e-5
        )
        ratio = params.body_mass[info.object_bodies] / nominal.body_mass[info.object_bodies]
        cube = params.scale[info.body_object - 1] ** 3  # mass ~ s^3 times a factor in [0.6, 1.6]
        assert ((ratio >= 0.6 * cube * (1 - 1e-5)) & (ratio <= 1.6 * cube * (1 + 1e-5))).all()
        # Every object rests on the table, parts of one object touch, different objects do not.
        for c in d.contact[: d.ncon]:
            o1, o2 = info.geom_object[c.geom1], info.geom_object[c.geom2]
            if min(o1, o2) >= 1:
                assert o1 == o2, f"seed {seed}: objects {o1} and {o2} overlap at placement"
        bottom = [  # lowest point of each box part over the table
            d.geom_xpos[g, 2] - np.abs(d.geom_xmat[g].reshape(3, 3)[2]) @ m.geom_size[g]
            for g in info.object_geoms
            if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX
        ]
        assert min(bottom) > -1e-3 and min(bottom) < 2e-3
        stack = info.kinds.index("stack") + 1
        g1, g2 = info.object_geoms[info.part_object == stack]
        top, low = d.geom_xpos[g1, 2] + m.geom_size[g1, 2], d.geom_xpos[g2, 2] - m.geom_size[g2, 2]
        np.testing.assert_allclose(top, low, atol=1e-4)  # the stack's parts still touch
    assert np.ptp(np.stack(scales), axis=0).min() > 0.05  # sizes really vary between scenes


def test_scene_rejects_bad_ranges(push_env):
    with pytest.raises(ValueError, match="size_range"):
        scene.randomize(jax.random.key(0), push_env.mj_model, push_env.info, size_range=(1.2, 1.0))


def _default_precision_products(fn, *args):
    """(matrix products in fn's trace, how many of them may run at the default (TF32) precision).

    A product at the default precision prints no `precision=` parameter (or DEFAULT); MJX asks
    for Precision.HIGH in a few products itself, which counts as not default."""
    blocks = str(jax.make_jaxpr(fn)(*args)).split("dot_general[")[1:]
    default = 0
    for block in blocks:
        params = []
        for line in block.splitlines()[1:]:
            if line.strip().startswith("]"):
                break
            params.append(line.strip())
        precision = [p for p in params if p.startswith("precision=")]
        default += not precision or "DEFAULT" in precision[0]
    return len(blocks), default


def test_physics_traces_with_full_float32_products(push_env, pushed):
    """On GPUs float32 products default to TF32 (~1e-3), too coarse for mm IK and MJX's solver."""
    ik = _default_precision_products(
        lambda t: kinematics.solve_ik(
            push_env.chain, jnp.asarray(description.REST_POSTURE, jnp.float32), t,
            jnp.array([0.0, 0.0, -1.0]), push_env.index,
        ),
        jnp.array([0.6, 0.0, 0.1]),
    )  # fmt: skip
    step = _default_precision_products(push_env.step, jax.tree.map(lambda x: x[0], pushed[2]), jnp.zeros(6))
    for products, default in (ik, step):
        assert products > 0 and default == 0, (products, default)


# ---------------------------------------------------------------------------------------------
# Camera


def test_camera_sees_table_and_objects_where_they_are(push_env):
    cfg = camera.CameraConfig(width=32, height=24, hole_fraction=0.0)
    info = push_env.info
    params = scene.randomize(jax.random.key(5), push_env.mj_model, info)
    model = scene.apply_params(push_env.model, params)
    data = jax.jit(mjx.kinematics)(model, mjx.make_data(model).replace(qpos=params.qpos))
    view = [(0.3, 0.0, 0.6)], (0.6, 0.0, 0.03)
    q, reached = kinematics.viewpoint_joints(push_env.chain, push_env.index, *view)
    assert reached.all()
    pose = kinematics.camera_pose(push_env.chain, jnp.asarray(q[0]))
    image = jax.jit(lambda d, p, k: camera.render(model, d, p, k, info.geom_object, cfg))(
        data, pose, jax.random.key(0)
    )
    obj = np.asarray(image.object)
    world = np.asarray(image.points) @ np.asarray(pose[:3, :3]).T + np.asarray(pose[:3, 3])
    assert (obj == 0).mean() > 0.3
    np.testing.assert_allclose(world[obj == 0, 2], 0.0, atol=0.01)
    for o in range(1, info.num_objects + 1):
        seen = obj == o
        assert seen.sum() >= 3, f"object {o} not seen"
        xy = np.asarray(data.xpos[info.part_body[info.part_object == o][0]])[:2]
        assert np.linalg.norm(world[seen, :2].mean(0) - xy) < 0.06
        assert world[seen, 2].min() > 0.0


def test_camera_rejects_empty_image():
    with pytest.raises(ValueError):
        camera.pixel_rays(camera.CameraConfig(width=0, height=4))
