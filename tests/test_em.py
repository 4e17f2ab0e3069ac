"""EM: monotone likelihood, parameter recovery, fixed points, MAP, label convention; SQUAREM
against plain EM (its oracle)."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from oracles import random_counts, random_params

from miil_jax import em, em_loops, model, planner
from miil_jax.learning import ML_RESTART, Learning
from miil_jax.model import Params
from sims import abstract


def simulate_counts(rng, K, params, pushes=20, others=20):
    """Counts drawn edge by edge from the edge-independent model with known parameters."""
    theta = np.asarray(params.theta, float)
    c = np.zeros((K, K, 4))
    g = np.zeros((K, K), bool)
    for i in range(K):
        for j in range(i + 1, K):
            h = int(rng.random() < float(params.pi))
            N, M = rng.poisson(pushes), rng.poisson(others)
            c[i, j] = c[j, i] = (rng.binomial(N, theta[h, 0]), N, rng.binomial(M, theta[h, 1]), M)
            g[i, j] = g[j, i] = h
    return c.astype(np.float32), g


def test_log_likelihood_never_decreases(rng):
    for _ in range(3):
        truth = random_params(rng)
        counts, _ = simulate_counts(rng, 15, truth, pushes=3, others=3)
        params = random_params(rng)
        lls = [float(em.log_likelihood(jnp.asarray(counts), params))]
        step = jax.jit(em.em_step)
        for _ in range(40):
            params = step(jnp.asarray(counts), params)
            lls.append(float(em.log_likelihood(jnp.asarray(counts), params)))
        diffs = np.diff(lls)
        assert np.all(diffs >= -1e-4 * np.abs(lls[1:])), diffs.min()
        assert lls[-1] > lls[0]


def test_recovers_parameters_from_large_data(rng):
    truth = Params(np.array([[0.1, 0.15], [0.85, 0.7]], np.float32), np.float32(0.2))
    counts, _ = simulate_counts(rng, 150, truth)
    fitted = em.fit(counts, num_iters=500, tol=1e-7)
    np.testing.assert_allclose(fitted.theta, truth.theta, atol=0.01)
    assert float(fitted.pi) == pytest.approx(float(truth.pi), abs=0.01)


def test_fixed_point_is_fixed(rng):
    counts, _ = simulate_counts(rng, 20, random_params(rng), pushes=4, others=4)
    fitted = em.fit(counts, num_iters=5000, tol=0.0)
    again = em.em_step(jnp.asarray(counts), fitted)
    np.testing.assert_allclose(again.theta, fitted.theta, atol=1e-5)
    np.testing.assert_allclose(again.pi, fitted.pi, atol=1e-5)
    refit = em.fit(counts, fitted)
    np.testing.assert_allclose(refit.theta, fitted.theta, atol=1e-5)


def sparse_counts(rng, K=24, touched=4):
    """Counts on the edges of ``touched`` segments only, as after a few pushes: most edges have no
    data (``N = M = 0``)."""
    counts, _ = simulate_counts(rng, K, random_params(rng), pushes=3, others=3)
    seen = np.zeros((K, K), bool)
    seen[:touched] = seen[:, :touched] = True
    return np.where(seen[..., None], counts, 0.0)


@pytest.mark.parametrize("prior", [None, em.default_prior()], ids=["ml", "map"])
def test_pi_from_observed_edges_has_the_same_fixed_point_sooner(x64, rng, prior):
    """An edge without data has q = pi, so pi's M-step over every edge (the paper's) only mixes in
    the previous pi by the share of such edges: the fixed point is the one of pi over the edges with
    data, reached far sooner (docs/model.md, section 4)."""
    for _ in range(3):
        counts = jnp.asarray(sparse_counts(rng))
        start = random_params(rng)
        fits = {
            rule: em.fit(
                counts, start, prior=prior, num_iters=100_000, tol=1e-12, pi_update=rule, return_info=True
            )
            for rule in em.PI_UPDATES
        }
        (slow, slow_info), (fast, fast_info) = fits["all"], fits["observed"]
        assert bool(slow_info.converged) and bool(fast_info.converged)
        np.testing.assert_allclose(fast.theta, slow.theta, atol=1e-7)
        np.testing.assert_allclose(fast.pi, slow.pi, atol=1e-7)
        assert int(fast_info.em_steps) * 1.5 < int(slow_info.em_steps), (fast_info, slow_info)


def test_log_likelihood_never_decreases_with_pi_from_observed_edges(rng):
    """The observed-edge M-step is EM on the same objective (the unobserved edges add log 1 = 0)."""
    step = jax.jit(lambda c, p: em.em_step(c, p, pi_update="observed"))
    for _ in range(3):
        counts = jnp.asarray(sparse_counts(rng).astype(np.float32))
        params = random_params(rng)
        lls = [float(em.log_likelihood(counts, params))]
        for _ in range(40):
            params = step(counts, params)
            lls.append(float(em.log_likelihood(counts, params)))
        assert np.all(np.diff(lls) >= -1e-4 * np.abs(lls[1:])), np.diff(lls).min()


def test_labels_none_leaves_a_switched_estimate(rng):
    """``labels="none"``: an M-step that puts theta[1, 0] below theta[0, 0] is kept as it is;
    ``"relabel"`` swaps theta's rows and pi for 1 - pi (the same likelihood)."""
    truth = Params(np.array([[0.1, 0.1], [0.9, 0.9]], np.float32), np.float32(0.3))
    counts, g = simulate_counts(rng, 12, truth)
    q = jnp.asarray(1.0 - g, jnp.float32)  # the labels inverted: h = 1 gets the different-object pairs
    kept = em.m_step(jnp.asarray(counts), q, model.default_params(), labels="none")
    swapped = em.m_step(jnp.asarray(counts), q, model.default_params(), labels="relabel")
    assert float(kept.theta[1, 0]) < float(kept.theta[0, 0])
    np.testing.assert_allclose(swapped.theta, kept.theta[::-1], rtol=1e-6)
    assert float(swapped.pi) == pytest.approx(1 - float(kept.pi), abs=1e-6)


