"""Exact inference over set partitions against brute-force Python oracles (MODEL-NOTES section 6).

Oracles are plain float64 loops over partitions (generated recursively, independently
of the restricted-growth-string enumeration) and over outcomes, with their own count
update. The library runs in float32: marginals are compared with ``atol = 2e-5`` and
gains with ``rtol = 1e-4``. Justification: each partition's log weight is a sum of
non-positive terms (the shifted form in ``exact.py``), so its float32 relative error is
about ``E * 6e-8``; for log weights of magnitude <= 20 the weights are off by
< 1e-4 relative in the worst case and far less for the partitions that dominate. The gain
is computed relative to the MAP partition, so its error is absolute, ~3e-7 (measured:
marginals <= 3e-7 absolute, gains <= 3e-7 absolute, i.e. <= 6e-5 relative on gains of
0.003). A float64 run (x64 on) must match to 1e-9.
"""

from __future__ import annotations

import itertools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from miil_jax import exact, exact_em, model
from miil_jax.exact_enum import bell_number, same_edge_histogram, set_partitions

BELL = [1, 2, 5, 15, 52, 203, 877, 4140, 21147, 115975, 678570, 4213597]
PARAMS = model.Params(jnp.asarray([[0.2, 0.35], [0.85, 0.6]], jnp.float32), jnp.asarray(0.35, jnp.float32))


# ----------------------------------------------------------------------------- oracles


def partitions_brute(k):
    """All partitions of range(k) as lists of blocks (recursive, independent of RGS)."""
    if k == 0:
        yield []
        return
    for part in partitions_brute(k - 1):
        for b in range(len(part)):
            yield part[:b] + [part[b] + [k - 1]] + part[b + 1 :]
        yield part + [[k - 1]]


def block_of(part, k):
    lab = [0] * k
    for b, block in enumerate(part):
        for x in block:
            lab[x] = b
    return lab


def update_brute(c, v, o):
    """MODEL-NOTES section 2 as a loop; c is a dict (i, j) -> [n, N, m, M], i < j."""
    c = {e: list(x) for e, x in c.items()}
    k = len(o)
    for i, j in itertools.combinations(range(k), 2):
        if v in (i, j):
            other = j if i == v else i
            if o[v]:
                c[(i, j)][1] += 1
                c[(i, j)][0] += o[other]
        elif o[i] or o[j]:
            c[(i, j)][3] += 1
            c[(i, j)][2] += int(o[i] and o[j])
    return c


def log_lik_edge(x, h, theta):
    n, big_n, m, big_m = x
    t0, t1 = theta[h][0], theta[h][1]
    out = 0.0
    for cnt, tot, t in ((n, big_n, t0), (m, big_m, t1)):
        out += (cnt * math.log(t) if cnt else 0.0) + ((tot - cnt) * math.log(1 - t) if tot - cnt else 0.0)
    return out


