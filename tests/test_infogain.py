"""The closed-form expected information gain against enumeration, and the MC estimate; the fused
form (the default) against the term-by-term reference."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from oracles import loop_info_gain_enumerate, loop_info_gain_per_edge, random_counts, random_params

from miil_jax import infogain, model
from miil_jax.model import Params


@pytest.mark.parametrize("K", [2, 3, 5, 7])
def test_gain_matches_full_enumeration(rng, K):
    """Against all 2^(K-1) outcomes of every push, each through the loop count update."""
    counts = random_counts(rng, K, 6)
    params = random_params(rng)
    got = np.asarray(infogain.expected_info_gain(counts, params))
    np.testing.assert_allclose(got, loop_info_gain_enumerate(counts, params), rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize("K", [2, 9, 12])
def test_gain_matches_per_edge_loop(rng, K):
    counts = random_counts(rng, K)
    params = random_params(rng)
    got = np.asarray(infogain.expected_info_gain(counts, params))
    np.testing.assert_allclose(got, loop_info_gain_per_edge(counts, params), rtol=1e-4, atol=1e-6)


def test_gain_no_data_is_symmetric_and_positive():
    g = np.asarray(infogain.expected_info_gain(model.empty_counts(6), model.default_params()))
    assert np.all(g > 0)
    np.testing.assert_allclose(g, g[0], rtol=1e-5)


@pytest.mark.parametrize("theta", [[[0.0, 0.0], [1.0, 1.0]], [[0.0, 1.0], [1.0, 0.0]]])
def test_gain_finite_at_extremes(rng, theta):
    params = Params(np.array(theta, np.float32), np.float32(0.5))
    for counts in (model.empty_counts(5), random_counts(rng, 5), random_counts(rng, 5, 10**6)):
        g = np.asarray(infogain.expected_info_gain(counts, params))
        assert np.all(np.isfinite(g)) and np.all(g >= 0)


def test_mc_agrees_with_closed_form(rng):
    """Statistical test. 40 independent MC runs of 100 samples per candidate give a mean
    and its standard error; each of the 8 candidates must be within z = 4.5 standard
    errors (two-sided normal tail 6.8e-6 each, so a family-wise failure rate below 1e-4
    for a correct implementation). Keys are fixed, so the outcome is deterministic."""
    K, runs = 8, 40
    counts = random_counts(rng, K, 5)
    params = random_params(rng)
    exact = np.asarray(infogain.expected_info_gain(counts, params))
    keys = jax.random.split(jax.random.PRNGKey(7), runs)
    est = np.stack([np.asarray(infogain.expected_info_gain_mc(counts, params, k, 100)) for k in keys])
    mean, se = est.mean(0), est.std(0, ddof=1) / np.sqrt(runs)
    z = np.abs(mean - exact) / se
    assert np.all(z < 4.5), (z, mean, exact)
    # And the test has power: with se below 1% of the value, a 5% error in the closed
    # form would sit more than 5 standard errors away and fail the check above.
    assert np.all(se / exact < 0.01), se / exact


def test_gain_checks_precision():
    with pytest.raises(ValueError, match="precision"):
        infogain.expected_info_gain(model.empty_counts(3), model.default_params(), precision="fp8")


def test_mc_checks_arguments():
    with pytest.raises(ValueError, match="num_samples"):
        infogain.expected_info_gain_mc(
            model.empty_counts(3), model.default_params(), jax.random.PRNGKey(0), 0
        )


def test_gain_vmap_matches_loop(rng):
    counts = jnp.asarray(np.stack([random_counts(rng, 6) for _ in range(3)]))
    params = random_params(rng)
    batched = jax.jit(jax.vmap(infogain.expected_info_gain, in_axes=(0, None)))(counts, params)
    for b in range(3):
        np.testing.assert_allclose(batched[b], infogain.expected_info_gain(counts[b], params), rtol=1e-6)


def test_gain_does_not_recompile(rng, traced_at_most):
    traced_at_most(infogain, "expected_info_gain_traced", 1)
    infogain.expected_info_gain(random_counts(rng, 11), random_params(rng))  # K = 11: no other test's shape
    infogain.expected_info_gain(random_counts(rng, 11), random_params(rng))
    infogain.expected_info_gain(np.asarray(random_counts(rng, 11), np.float64), random_params(rng))


def test_gain_compile_count_check_can_fail(rng, traced_at_most):
    """The check above is not vacuous: a second shape is a second trace, and it is caught."""
    traced_at_most(infogain, "expected_info_gain_traced", 1)
    infogain.expected_info_gain(random_counts(rng, 13), random_params(rng))
    with pytest.raises(AssertionError, match="traced"):
        infogain.expected_info_gain(random_counts(rng, 14), random_params(rng))


@pytest.mark.parametrize("key", [None, 0, np.zeros(2, np.int32), jax.random.split(jax.random.key(0), 2)])
def test_mc_requires_a_key(key):
    """``key=None`` or ``0`` failed deep inside jax.random; now a ValueError names ``key``."""
    with pytest.raises(ValueError, match="key"):
        infogain.expected_info_gain_mc(model.empty_counts(3), model.default_params(), key, 2)


def test_mc_accepts_typed_and_legacy_keys():
    counts, params = model.empty_counts(3), model.default_params()
    typed = infogain.expected_info_gain_mc(counts, params, jax.random.key(0), 2)
    legacy = infogain.expected_info_gain_mc(counts, params, jax.random.PRNGKey(0), 2)
    assert typed.shape == legacy.shape == (3,)
    np.testing.assert_array_equal(typed, legacy)  # the same key data


@pytest.fixture
def x64():
    """float64 for the test, restored after it."""
    old = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", True)
    try:
        yield
    finally:
        jax.config.update("jax_enable_x64", old)


EXTREME_THETAS = [
    [[0.0, 0.0], [1.0, 1.0]],
    [[0.0, 1.0], [1.0, 0.0]],
    [[0.5, 0.5], [0.5, 0.5]],
    [[1e-12, 0.3], [0.4, 1.0]],
]


def _inputs(rng, dtype):
    """(counts, params) pairs: random K, counts small to 10**6, random and extreme parameters."""
    for K in (2, 3, 9, 30):
        for max_count in (1, 12, 10**6):
            p = random_params(rng)
            yield (
                random_counts(rng, K, max_count).astype(dtype),
                Params(np.asarray(p.theta, dtype), dtype(p.pi)),
            )
    for theta in EXTREME_THETAS:
        for counts in (np.zeros((5, 5, 4)), random_counts(rng, 5), random_counts(rng, 5, 10**6)):
            for pi in (0.5, 1e-9, 1.0):
                yield counts.astype(dtype), Params(np.array(theta, dtype), dtype(pi))


def test_fused_gain_equals_the_reference_in_float64(x64, rng):
    worst = 0.0
    for counts, params in _inputs(rng, np.float64):
        fused = np.asarray(infogain.expected_info_gain(counts, params))
        ref = np.asarray(infogain.expected_info_gain(counts, params, method="reference"))
        assert fused.dtype == np.float64
        np.testing.assert_allclose(fused, ref, rtol=1e-10, atol=1e-15)  # KL: second order, cancels
        worst = max(worst, float(np.max(np.abs(fused - ref) / np.maximum(np.abs(ref), 1e-300))))
    assert worst > 0  # the two forms are computed differently (not one function twice)


def test_fused_gain_equals_the_reference_in_float32(rng):
    for counts, params in _inputs(rng, np.float32):
        fused = np.asarray(infogain.expected_info_gain(counts, params))
        ref = np.asarray(infogain.expected_info_gain(counts, params, method="reference"))
        np.testing.assert_allclose(fused, ref, rtol=2e-5, atol=1e-6)
        assert np.all(np.isfinite(fused)) and np.all(fused >= 0)


def test_held_terms_give_the_fused_gain_bit_for_bit(rng, monkeypatch):
    """The CPU's large-K path (`infogain._held`, from `_HOLD_FROM` segments) changes where terms
    are computed, not what: forced at K = 40, the same numbers as without it; at K = 800, where it
    is on by default, the reference form's to rounding."""
    counts, params = random_counts(rng, 40, 12), random_params(rng)
    plain = np.asarray(jax.jit(infogain.expected_info_gain_traced)(counts, params))
    monkeypatch.setattr(infogain, "_HOLD_FROM", 0)
    held = np.asarray(jax.jit(infogain.expected_info_gain_traced)(counts, params))
    np.testing.assert_array_equal(held, plain)
    monkeypatch.undo()
    big_counts, big_params = random_counts(rng, 800, 10), random_params(rng)
    fused = np.asarray(infogain.expected_info_gain(big_counts, big_params))
    ref = np.asarray(infogain.expected_info_gain(big_counts, big_params, method="reference"))
    np.testing.assert_allclose(fused, ref, rtol=2e-5, atol=1e-6)


@pytest.mark.parametrize("method", infogain.METHODS)
def test_both_forms_match_full_enumeration(rng, method):
    counts, params = random_counts(rng, 6, 6), random_params(rng)
    got = np.asarray(infogain.expected_info_gain(counts, params, method=method))
    np.testing.assert_allclose(got, loop_info_gain_enumerate(counts, params), rtol=1e-4, atol=1e-6)


def test_gain_checks_method():
    with pytest.raises(ValueError, match="method must be one of"):
        infogain.expected_info_gain(model.empty_counts(3), model.default_params(), method="fast")