@pytest.mark.parametrize("method", em.METHODS)
def test_zero_counts_keep_parameters(method):
    start = model.default_params()
    fitted = em.fit(model.empty_counts(5), start, method=method)
    np.testing.assert_allclose(fitted.theta, start.theta)
    np.testing.assert_allclose(fitted.pi, start.pi)


@pytest.mark.parametrize("method", em.METHODS)
def test_label_convention_enforced(rng, method):
    """Starting from swapped labels, EM returns theta[1, 0] > theta[0, 0]."""
    truth = Params(np.array([[0.1, 0.1], [0.9, 0.8]], np.float32), np.float32(0.3))
    counts, _ = simulate_counts(rng, 40, truth)
    swapped = Params(np.array([[0.8, 0.7], [0.2, 0.2]], np.float32), np.float32(0.6))
    fitted = em.fit(counts, swapped, num_iters=300, method=method)
    assert float(fitted.theta[1, 0]) > float(fitted.theta[0, 0])
    np.testing.assert_allclose(fitted.theta, truth.theta, atol=0.03)


@pytest.mark.parametrize("method", em.METHODS)
def test_boundary_absorbs_ml_but_not_map(rng, method):
    """theta[0, 0] = 0 is a fixed point of ML-EM on any data (an edge that co-moved once
    gets q = 1 and no weight in the h = 0 sums): the trap the planner's cold start avoids.
    The MAP update leaves it."""
    truth = Params(np.array([[0.1, 0.1], [0.9, 0.8]], np.float32), np.float32(0.3))
    counts, _ = simulate_counts(rng, 20, truth, pushes=5, others=5)
    trapped = Params(np.array([[0.0, 0.1], [0.5, 0.5]], np.float32), np.float32(0.5))
    ml = em.fit(counts, trapped, num_iters=200, method=method)
    mp = em.fit(counts, trapped, prior=em.default_prior(), num_iters=200, method=method)
    assert float(ml.theta[0, 0]) == 0.0
    assert 0.02 < float(mp.theta[0, 0]) < 0.3
    assert np.all((np.asarray(mp.theta) > 0) & (np.asarray(mp.theta) < 1))


