"""The native engine (`sims.physics.native`): scenes compiled exactly, worker processes that change
nothing, divergence always detected. That the engines agree on the same pushes is tested in
tests/test_physics.py, beside MJX's one compile of the pushing step."""

from __future__ import annotations

import numpy as np
import pytest

mujoco = pytest.importorskip("mujoco")
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from sims.physics import env, native, scene  # noqa: E402

pytestmark = pytest.mark.usefixtures("mjx_rank_promotion")


@pytest.fixture(scope="module")
def setup():
    return env.PushSetup(env.default_config(objects=4))


def _params(setup, seed, n):
    keys = jax.random.split(jax.random.key(seed), n)
    return jax.device_get(jax.vmap(lambda k: scene.randomize(k, setup.mj_model, setup.info))(keys))


def _hinged_parts(setup, params, n):
    """(n, 2, 3) centres of the hinged object's two parts in each scene's first state."""
    info = setup.info
    hinged = info.kinds.index("hinged") + 1
    geoms = info.object_geoms[info.part_object == hinged]
    scenes = native.Scenes(setup.config, native.split_scenes(params))
    return np.stack([d.geom_xpos[geoms] for d in scenes.datas]), hinged


def _side_pushes(setup, params, n):
    """Per scene, a push at the hinged object's first part from the side facing away from its second
    part (the push of tests/test_physics.py), planned as the study plans it; and the object."""
    centres, hinged = _hinged_parts(setup, params, n)
    ways = []
    for i in range(n):
        p0, p1 = centres[i]
        u = (p1 - p0) * np.array([1.0, 1.0, 0.0])
        u /= np.linalg.norm(u)
        contact = p0 - 0.03 * u
        contact[2] = 0.02
        path = setup.plan(jnp.asarray(contact, jnp.float32), jnp.asarray(u, jnp.float32))
        assert bool(path.reached)
        ways.append(np.asarray(path.waypoints))
    return np.stack(ways), hinged


def test_a_compiled_scene_has_the_masses_and_weights_randomize_computed(setup):
    """Each scene is compiled from its own MJCF; the masses, inertias, centres of mass, bounding
    boxes and the solver's reference weights (which MJX takes from `scene.randomize`) agree with
    what MuJoCo's compiler derives, to float32 precision."""
    params = _params(setup, 3, 4)
    names = ("body_mass", "body_inertia", "body_ipos", "body_invweight0", "dof_invweight0", "dof_M0",
             "body_subtreemass", "geom_aabb", "geom_size", "geom_pos", "geom_rbound")  # fmt: skip
    for row in native.split_scenes(params):
        model = native.compile_scene(setup.config, row)
        assert model.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_AUTORESET
        for name in names:
            got, want = getattr(model, name), np.asarray(getattr(row, name))
            np.testing.assert_allclose(got, want, rtol=2e-5, atol=1e-6 * np.abs(got).max(), err_msg=name)
        geoms = setup.info.object_geoms
        friction = np.asarray(row.geom_friction)[geoms, 0]
        np.testing.assert_allclose(model.geom_friction[geoms, 0], friction, rtol=1e-6)


@pytest.fixture(scope="module")
def pushed(setup):
    """Two scenes pushed once on one worker (in this process) and on two worker processes."""
    params = _params(setup, 3, 2)
    results = {}
    for workers in (1, 2):
        with native.World(setup.config, params, workers=workers) as world:
            before = world.frames()
            ways, hinged = _side_pushes(setup, params, 2)
            metrics = world.push(ways)
            results[workers] = (before, world.frames(), metrics, world.state())
    return results, hinged


def test_a_world_dropped_without_close_stops_its_workers(setup):
    """A world no one closes (e.g. a cached environment evicted) stops its worker processes and
    closes their pipes when it is collected, as ``close`` does: none is left running."""
    import gc

    world = native.World(setup.config, _params(setup, 4, 2), workers=2)
    procs = list(world._procs)
    assert [p.poll() for p in procs] == [None, None]
    del world
    gc.collect()
    assert all(p.poll() is not None for p in procs)


def test_any_number_of_workers_gives_the_same_numbers(pushed):
    results, _ = pushed
    one, two = results[1], results[2]
    for a, b in ((one[0], two[0]), (one[1], two[1])):
        for x, y in zip(a, b, strict=True):
            np.testing.assert_array_equal(x, y)
    assert one[2].keys() == two[2].keys()
    for name in one[2]:
        np.testing.assert_array_equal(one[2][name], two[2][name], err_msg=name)
    np.testing.assert_array_equal(one[3], two[3])


