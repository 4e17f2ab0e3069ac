"""Planner: selection rules, vmap over trials equals a loop, and no recompilation."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from miil_jax import em, infogain, model, planner
from miil_jax.learning import ML_RESTART, Learning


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
    "learning, message",
    [
        (Learning(iterations=-1), r"learning.iterations must be an integer in \[0, 1000000\]"),
        (Learning(iterations=2.5), r"learning.iterations must be an integer"),
        (Learning(tol=np.nan), r"learning.tol must lie in \[0.0, 1.0\]"),
        (Learning(tol=-1.0), r"learning.tol must lie in"),
        (Learning(prior="beta"), r"learning.prior must be one of \('ml', 'laplace', 'directional'\)"),
        (Learning(prior_strength=np.inf), "learning.prior_strength must lie in"),
        (Learning(method="newton"), "learning.method must be one of"),
        (Learning(pi_update="some"), "learning.pi_update must be one of"),
        (Learning(labels="sorted"), "learning.labels must be one of"),
        (Learning(init_theta=(0.9, 0.3, 0.1, 0.6)), r"theta\[1,0\] must exceed theta\[0,0\]"),
        (Learning(init_pi=0.0), r"learning.init_pi must lie in \(0.0, 1.0\)"),
        ({"prior": "ml"}, "learning must be a learning.Learning; got dict"),
    ],
)
def test_update_rejects_bad_learning(learning, message):
    """Every field of the learning configuration is checked before anything is traced (a NaN
    tolerance or a negative iteration count used to skip EM silently; 2.5 was truncated)."""
    with pytest.raises(ValueError, match=message):
        planner.update(planner.init(4), 1, np.ones(4, bool), learning=learning)


def test_init_refuses_a_planner_too_large_for_any_device():
    """K = 10**9 used to abort the whole process inside XLA (overflow in a static extent product)."""
    with pytest.raises(ValueError, match=r"K must be at most 32768"):
        planner.init(10**9)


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


def test_update_refits_as_the_learning_configuration_says(rng):
    """Each configuration's refit equals em.fit of the updated counts with its prior, start (the
    first start restarted, or the previous estimate warm), method and rules."""
    from oracles import random_counts

    dtype = jnp.result_type(float)  # float64 under x64, as em.fit
    base = Learning()
    for learning in (
        base,
        base._replace(method="squarem"),
        base._replace(warm_start=False, pi_update="all"),
        ML_RESTART,
        base._replace(prior="directional", prior_strength=2.0, labels="none"),
    ):
        state = planner.init(9, learning.start(dtype))._replace(params=model.default_params(dtype))
        state = state._replace(counts=jnp.asarray(random_counts(rng, 9, 4), dtype))
        moved = np.arange(9) % 3 == 0
        counts = model.update_counts(state.counts, 0, moved)
        new = planner.update(state, 0, moved, learning=learning)
        want, info = em.fit(
            counts, state.params if learning.warm_start else state.em_start, prior=learning.beta_prior(dtype),
            num_iters=learning.iterations, tol=learning.tol, method=learning.method,
            pi_update=learning.pi_update, labels=learning.labels, return_info=True,
        )  # fmt: skip
        # The prior is a constant of the update's program and an argument of em.fit's: XLA's constant
        # folding may change the last bits, and so the step at which a fit first moves less than tol.
        # A fit stopped there is within about tol / (1 - rate) of its fixed point (EM's rate on these
        # states is at most about 0.98): the two agree to that precision.
        close = dict(rtol=1e-5, atol=50 * learning.tol)
        np.testing.assert_allclose(np.asarray(new.params.theta), np.asarray(want.theta), **close)
        np.testing.assert_allclose(np.asarray(new.params.pi), np.asarray(want.pi), **close)
        assert abs(int(new.fit.em_steps) - int(info.em_steps)) <= 3  # at most one SQUAREM cycle apart
        assert bool(new.fit.converged) == bool(info.converged)


def test_batched_update_does_not_depend_on_the_em_implementation(rng):
    """``update_traced`` batched by vmap (the study's way) with the default compacted refit against
    the dense refit of the code before issue 36: the same counts and pushes, estimates within the
    refit's precision (float32 sums in another order), the compacted batch as each trial alone."""
    from oracles import random_counts

    dtype = jnp.result_type(float)
    K, trials = 10, 6
    counts = jnp.asarray(np.stack([random_counts(rng, K, 1 + 2 * b) for b in range(trials)]), dtype)
    state = jax.vmap(lambda c: planner.init(K)._replace(counts=c))(counts)
    pushed = jnp.asarray(rng.integers(0, K, trials), jnp.int32)
    moved = jnp.asarray(rng.random((trials, K)) < 0.4)

    def update(implementation):
        one = lambda s, v, o: planner.update_traced(s, v, o, em_implementation=implementation)  # noqa: E731
        return jax.jit(jax.vmap(one))(state, pushed, moved)

    dense, compact = update("dense"), update("compact")
    np.testing.assert_array_equal(np.asarray(compact.counts), np.asarray(dense.counts))
    close = dict(rtol=1e-5, atol=50 * Learning().tol)
    np.testing.assert_allclose(np.asarray(compact.params.theta), np.asarray(dense.params.theta), **close)
    np.testing.assert_allclose(np.asarray(compact.params.pi), np.asarray(dense.params.pi), **close)
    # float32: the sums' order moves a stopping decision now and then (a cycle or two), not the estimate.
    np.testing.assert_array_equal(np.asarray(compact.fit.converged), np.asarray(dense.fit.converged))
    for b in range(trials):
        one = jax.tree_util.tree_map(lambda x, b=b: x[b], state)
        alone = jax.jit(planner.update_traced)(one, pushed[b], moved[b])
        np.testing.assert_allclose(
            np.asarray(alone.params.theta), np.asarray(compact.params.theta[b]), **close
        )
        np.testing.assert_allclose(np.asarray(alone.params.pi), np.asarray(compact.params.pi[b]), **close)