@pytest.mark.parametrize("method", em.METHODS)
def test_map_with_flat_prior_equals_ml(rng, method):
    counts = random_counts(rng, 10)
    flat = em.BetaPrior(np.ones((2, 2)), np.ones((2, 2)), np.float32(1), np.float32(1))
    a, b = em.fit(counts, prior=flat, method=method), em.fit(counts, method=method)
    np.testing.assert_allclose(a.theta, b.theta, atol=1e-6)


@pytest.mark.parametrize("method", em.METHODS)
def test_fit_is_vmappable(rng, method):
    counts = jnp.asarray(np.stack([random_counts(rng, 6) for _ in range(3)]))
    batched = jax.vmap(lambda c: em.fit(c, method=method))(counts)
    for b in range(3):
        one = em.fit(counts[b], method=method)
        np.testing.assert_allclose(batched.theta[b], one.theta, atol=1e-6)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"num_iters": -1}, "num_iters"),
        ({"tol": -1.0}, "tol"),
        ({"prior": (1, 2)}, "BetaPrior"),
        ({"prior": em.BetaPrior(np.ones((2, 2)) * 0.5, np.ones((2, 2)), 1.0, 1.0)}, ">= 1"),
        ({"method": "newton"}, "method must be one of"),
        ({"method": None}, "method must be one of"),
    ],
)
def test_fit_rejects_bad_options(kwargs, message):
    with pytest.raises(ValueError, match=message):
        em.fit(model.empty_counts(3), **kwargs)


@pytest.mark.parametrize("theta", [[[0.0, 0.0], [1.0, 1.0]], [[0.5, 0.5], [0.5, 0.5]]])
@pytest.mark.parametrize("method", em.METHODS)
def test_fit_finite_at_extremes(rng, theta, method):
    start = Params(np.array(theta, np.float32), np.float32(0.5))
    for counts in (model.empty_counts(5), random_counts(rng, 5, 10**6)):
        fitted = em.fit(counts, start, method=method)
        assert np.all(np.isfinite(np.asarray(fitted.theta))) and np.isfinite(float(fitted.pi))
        assert np.isfinite(float(em.log_likelihood(jnp.asarray(counts), fitted)))


@pytest.mark.parametrize(
    "field, value, message",
    [
        ("theta_a", np.full((2, 2), np.inf), "prior.theta_a must be finite"),
        ("theta_b", np.array([[2.0, np.inf], [2.0, 2.0]]), "prior.theta_b must be finite"),
        ("pi_a", np.inf, "prior.pi_a must be finite"),
        ("pi_b", np.nan, "prior.pi_b must be finite"),
        ("pi_b", 1e38, "prior.pi_b must be at most"),
        ("theta_a", np.full((2, 2), "a"), "prior.theta_a must be a real"),
    ],
)
def test_fit_refuses_non_finite_prior(field, value, message):
    """An infinite pseudo-count gave inf / inf = NaN parameters."""
    prior = em.default_prior()._replace(**{field: value})
    with pytest.raises(ValueError, match=message):
        em.fit(model.empty_counts(3), prior=prior)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"num_iters": 2.5}, "num_iters must be an integer >= 0"),
        ({"num_iters": True}, "num_iters must be an integer"),
        ({"num_iters": None}, "num_iters must be an integer"),
        ({"tol": np.nan}, "tol must be a finite number >= 0"),
        ({"tol": np.inf}, "tol must be a finite number >= 0"),
        ({"tol": "small"}, "tol must be a real"),
        ({"tol": np.zeros(2)}, "tol must be a scalar"),
    ],
)
def test_fit_rejects_bad_option_types(kwargs, message):
    with pytest.raises(ValueError, match=message):
        em.fit(model.empty_counts(3), **kwargs)


