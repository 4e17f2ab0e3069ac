"""Planner: selection rules, vmap over trials equals a loop, and no recompilation."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from miil_jax import em, infogain, model, planner
from sims import abstract


def test_choose_breaks_ties_uniformly():
    """All four tied: each chosen about 1/4 of the time over 4000 fixed keys. A chi-square
    bound at 3 degrees of freedom and 30 fails with probability 2e-6 for a fair choice."""
    scores = jnp.array([1.0, 1.0, 0.5, 1.0, 1.0 - 1e-7])
    keys = jax.random.split(jax.random.PRNGKey(3), 4000)
    picks = np.asarray(jax.vmap(lambda k: planner.choose(scores, k))(keys))
    counts = np.bincount(picks, minlength=5)
    assert counts[2] == 0
    expected = 1000.0
    chi2 = ((counts[[0, 1, 3, 4]] - expected) ** 2 / expected).sum()
    assert chi2 < 30, counts


def test_choose_honours_feasibility():
    scores = jnp.array([5.0, 1.0, 4.0])
    feasible = jnp.array([False, True, True])
    assert int(planner.choose(scores, jax.random.PRNGKey(0), feasible)) == 2
    assert int(planner.choose(scores, jax.random.PRNGKey(0), jnp.zeros(3, bool))) == -1
    picks = jax.vmap(lambda k: planner.choose_random(k, feasible))(
        jax.random.split(jax.random.PRNGKey(1), 200)
    )
    assert set(np.asarray(picks).tolist()) == {1, 2}


def test_select_informed_is_argmax(rng):
    from oracles import random_counts, random_params

    counts = jnp.asarray(random_counts(rng, 9))
    state = planner.init(9, random_params(rng))._replace(counts=counts)
    gains = np.asarray(infogain.expected_info_gain(counts, state.params))
    assert int(planner.select(state, jax.random.PRNGKey(0))) == int(np.argmax(gains))
    feasible = np.ones(9, bool)
    feasible[np.argmax(gains)] = False
    assert int(planner.select(state, jax.random.PRNGKey(0), feasible)) == int(np.argsort(gains)[-2])


def test_warmup_uses_random_choices(rng):
    """During warm-up the choice is the random policy's; afterwards the informed one's."""
    from oracles import random_counts, random_params

    state = planner.init(8, random_params(rng))._replace(counts=jnp.asarray(random_counts(rng, 8)))
    informed = int(planner.select(state, jax.random.PRNGKey(0)))
    keys = jax.random.split(jax.random.PRNGKey(5), 20)
    warm = [int(planner.select(state, k, warmup=1)) for k in keys]
    rand = [int(planner.select(state, k, policy="random")) for k in keys]
    assert warm == rand and len(set(warm)) > 1
    after = state._replace(num_actions=jnp.asarray(1, jnp.int32))
    assert all(int(planner.select(after, k, warmup=1)) == informed for k in keys[:5])


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"policy": "greedy"}, "policy"),
        ({"warmup": -1}, "warmup"),
        ({"feasible": np.zeros(4, bool)}, "no push"),
        ({"feasible": np.ones(3, bool)}, "shape"),
    ],
)
def test_select_rejects_bad_input(kwargs, message):
    with pytest.raises(ValueError, match=message):
        planner.select(planner.init(4), jax.random.PRNGKey(0), **kwargs)


def test_update_rejects_bad_input():
    with pytest.raises(ValueError, match="out of range"):
        planner.update(planner.init(4), 9, np.zeros(4, bool))


def _trial(labels, key, steps):
    """One trial in Python, through the public (checked) API."""
    state = planner.init(labels.shape[0])
    out = []
    for t in range(steps):
        k_sel, k_noise = jax.random.split(jax.random.fold_in(key, t))
        v = planner.select(state, k_sel)
        moved = abstract.simulate_push(k_noise, labels, v, 0.1)
        state = planner.update(state, v, moved)
        out.append(int(v))
    return out, state


def test_vmap_over_trials_equals_loop():
    K, trials, steps = 8, 3, 4
    labels = jax.vmap(lambda k: abstract.sample_scene(k, 3, K))(
        jax.random.split(jax.random.PRNGKey(0), trials)
    )
    keys = jax.random.split(jax.random.PRNGKey(1), trials)

    def step(state, labels, key, t):
        k_sel, k_noise = jax.random.split(jax.random.fold_in(key, t))
        v = planner.select_traced(state, k_sel, None)
        moved = abstract.simulate_push(k_noise, labels, v, 0.1)
        return planner.update_traced(state, v, moved), v

    batched = jax.jit(jax.vmap(step, in_axes=(0, 0, 0, None)))
    states = jax.vmap(lambda _: planner.init(K))(jnp.arange(trials))
    pushes = []
    for t in range(steps):
        states, v = batched(states, labels, keys, t)
        pushes.append(np.asarray(v))
    pushes = np.stack(pushes, 1)
    for b in range(trials):
        loop_pushes, loop_state = _trial(labels[b], keys[b], steps)
        assert pushes[b].tolist() == loop_pushes
        np.testing.assert_array_equal(states.counts[b], loop_state.counts)
        np.testing.assert_allclose(states.params.theta[b], loop_state.params.theta, atol=1e-5)


def test_jitted_step_does_not_recompile():
    traces = []

    def step(state, key):
        traces.append(1)
        v = planner.select_traced(state, key, None)
        return planner.update_traced(state, v, jnp.arange(6) < 3)

    step = jax.jit(step)
    state = planner.init(6)
    state = step(state, jax.random.PRNGKey(0))
    state = step(state, jax.random.PRNGKey(1))
    state = step(state, jax.random.PRNGKey(2))
    assert len(traces) == 1
    assert int(state.num_actions) == 3 and model.edge_posterior(state.counts, state.params).shape == (6, 6)


def test_public_entry_points_compile_once(traced_at_most):
    """``update`` and ``select`` reuse their compiled cores whatever the values (and the Python
    types) of their arguments."""
    traced_at_most(planner, "update_traced", 1)
    traced_at_most(planner, "select_traced", 1)
    state = planner.init(7)  # K = 7: no other test's shape
    for step, (pushed, moved) in enumerate([(0, np.ones(7, bool)), (np.int64(3), [0, 1, 1, 0, 0, 0, 1])]):
        state = planner.update(state, pushed, jnp.asarray(moved, bool))
        planner.select(state, jax.random.PRNGKey(step), feasible=np.arange(7) != step)


def test_update_records_push_outcomes_and_success_probability():
    state = planner.init(4)
    state = planner.update(state, 1, np.array([False, True, True, False]))  # moved
    state = planner.update(state, 2, np.zeros(4, bool))  # the push failed
    state = planner.update(state, 2, np.zeros(4, bool))
    np.testing.assert_array_equal(np.asarray(state.pushes), [[0, 0], [1, 1], [2, 0], [0, 0]])
    rate = (1 + 1) / (3 + 2)  # all pushes so far, Laplace
    expected = [(0 + 2 * rate) / 2, (1 + 2 * rate) / 3, (0 + 2 * rate) / 4, rate]
    np.testing.assert_allclose(np.asarray(planner.success_probability(state)), expected, rtol=1e-6)


def test_success_weighted_select_avoids_a_segment_whose_pushes_failed():
    """A push that moves nothing changes no counts, so every gain stays tied; unweighted, the
    failed segment is picked as often as any other (about 1/6 of 600 fixed keys), weighted never."""
    state = planner.update(planner.init(6), 0, np.zeros(6, bool))
    keys = jax.random.split(jax.random.PRNGKey(4), 600)
    for weighted, check in ((False, lambda n: 60 < n < 140), (True, lambda n: n == 0)):
        picks = np.asarray(
            jax.vmap(lambda k, w=weighted: planner.select_traced(state, k, None, success_weighted=w))(keys)
        )
        assert check((picks == 0).sum()), (weighted, (picks == 0).sum())


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"num_iters": -1}, "num_iters must be an integer >= 0"),
        ({"num_iters": 2.5}, "num_iters must be an integer >= 0"),
        ({"tol": np.nan}, "tol must be a finite number >= 0"),
        ({"tol": -1.0}, "tol must be a finite number >= 0"),
        ({"prior": em.default_prior()._replace(pi_a=np.inf)}, "prior.pi_a must be finite"),
        ({"em_method": "newton"}, "em_method must be one of"),
    ],
)
def test_update_rejects_bad_em_options(kwargs, message):
    """These used to skip EM silently (num_iters -1, tol NaN) or truncate (2.5)."""
    with pytest.raises(ValueError, match=message):
        planner.update(planner.init(4), 1, np.ones(4, bool), **kwargs)


@pytest.mark.parametrize("key", [None, 0, np.zeros(2, np.int32)])
def test_select_requires_a_key(key):
    with pytest.raises(ValueError, match="key"):
        planner.select(planner.init(4), key)


def test_select_accepts_typed_and_legacy_keys():
    state = planner.init(4)
    assert int(planner.select(state, jax.random.key(0))) == int(planner.select(state, jax.random.PRNGKey(0)))


@pytest.mark.parametrize(
    "state, message",
    [
        ((1, 2), "state must be a planner.PlannerState"),
        (planner.init(4)._replace(pushes=jnp.zeros((3, 2))), r"state.pushes must have shape \(4, 2\)"),
        (
            planner.init(4)._replace(em_start=model.Params(jnp.full((2, 2), 2.0), jnp.asarray(0.5))),
            "em_start",
        ),
        (planner.init(4)._replace(counts=jnp.zeros((4, 4, 4), jnp.float16)), "float16"),
    ],
)
def test_entry_points_check_the_state(state, message):
    for fn in (
        lambda: planner.select(state, jax.random.key(0)),
        lambda: planner.update(state, 0, np.ones(4, bool)),
        lambda: planner.posterior(state),
    ):
        with pytest.raises(ValueError, match=message):
            fn()


def test_update_passes_em_method_to_the_fit(rng):
    """``em_method`` selects em.fit's method; either refit equals em.fit of the updated counts."""
    from oracles import random_counts

    state = planner.init(9, model.default_params(jnp.result_type(float)))  # float64 under x64, as em.fit
    state = state._replace(counts=jnp.asarray(random_counts(rng, 9, 4), state.params.pi.dtype))
    moved = np.arange(9) % 3 == 0
    counts = model.update_counts(state.counts, 0, moved)
    for method in em.METHODS:
        new = planner.update(state, 0, moved, em_method=method)
        want = em.fit(counts, state.em_start, method=method)
        np.testing.assert_array_equal(np.asarray(new.params.theta), np.asarray(want.theta))