def log_prior_brute(part, k, prior, pi, alpha):
    lab = block_of(part, k)
    if prior == "uniform":
        return 0.0
    if prior == "crp":
        return len(part) * math.log(alpha) + sum(math.lgamma(len(b)) for b in part)
    s = sum(lab[i] == lab[j] for i, j in itertools.combinations(range(k), 2))
    return s * math.log(pi) + (k * (k - 1) // 2 - s) * math.log(1 - pi)


def posterior_brute(c, k, theta, pi, prior="edge", alpha=1.0):
    parts = list(partitions_brute(k))
    logw = []
    for part in parts:
        lab = block_of(part, k)
        lw = log_prior_brute(part, k, prior, pi, alpha)
        for i, j in itertools.combinations(range(k), 2):
            lw += log_lik_edge(c[(i, j)], int(lab[i] == lab[j]), theta)
        logw.append(lw)
    logw = np.array(logw)
    w = np.exp(logw - logw.max())
    return parts, w / w.sum()


def marginals_brute(c, k, theta, pi, prior="edge", alpha=1.0):
    parts, post = posterior_brute(c, k, theta, pi, prior, alpha)
    q = np.eye(k)
    for part, p in zip(parts, post, strict=True):
        lab = block_of(part, k)
        for i, j in itertools.combinations(range(k), 2):
            if lab[i] == lab[j]:
                q[i, j] += p
                q[j, i] += p
    return q


def gain_brute(c, k, theta, pi, prior="edge"):
    parts, post = posterior_brute(c, k, theta, pi, prior)
    labs = [block_of(p, k) for p in parts]
    gains = []
    for v in range(k):
        others = [j for j in range(k) if j != v]
        total = 0.0
        for bits in itertools.product((0, 1), repeat=k - 1):
            o = [1] * k
            for j, b in zip(others, bits, strict=True):
                o[j] = b
            p_o = 0.0
            for lab, p in zip(labs, post, strict=True):
                lik = 1.0
                for j in others:
                    t = theta[int(lab[j] == lab[v])][0]
                    lik *= t if o[j] else 1 - t
                p_o += p * lik
            _, new_post = posterior_brute(update_brute(c, v, o), k, theta, pi, prior)
            kl = sum(a * math.log(a / b) for a, b in zip(new_post, post, strict=True) if a > 0)
            total += p_o * kl
        gains.append(total)
    return np.array(gains)


def random_counts(k, seed, actions):
    """Counts from a random scene with noisy pushes; returns (dict counts, (k, k, 4) array)."""
    rng = np.random.default_rng(seed)
    labels = rng.integers(0, max(2, k // 2), k)
    c = {e: [0, 0, 0, 0] for e in itertools.combinations(range(k), 2)}
    for _ in range(actions):
        v = int(rng.integers(k))
        o = [int((labels[i] == labels[v]) ^ (rng.random() < 0.15)) for i in range(k)]
        c = update_brute(c, v, o)
    arr = np.zeros((k, k, 4), np.float32)
    for (i, j), x in c.items():
        arr[i, j] = arr[j, i] = x
    return c, arr


def theta_list(params):
    return np.asarray(params.theta, np.float64).tolist()


# ----------------------------------------------------------------------------- enumeration


def test_partition_counts_are_bell_numbers_valid_and_unique():
    for k in range(1, 11):
        labels = set_partitions(k)
        assert labels.shape == (BELL[k - 1], k) == (bell_number(k), k)
        assert np.all(labels[:, 0] == 0)
        prefix_max = np.maximum.accumulate(labels, axis=1)
        assert np.all(labels[:, 1:] <= prefix_max[:, :-1] + 1)  # restricted growth
        assert np.unique(labels, axis=0).shape[0] == labels.shape[0]  # no duplicates
        # Lexicographic order, the documented one.
        keys = labels.astype(np.int64) @ (k + 1) ** np.arange(k - 1, -1, -1)
        assert np.all(np.diff(keys) > 0)
    assert same_edge_histogram(6).sum() == BELL[5]


def test_enumeration_rejects_large_k_naming_memory():
    with pytest.raises(ValueError, match="GiB"):
        set_partitions(13)
    with pytest.raises(ValueError, match="GiB"):
        exact.edge_marginals(np.zeros((13, 13, 4), np.float32), PARAMS)
    with pytest.raises(ValueError):
        set_partitions(0)


def test_bad_inputs():
    counts = np.zeros((4, 4, 4), np.float32)
    with pytest.raises(ValueError, match="prior"):
        exact.edge_marginals(counts, PARAMS, prior="dirichlet")
    with pytest.raises(ValueError, match="alpha"):
        exact.edge_marginals(counts, PARAMS, prior="crp", alpha=0.0)
    with pytest.raises(ValueError, match="shape"):
        exact.expected_info_gain(np.zeros((4, 4, 3)), PARAMS)
    with pytest.raises(ValueError, match="labels"):
        exact.partition_log_prob(np.zeros(3, int), counts, PARAMS)


# ----------------------------------------------------------------------------- against the oracle


@pytest.mark.parametrize("k,seed,actions", [(3, 0, 3), (4, 1, 4), (5, 2, 6)])
def test_marginals_match_brute_force(k, seed, actions):
    c, arr = random_counts(k, seed, actions)
    theta, pi = theta_list(PARAMS), float(PARAMS.pi)
    for prior, alpha in (("edge", 1.0), ("uniform", 1.0), ("crp", 0.7)):
        got = np.asarray(exact.edge_marginals(arr, PARAMS, prior, alpha=alpha))
        want = marginals_brute(c, k, theta, pi, prior, alpha)
        np.testing.assert_allclose(got, want, atol=2e-5, err_msg=prior)


@pytest.mark.parametrize("k,seed,actions", [(3, 3, 2), (4, 4, 3), (5, 5, 4)])
def test_gain_matches_brute_force(k, seed, actions):
    c, arr = random_counts(k, seed, actions)
    got = np.asarray(exact.expected_info_gain(arr, PARAMS))
    want = gain_brute(c, k, theta_list(PARAMS), float(PARAMS.pi))
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-6)
    assert np.all(want > 1e-3)  # a non-trivial comparison


def test_gain_uniform_prior_matches_brute_force_and_small_chunks_agree():
    c, arr = random_counts(4, 7, 3)
    want = gain_brute(c, 4, theta_list(PARAMS), float(PARAMS.pi), prior="uniform")
    got = exact.expected_info_gain(arr, PARAMS, "uniform", chunk_size=4)  # 15 partitions, 4 chunks
    np.testing.assert_allclose(np.asarray(got), want, rtol=1e-4, atol=1e-6)
    q_small = exact.edge_marginals(arr, PARAMS, chunk_size=2)
    np.testing.assert_allclose(q_small, exact.edge_marginals(arr, PARAMS), atol=1e-6)


def test_float64_matches_oracle_tightly():
    c, arr = random_counts(4, 8, 5)
    old = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", True)
    try:
        params = model.Params(jnp.asarray(PARAMS.theta, jnp.float64), jnp.asarray(PARAMS.pi, jnp.float64))
        got = exact.edge_marginals(jnp.asarray(arr, jnp.float64), params)
        assert got.dtype == jnp.float64
        want = marginals_brute(c, 4, theta_list(PARAMS), float(PARAMS.pi))
        np.testing.assert_allclose(np.asarray(got), want, atol=1e-9)
    finally:
        jax.config.update("jax_enable_x64", old)


def test_no_data_uniform_prior_closed_form():
    for k in (3, 5, 7):
        q = np.asarray(exact.edge_marginals(model.empty_counts(k), PARAMS, "uniform"))
        off = ~np.eye(k, dtype=bool)
        np.testing.assert_allclose(q[off], BELL[k - 2] / BELL[k - 1], rtol=1e-5)


def test_strong_evidence_map_is_the_true_partition():
    labels = np.array([0, 0, 1, 1, 1, 2])
    counts = model.empty_counts(6)
    for _ in range(4):
        for v in range(6):
            counts = model.update_counts(counts, v, jnp.asarray(labels == labels[v]))
    params = model.Params(jnp.asarray([[0.1, 0.3], [0.9, 0.7]]), jnp.asarray(0.3))
    for prior in exact.PRIORS:
        found, log_p = exact.map_partition(counts, params, prior)
        np.testing.assert_array_equal(np.asarray(found), [0, 0, 1, 1, 1, 2])
        truth = exact.partition_log_prob(np.array([5, 5, 2, 2, 2, 7]), counts, params, prior)
        np.testing.assert_allclose(truth, log_p, atol=1e-5)
        assert float(log_p) > np.log(0.99)


def test_partition_log_prob_normalised():
    _, arr = random_counts(4, 9, 3)
    total = sum(
        float(jnp.exp(exact.partition_log_prob(lab, arr, PARAMS, "crp", alpha=1.5)))
        for lab in set_partitions(4)
    )
    assert abs(total - 1.0) < 1e-5


def test_marginal_likelihood_matches_brute_force():
    c, arr = random_counts(4, 10, 4)
    theta, pi = theta_list(PARAMS), float(PARAMS.pi)
    for prior, alpha in (("edge", 1.0), ("uniform", 1.0), ("crp", 2.0)):
        logw = []
        norm = 0.0
        for part in partitions_brute(4):
            lab = block_of(part, 4)
            lp = log_prior_brute(part, 4, prior, pi, alpha)
            ll = sum(log_lik_edge(c[e], int(lab[e[0]] == lab[e[1]]), theta) for e in c)
            logw.append(lp + ll)
            norm += math.exp(lp)
        if prior == "crp":
            norm = math.prod(alpha + i for i in range(4))
        want = np.logaddexp.reduce(logw) - math.log(norm)
        got = float(exact.log_marginal_likelihood(arr, PARAMS, prior, alpha=alpha))
        assert abs(got - want) < 1e-4, prior


# ----------------------------------------------------------------------------- exact EM


def test_restricted_pi_matches_moments():
    k = 5
    hist = same_edge_histogram(k)
    s = np.arange(hist.shape[0])
    for target in (1.5, 4.0, 8.0):
        pi = float(exact_em.fit_restricted_pi(target, k, 0.5, num_steps=500))
        w = hist * pi**s * (1 - pi) ** (s[-1] - s)
        assert abs((w * s).sum() / w.sum() - target) < 1e-3


def test_exact_em_does_not_decrease_marginal_likelihood():
    _, arr = random_counts(5, 11, 8)
    params = model.default_params()
    values = [float(exact.log_marginal_likelihood(arr, params))]
    for _ in range(6):
        params = exact_em.em_step(arr, params)
        values.append(float(exact.log_marginal_likelihood(arr, params)))
    assert np.all(np.diff(values) > -1e-4 * (1 + np.abs(values[:-1]))), values
    assert values[-1] > values[0] + 0.1
    fitted = exact.fit(arr, model.default_params(), num_iters=20)
    assert float(fitted.theta[1, 0]) > float(fitted.theta[0, 0])