# ----------------------------------------------------------------------------- SQUAREM vs plain EM


@pytest.fixture
def x64():
    """float64 for the test, restored after it."""
    old = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", True)
    try:
        yield
    finally:
        jax.config.update("jax_enable_x64", old)


@functools.cache
def study_states(K=16, objects=3, trials=6, actions=10, seed=0):
    """``(2 trials actions, K, K, 4)`` float32 counts after every action of a short abstract study
    (informed and random, ML-EM planner, flips 0.1), the counts the study refits after each action."""
    key_scenes, key_actions = jax.random.split(jax.random.PRNGKey(seed))
    labels = jax.vmap(lambda k: abstract.sample_scene(k, objects, K))(jax.random.split(key_scenes, trials))
    out = []
    for policy in planner.POLICIES:

        def step(state, labels, key, policy=policy):
            k_select, k_noise = jax.random.split(key)
            v = planner.select_traced(state, k_select, None, policy)
            moved = abstract.simulate_push(k_noise, labels, v, 0.1)
            return planner.update_traced(state, v, moved, learning=ML_RESTART)

        step = jax.jit(jax.vmap(step))
        states = jax.vmap(lambda _: planner.init(K, ML_RESTART.start()))(jnp.arange(trials))
        for t in range(actions):
            states = step(states, labels, jax.random.split(jax.random.fold_in(key_actions, t), trials))
            out.append(np.asarray(states.counts))
    return np.concatenate(out)


def _batched_fit(counts, prior, num_iters, tol, method):
    start = model.default_params(counts.dtype)
    fit = jax.jit(
        jax.vmap(lambda c: em.fit_info_traced(c, start, prior, num_iters, jnp.asarray(tol, c.dtype), method))
    )
    return fit(counts)


def _objective(counts, params, prior):
    ll = jax.vmap(em.log_likelihood)(counts, params)
    return np.asarray(ll + jax.vmap(lambda p: em.log_prior(p, prior))(params))


def _vector(p):
    return np.concatenate([np.asarray(p.theta).reshape(-1, 4), np.asarray(p.pi).reshape(-1, 1)], 1)


def check_squarem_against_plain(counts, prior):
    """SQUAREM (to tol 1e-10) against 1,000 plain EM steps from the same start, float64: an objective
    at least as high everywhere; parameters within 1e-5 wherever those steps reached the fixed point
    (one more step moves nothing by more than 1e-10). Returns (where plain converged, EM steps of
    each)."""
    plain, _ = _batched_fit(counts, prior, 1000, 0.0, "plain")
    new, info = _batched_fit(counts, prior, 1000, 1e-10, "squarem")
    again = jax.vmap(lambda c, p: em.em_step(c, p, prior))(counts, plain)
    at_fixed_point = np.abs(_vector(again) - _vector(plain)).max(1) <= 1e-10
    f_plain, f_new = _objective(counts, plain, prior), _objective(counts, new, prior)
    assert np.all(f_new >= f_plain - 1e-9 * np.abs(f_plain)), (f_new - f_plain).min()
    distance = np.abs(_vector(new) - _vector(plain)).max(1)
    apart = at_fixed_point & (distance > 1e-5)
    # A few states have a ridge of maximisers (few counts): the objective along the segment between the
    # two fits is flat to float64 rounding, both are fixed points, and they differ by up to ~1e-4.
    # Allowed only as that, and rarely.
    mid = jax.tree_util.tree_map(lambda a, b: (a + b) / 2, plain, new)
    flat = np.abs(_objective(counts, mid, prior) - f_plain) <= 1e-12 * np.abs(f_plain)
    assert np.all(flat[apart]) and apart.sum() <= 0.05 * at_fixed_point.sum(), (distance[apart], flat[apart])
    assert np.all(np.asarray(info.converged)[at_fixed_point])
    return at_fixed_point, np.asarray(info.em_steps)