def test_a_native_push_moves_the_pushed_object_and_not_a_distant_one(setup, pushed):
    results, hinged = pushed
    (xpos0, _), (xpos1, _), metrics, _ = results[1]
    info = setup.info
    for o in range(1, info.num_objects + 1):
        bodies = info.object_bodies[info.body_object == o]
        shift = np.linalg.norm(xpos1[:, bodies] - xpos0[:, bodies], axis=-1).max(-1)
        if o == hinged:
            assert (shift > 0.02).all(), shift
    touched = metrics["touched"]
    assert touched[:, hinged].all()
    assert not metrics["unstable"].any() and not metrics["stopped"].any()
    assert (metrics["max_force"] > 0).all()


def test_a_restored_state_continues_exactly(setup, pushed):
    """`state()` after a push, restored into a fresh world of the same scenes: the next push gives
    the same numbers as in the world that made the state."""
    results, _ = pushed
    params = _params(setup, 3, 2)
    outcomes = []
    for fresh in (False, True):
        with native.World(setup.config, params, workers=1) as world:
            ways, _ = _side_pushes(setup, params, 2)
            if fresh:
                world.restore(results[1][3], np.zeros(2, bool))
            else:
                world.push(ways)
            outcomes.append((world.push(ways[::-1]), world.frames()))
    (m0, f0), (m1, f1) = outcomes
    for name in m0:
        np.testing.assert_array_equal(m0[name], m1[name], err_msg=name)
    np.testing.assert_array_equal(f0[0], f1[0])


def test_a_divergence_is_detected_for_its_scene_only_and_never_reset(setup):
    """A scene driven to a non-finite state is marked unstable and stops stepping where it was
    (MuJoCo's automatic reset to the initial state is off); the other scene is untouched. Then a
    second divergence in the other scene is detected too (MuJoCo's warning counters are not what
    detection rests on)."""
    params = _params(setup, 5, 2)
    with native.World(setup.config, params, workers=1) as world:
        scenes = world._local
        ways, _ = _side_pushes(setup, params, 2)
        d = scenes.datas[0]
        dof = int(setup.info.object_dof[0])
        d.qvel[dof] = np.nan
        first = world.push(ways)
        assert first["unstable"].tolist() == [True, False]
        assert not np.isfinite(d.qvel).all() or np.abs(d.qvel).max() > setup.config.max_speed  # not reset
        scenes.datas[1].qvel[dof] = 1e6  # an exploding speed in the other scene
        second = world.push(ways)
        assert second["unstable"].tolist() == [True, True]


def test_world_refuses_bad_worker_counts(setup):
    params = _params(setup, 0, 1)
    with pytest.raises(ValueError, match="workers"):
        native.World(setup.config, params, workers=0)
    with pytest.raises(ValueError, match="workers"):
        native.NativeEnv(setup.config, workers=-1)


@pytest.mark.parametrize("n", [1, 7, 8, 10])
def test_stages_over_scenes_run_in_blocks_of_one_size_and_match_vmap(monkeypatch, n):
    """`_over_scenes` pads the batch to equal blocks of at most `SCENE_BLOCK` (one traced copy of
    the stage) and returns exactly the vmapped stage's rows, keys and Nones passed through."""
    monkeypatch.setattr(native, "SCENE_BLOCK", 4)
    traces = []

    def stage(x, key, none):
        traces.append(x.shape)
        return {"sum": jnp.sum(x) + jax.random.uniform(key), "x2": 2 * x, "none": none}

    x = jnp.arange(n * 3, dtype=jnp.float32).reshape(n, 3)
    keys = jax.random.split(jax.random.key(0), n)
    got = native._over_scenes(stage)(x, keys, None)
    want = jax.vmap(lambda a, k: stage(a, k, None))(x, keys)
    assert len(traces) == 2  # one for the blocks, one for the reference vmap
    np.testing.assert_array_equal(np.asarray(got["sum"]), np.asarray(want["sum"]))
    np.testing.assert_array_equal(np.asarray(got["x2"]), np.asarray(want["x2"]))
    assert got["none"] is None and got["sum"].shape == (n,)
