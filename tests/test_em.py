"""EM: monotone likelihood, parameter recovery, fixed points, MAP, label convention."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from oracles import random_counts, random_params

from miil_jax import em, model
from miil_jax.model import Params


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


def test_zero_counts_keep_parameters():
    start = model.default_params()
    fitted = em.fit(model.empty_counts(5), start)
    np.testing.assert_allclose(fitted.theta, start.theta)
    np.testing.assert_allclose(fitted.pi, start.pi)


def test_label_convention_enforced(rng):
    """Starting from swapped labels, EM returns theta[1, 0] > theta[0, 0]."""
    truth = Params(np.array([[0.1, 0.1], [0.9, 0.8]], np.float32), np.float32(0.3))
    counts, _ = simulate_counts(rng, 40, truth)
    swapped = Params(np.array([[0.8, 0.7], [0.2, 0.2]], np.float32), np.float32(0.6))
    fitted = em.fit(counts, swapped, num_iters=300)
    assert float(fitted.theta[1, 0]) > float(fitted.theta[0, 0])
    np.testing.assert_allclose(fitted.theta, truth.theta, atol=0.03)


def test_boundary_absorbs_ml_but_not_map(rng):
    """theta[0, 0] = 0 is a fixed point of ML-EM on any data (an edge that co-moved once
    gets q = 1 and no weight in the h = 0 sums): the trap the planner's cold start avoids.
    The MAP update leaves it."""
    truth = Params(np.array([[0.1, 0.1], [0.9, 0.8]], np.float32), np.float32(0.3))
    counts, _ = simulate_counts(rng, 20, truth, pushes=5, others=5)
    trapped = Params(np.array([[0.0, 0.1], [0.5, 0.5]], np.float32), np.float32(0.5))
    ml = em.fit(counts, trapped, num_iters=200)
    mp = em.fit(counts, trapped, prior=em.default_prior(), num_iters=200)
    assert float(ml.theta[0, 0]) == 0.0
    assert 0.02 < float(mp.theta[0, 0]) < 0.3
    assert np.all((np.asarray(mp.theta) > 0) & (np.asarray(mp.theta) < 1))


def test_map_with_flat_prior_equals_ml(rng):
    counts = random_counts(rng, 10)
    flat = em.BetaPrior(np.ones((2, 2)), np.ones((2, 2)), np.float32(1), np.float32(1))
    a, b = em.fit(counts, prior=flat), em.fit(counts)
    np.testing.assert_allclose(a.theta, b.theta, atol=1e-6)


def test_fit_is_vmappable(rng):
    counts = jnp.asarray(np.stack([random_counts(rng, 6) for _ in range(3)]))
    batched = jax.vmap(lambda c: em.fit(c))(counts)
    for b in range(3):
        one = em.fit(counts[b])
        np.testing.assert_allclose(batched.theta[b], one.theta, atol=1e-6)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"num_iters": -1}, "num_iters"),
        ({"tol": -1.0}, "tol"),
        ({"prior": (1, 2)}, "BetaPrior"),
        ({"prior": em.BetaPrior(np.ones((2, 2)) * 0.5, np.ones((2, 2)), 1.0, 1.0)}, ">= 1"),
    ],
)
def test_fit_rejects_bad_options(kwargs, message):
    with pytest.raises(ValueError, match=message):
        em.fit(model.empty_counts(3), **kwargs)


@pytest.mark.parametrize("theta", [[[0.0, 0.0], [1.0, 1.0]], [[0.5, 0.5], [0.5, 0.5]]])
def test_fit_finite_at_extremes(rng, theta):
    start = Params(np.array(theta, np.float32), np.float32(0.5))
    for counts in (model.empty_counts(5), random_counts(rng, 5, 10**6)):
        fitted = em.fit(counts, start)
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