@pytest.mark.parametrize("prior", [None, em.default_prior()], ids=["ml", "map"])
def test_squarem_reaches_plain_em_on_the_study_states(x64, prior):
    """On the counts of a short simulated study (the states the planner refits after every push)."""
    counts = jnp.asarray(study_states(), jnp.float64)
    if prior is not None:
        prior = em.BetaPrior(*(jnp.asarray(x, jnp.float64) for x in prior))
    at_fixed_point, steps = check_squarem_against_plain(counts, prior)
    assert at_fixed_point.mean() > 0.5, at_fixed_point.mean()  # the parameter check has cases to check
    plain, plain_info = _batched_fit(counts, prior, 1000, 1e-10, "plain")
    assert np.median(steps) < 0.5 * np.median(np.asarray(plain_info.em_steps))


def test_squarem_reaches_plain_em_on_model_counts(x64, rng):
    """On counts drawn from the model itself, where the fixed point is well determined."""
    truth = Params(np.array([[0.1, 0.15], [0.85, 0.7]]), 0.3)
    counts = jnp.asarray(np.stack([simulate_counts(rng, 12, truth, 4, 4)[0] for _ in range(8)]), jnp.float64)
    at_fixed_point, _ = check_squarem_against_plain(counts, None)
    assert at_fixed_point.all()


def test_map_em_without_relabelling_never_lowers_the_posterior(x64):
    """The default learning's EM step (directional prior, pi over the edges with data, no label
    rule) is EM for the log posterior: on the study states no step lowers it (float64, 40 plain
    steps from the default start). Unobserved edges add nothing to the likelihood, so pi's M-step
    over the observed edges is EM's own for that objective."""
    counts = jnp.asarray(study_states(), jnp.float64)
    learning = Learning()
    prior = learning.beta_prior(jnp.float64)
    params = jax.vmap(lambda _: learning.start(jnp.float64))(jnp.arange(counts.shape[0]))
    step = jax.jit(jax.vmap(lambda c, p: em.em_step(c, p, prior, "observed", "none")))
    before = _objective(counts, params, prior)
    for _ in range(40):
        params = step(counts, params)
        after = _objective(counts, params, prior)
        assert np.all(after >= before - 1e-10 * np.abs(before)), (after - before).min()
        before = after


def test_squarem_never_lowers_the_objective(x64):
    """After every cycle the log-likelihood is at least that after one plain EM step from the cycle's
    start: the safeguard falls back to plain EM where an extrapolation would lower it."""
    counts = jnp.asarray(study_states()[::4], jnp.float64)
    previous = _objective(counts, jax.vmap(lambda _: model.default_params(jnp.float64))(counts), None)
    for cycles in range(1, 12):
        fitted, info = _batched_fit(counts, None, 3 * cycles, 0.0, "squarem")
        now = _objective(counts, fitted, None)
        assert np.all(now >= previous - 1e-9 * np.abs(previous)), (cycles, (now - previous).min())
        iterations, converged = np.asarray(info.iterations), np.asarray(info.converged)
        assert np.all((iterations == cycles) | (converged & (iterations < cycles)))  # tol 0: exactly fixed
        previous = now


