"""Counts and edge posterior against the plain-Python oracle, edge values, input checks."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from oracles import loop_edge_posterior, loop_update_counts, random_counts, random_params

from miil_jax import model
from miil_jax.model import Params


@pytest.mark.parametrize("K", [2, 3, 5, 8, 12])
def test_update_counts_matches_loop(rng, K):
    counts = random_counts(rng, K)
    for _ in range(4):
        pushed = int(rng.integers(K))
        moved = rng.random(K) < 0.5
        expected = loop_update_counts(counts, pushed, moved)
        got = np.asarray(model.update_counts(counts, pushed, moved))
        np.testing.assert_array_equal(got, expected)
        counts = expected.astype(np.float32)


def test_update_counts_pushed_did_not_move():
    moved = np.array([False, True, True, False])
    c = np.asarray(model.update_counts(model.empty_counts(4), 0, moved))
    assert c[0, :, :2].sum() == 0  # pushed segment still: its edges get no N, n
    assert c[1, 2].tolist() == [0, 0, 1, 1] and c[1, 3].tolist() == [0, 0, 0, 1]
    assert c[0, 1, 2:].tolist() == [0, 0]  # pairs with the pushed segment never get M


@pytest.mark.parametrize("K", [2, 4, 7, 12])
def test_edge_posterior_matches_loop(rng, K):
    counts = random_counts(rng, K)
    params = random_params(rng)
    q = np.asarray(model.edge_posterior(counts, params))
    np.testing.assert_allclose(q, loop_edge_posterior(counts, params), rtol=2e-5, atol=1e-6)
    np.testing.assert_array_equal(np.diag(q), 1.0)
    np.testing.assert_array_equal(q, q.T)


@pytest.mark.parametrize(
    "theta",
    [[[0.0, 0.0], [1.0, 1.0]], [[0.0, 1.0], [1.0, 0.0]], [[0.5, 0.5], [0.5, 0.5]], [[1.0, 1.0], [1.0, 1.0]]],
)
@pytest.mark.parametrize("pi", [0.0, 0.3, 1.0])
def test_posterior_finite_at_extreme_probabilities(rng, theta, pi):
    params = Params(np.array(theta, np.float32), np.float32(pi))
    for counts in (model.empty_counts(5), random_counts(rng, 5), random_counts(rng, 5, 10**6)):
        q = np.asarray(model.edge_posterior(counts, params))
        assert np.all(np.isfinite(q)) and np.all((q >= 0) & (q <= 1))
    q0 = np.asarray(model.edge_posterior(model.empty_counts(3), params))
    np.testing.assert_allclose(q0[0, 1], pi, atol=1e-30)  # zero counts: the prior (floored at tiny)


def test_posterior_large_counts_finite(rng):
    counts = random_counts(rng, 6, 10**6)
    q = np.asarray(model.edge_posterior(counts, random_params(rng)))
    assert np.all(np.isfinite(q))


def test_average_edge_error():
    labels = jnp.array([0, 0, 1])
    g = model.same_object(labels)
    q = jnp.array([[1, 0.75, 0.5], [0.75, 1, 0.0], [0.5, 0.0, 1]])
    assert float(model.average_edge_error(q, g)) == pytest.approx((0.25 + 0.5 + 0.0) / 3)
    valid = jnp.array([True, True, False])
    assert float(model.average_edge_error(q, g, valid)) == pytest.approx(0.25)


def _good():
    return model.empty_counts(4), model.default_params()


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda c: c.at[0, 1, 1].set(-1.0).at[1, 0, 1].set(-1.0), "non-negative"),
        (lambda c: c.at[0, 1, 1].set(1.5).at[1, 0, 1].set(1.5), "whole numbers"),
        (lambda c: c.at[0, 1, 0].set(3.0).at[1, 0, 0].set(3.0), "n > N"),
        (lambda c: c.at[0, 1, 2].set(3.0).at[1, 0, 2].set(3.0), "m > M"),
        (lambda c: c.at[0, 1, 1].set(2.0), "symmetric"),
        (lambda c: c.at[0, 1, 1].set(jnp.nan), "NaN"),
        (lambda c: c[:, :3], "shape"),
        (lambda c: c[..., :3], "shape"),
        (lambda c: c[:1, :1], "K >= 2"),
    ],
)
def test_bad_counts_raise(mutate, message):
    counts, params = _good()
    from miil_jax import em, infogain

    bad = mutate(counts)
    for fn in (
        lambda: model.edge_posterior(bad, params),
        lambda: infogain.expected_info_gain(bad, params),
        lambda: em.fit(bad),
    ):
        with pytest.raises(ValueError, match=message):
            fn()


@pytest.mark.parametrize(
    "params, message",
    [
        (Params(np.array([[0.2, 0.2], [1.2, 0.8]]), 0.5), r"\[0, 1\]"),
        (Params(np.array([[0.2, 0.2], [0.8, 0.8]]), -0.1), r"\[0, 1\]"),
        (Params(np.array([[0.2, np.nan], [0.8, 0.8]]), 0.5), "NaN"),
        (Params(np.array([[0.2, 0.2], [0.8, 0.8]]), np.nan), "NaN"),
        (Params(np.array([0.2, 0.8]), 0.5), "shape"),
        ((0.2, 0.5), "Params"),
    ],
)
def test_bad_params_raise(params, message):
    from miil_jax import infogain

    counts = model.empty_counts(4)
    with pytest.raises(ValueError, match=message):
        model.edge_posterior(counts, params)
    with pytest.raises(ValueError, match=message):
        infogain.expected_info_gain(counts, params)


@pytest.mark.parametrize(
    "pushed, moved, message",
    [
        (4, np.zeros(4, bool), "out of range"),
        (-1, np.zeros(4, bool), "out of range"),
        (1.5, np.zeros(4, bool), "integer"),
        (np.array([1, 2]), np.zeros(4, bool), "scalar"),
        (1, np.zeros(3, bool), "shape"),
        (1, np.array([0, 2, 0, 1]), "boolean"),
    ],
)
def test_bad_update_raises(pushed, moved, message):
    with pytest.raises(ValueError, match=message):
        model.update_counts(model.empty_counts(4), pushed, moved)


def test_empty_counts_rejects_small_k():
    with pytest.raises(ValueError, match="K must be"):
        model.empty_counts(1)
    assert model.empty_counts(3).shape == (3, 3, 4)


def test_update_counts_under_jit_and_vmap(rng):
    counts = jnp.asarray(random_counts(rng, 5))
    pushed = jnp.array([0, 3, 4])
    moved = jnp.asarray(rng.random((3, 5)) < 0.5)
    batched = jax.vmap(model.update_counts, in_axes=(None, 0, 0))(counts, pushed, moved)
    for b in range(3):
        np.testing.assert_array_equal(
            batched[b], loop_update_counts(counts, int(pushed[b]), np.asarray(moved[b]))
        )


@pytest.mark.parametrize("dtype", [jnp.float16, jnp.bfloat16])
def test_update_counts_refuses_counts_narrower_than_float32(dtype):
    """float16 holds whole numbers exactly only up to 2048 (bfloat16: 256): a count there
    would silently stop growing, so such counts are refused, naming the dtype."""
    counts = jnp.zeros((3, 3, 4), dtype)
    with pytest.raises(ValueError, match=f"counts has dtype {jnp.dtype(dtype).name}.*float32 or float64"):
        model.update_counts(counts, 0, np.ones(3, bool))


def test_update_counts_refuses_a_count_at_the_exact_integer_limit():
    """float32 adds 1 to 2**24 - 1 exactly, but 2**24 + 1 rounds back to 2**24: at the limit the
    next action would not be counted, so it is refused (before, the count silently stayed)."""
    limit = 2**24
    below = np.zeros((3, 3, 4), np.float32)
    below[0, 1, 1] = below[1, 0, 1] = limit - 1
    grown = np.asarray(model.update_counts(jnp.asarray(below), 0, np.ones(3, bool)))
    assert grown[0, 1, 1] == limit and grown.dtype == np.float32
    with pytest.raises(ValueError, match=r"counts reach 16777216.*below 16777216 \(2\*\*24\).*float32"):
        model.update_counts(jnp.asarray(grown), 0, np.ones(3, bool))


def test_update_counts_converts_integer_counts_without_wrapping():
    """int64 counts were converted through int32 (2**40 became 0); now directly to the float dtype:
    refused at 2**24 in float32, exact in float64 (JAX_ENABLE_X64=1)."""
    counts = np.zeros((3, 3, 4), np.int64)
    counts[0, 1, 1] = counts[1, 0, 1] = 2**40
    if jax.config.jax_enable_x64:
        got = np.asarray(model.update_counts(counts, 0, np.ones(3, bool)))
        assert got.dtype == np.float64 and got[0, 1, 1] == 2**40 + 1
    else:
        with pytest.raises(ValueError, match="counts reach"):
            model.update_counts(counts, 0, np.ones(3, bool))


@pytest.mark.parametrize("pushed", [True, False, np.bool_(True), jnp.asarray(True)])
def test_update_counts_refuses_a_bool_index(pushed):
    """``True`` was read as segment 1."""
    with pytest.raises(ValueError, match="pushed must be an integer segment index, not a bool"):
        model.update_counts(model.empty_counts(4), pushed, np.ones(4, bool))


@pytest.mark.parametrize(
    "K, message", [(None, "K must be an integer"), (2.0, "K must be"), (True, "K must be")]
)
def test_empty_counts_names_k_for_wrong_types(K, message):
    with pytest.raises(ValueError, match=message):
        model.empty_counts(K)