@pytest.mark.parametrize("num_iters", [0, 1, 2, 3, 4, 5, 7])
def test_squarem_takes_at_most_num_iters_em_steps(num_iters):
    counts = jnp.asarray(study_states()[-3:])
    _, plain = _batched_fit(counts, None, num_iters, 0.0, "plain")
    _, new = _batched_fit(counts, None, num_iters, 0.0, "squarem")
    np.testing.assert_array_equal(np.asarray(plain.em_steps), num_iters)
    np.testing.assert_array_equal(np.asarray(plain.iterations), num_iters)
    np.testing.assert_array_equal(np.asarray(new.em_steps), num_iters)  # tol 0: never converged early
    np.testing.assert_array_equal(np.asarray(new.iterations), -(-num_iters // 3))
    if num_iters in (1, 2):  # fewer than a cycle: plain EM's steps
        a, _ = _batched_fit(counts, None, num_iters, 0.0, "plain")
        b, _ = _batched_fit(counts, None, num_iters, 0.0, "squarem")
        np.testing.assert_array_equal(np.asarray(a.theta), np.asarray(b.theta))


@pytest.mark.parametrize("method", em.METHODS)
def test_each_trial_of_a_batch_stops_on_its_own(method):
    """A trial that converges at once keeps its result while a slow one of the same batch goes on:
    every trial's parameters and iterations under vmap are those of its fit alone."""
    dtype = jnp.result_type(float)  # one dtype for both paths (float64 in CI's x64 pass)
    states = jnp.asarray(study_states(), dtype)
    _, plain = _batched_fit(states, None, 100, 1e-6, "plain")
    slow = states[int(np.argmax(np.asarray(plain.iterations)))]
    batch = jnp.stack([model.empty_counts(16, dtype), slow])
    start = model.default_params(dtype)
    tol = jnp.asarray(1e-6, dtype)
    fitted, info = jax.vmap(lambda c: em.fit_info_traced(c, start, None, 100, tol, method))(batch)
    iterations = np.asarray(info.iterations)
    assert iterations[0] == 1 and iterations[1] > 3, iterations
    for b in range(2):
        one, one_info = em.fit(batch[b], start, method=method, return_info=True)
        np.testing.assert_allclose(fitted.theta[b], one.theta, rtol=1e-6, atol=1e-7)
        assert int(one_info.iterations) == iterations[b] and bool(one_info.converged) == bool(
            info.converged[b]
        )


def test_fit_info_of_plain_em_counts_its_steps():
    start = model.default_params()
    fitted, info = em.fit(model.empty_counts(4), start, return_info=True)
    assert (int(info.iterations), int(info.em_steps), bool(info.converged)) == (1, 1, True)
    counts = jnp.asarray(study_states()[-1])
    _, info = em.fit(counts, method="plain", num_iters=5, tol=0.0, return_info=True)
    assert (int(info.iterations), int(info.em_steps), bool(info.converged)) == (5, 5, False)


def _fit_by(implementation, counts, learning, dtype, tol=None):
    """The default learning's refit of every state of ``counts``, batched by ``vmap``."""
    prior, start = learning.beta_prior(dtype), learning.start(dtype)
    tol = jnp.asarray(learning.tol if tol is None else tol, dtype)

    def one(c):
        return em.fit_info_traced(
            c, start, prior, learning.iterations, tol, learning.method, learning.pi_update, learning.labels,
            implementation=implementation,
        )  # fmt: skip

    return jax.jit(jax.vmap(one))(jnp.asarray(counts, dtype))


@pytest.mark.parametrize("method", em.METHODS)
def test_implementations_take_the_same_steps(x64, method):
    """Compacted, edge-list and dense refits (the code before issue 36) of the study states agree in
    float64, where rounding does not move a stopping decision: the same EM steps and parameters within
    the tolerance (SQUAREM's extrapolation, up to 4^10 times a difference of iterates, carries the
    sums' rounding to about 1e-8)."""
    learning = Learning(method=method, tol=1e-8)
    counts = study_states()
    dense, dense_info = _fit_by("dense", counts, learning, jnp.float64)
    for implementation in ("edges", "compact"):
        fitted, info = _fit_by(implementation, counts, learning, jnp.float64)
        np.testing.assert_array_equal(np.asarray(info.em_steps), np.asarray(dense_info.em_steps))
        np.testing.assert_array_equal(np.asarray(info.converged), np.asarray(dense_info.converged))
        np.testing.assert_allclose(_vector(fitted), _vector(dense), rtol=0, atol=learning.tol)


def test_compacted_batch_equals_each_trial_alone(x64):
    """Under vmap the compacted fit gives every trial what its fit alone gives (no vmap), though the
    trials finish at different times (float64, the default learning)."""
    learning = Learning()
    counts = study_states()[::3]
    fitted, info = _fit_by("compact", counts, learning, jnp.float64)
    steps = np.asarray(info.em_steps)
    assert steps.max() >= 2.5 * np.median(steps), steps  # a batch whose slowest trial is far behind
    prior, start = learning.beta_prior(jnp.float64), learning.start(jnp.float64)
    one = jax.jit(
        lambda c: em.fit_info_traced(
            c, start, prior, 1000, jnp.asarray(2e-5, jnp.float64), "squarem", "observed", "none"
        )
    )
    for b in range(counts.shape[0]):
        alone, alone_info = one(jnp.asarray(counts[b], jnp.float64))
        assert int(alone_info.em_steps) == steps[b]
        np.testing.assert_allclose(_vector(alone)[0], _vector(fitted)[b], rtol=0, atol=1e-10)


def test_compacted_fit_runs_in_shrinking_batches():
    """The compacted fit of a batch of 100 runs its loop at widths 100, 10 and 1 (three loops in the
    program), the plainly batched one in one loop of 100."""
    assert em_loops.compaction_widths(100) == (100, 10, 1)
    assert em_loops.compaction_widths(1) == (1,)
    counts = jnp.zeros((100, 6, 6, 4))
    learning = Learning()
    prior, start = learning.beta_prior(), learning.start()

    def text(implementation):
        fit = jax.vmap(
            lambda c: em.fit_info_traced(
                c,
                start,
                prior,
                1000,
                jnp.asarray(2e-5),
                "squarem",
                "observed",
                "none",
                implementation=implementation,
            )
        )  # noqa: E501
        return jax.jit(fit).lower(counts).as_text()

    assert text("edges").count("stablehlo.while") == 1
    assert text("compact").count("stablehlo.while") == 3


def test_compacted_fit_with_batched_iterations_and_prior():
    """Per-trial ``num_iters`` (a sweep's cells) and a batched prior reach the compacted fit's trials:
    each trial as its fit alone."""
    counts = jnp.asarray(study_states()[-4:])
    num_iters = jnp.asarray([0, 1, 5, 1000], jnp.int32)
    prior = jax.tree_util.tree_map(lambda x: jnp.stack([x] * 4), Learning().beta_prior())
    start, tol = Learning().start(), jnp.asarray(2e-5)
    batched = jax.vmap(lambda c, n, p: em.fit_info_traced(c, start, p, n, tol, "squarem", "observed", "none"))
    fitted, info = batched(counts, num_iters, prior)
    np.testing.assert_array_equal(np.asarray(info.em_steps)[:3], [0, 1, 5])
    for b in range(4):
        alone, alone_info = em.fit_info_traced(
            counts[b], start, Learning().beta_prior(), num_iters[b], tol, "squarem", "observed", "none"
        )
        assert int(alone_info.em_steps) == int(info.em_steps[b])
        np.testing.assert_allclose(_vector(alone)[0], _vector(fitted)[b], rtol=1e-5, atol=1e-6)


def test_fit_does_not_recompile(traced_at_most):
    traced_at_most(em, "fit_info_traced", 1)
    counts = jnp.asarray(study_states()[-1][:13, :13])  # K = 13: no other test's shape
    em.fit(counts, prior=em.default_prior(), method="squarem", pi_update="observed", labels="none")
    em.fit(counts * 2, prior=em.default_prior(), method="squarem", pi_update="observed", labels="none")
    with pytest.raises(AssertionError, match="traced"):
        em.fit(
            counts[:12, :12], prior=em.default_prior(), method="squarem", pi_update="observed", labels="none"
        )
