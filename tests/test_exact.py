"""Exact inference over set partitions against brute-force Python oracles (docs/model.md, section 6).

Oracles are plain float64 loops over partitions (generated recursively, independently
of the restricted-growth-string enumeration) and over outcomes, with their own count
update. The library runs in float32: marginals are compared with ``atol = 2e-5`` and
gains with ``rtol = 1e-4``. Justification: each partition's log weight is a sum of
non-positive terms (the shifted form in ``_exact/core.py``), so its float32 relative error is
about ``E * 6e-8``; for log weights of magnitude <= 20 the weights are off by
< 1e-4 relative in the worst case and far less for the partitions that dominate. The gain
is computed relative to the MAP partition, so its error is absolute, ~3e-7 (measured:
marginals <= 3e-7 absolute, gains <= 3e-7 absolute, i.e. <= 6e-5 relative on gains of
0.003). A float64 run (x64 on) must match to 1e-9.
"""

from __future__ import annotations

import ast
import importlib
import itertools
import math
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from miil_jax import exact, model
from miil_jax.exact import bell_number, log_same_edge_histogram, same_edge_histogram, set_partitions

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
    """docs/model.md, section 2 as a loop; c is a dict (i, j) -> [n, N, m, M], i < j."""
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
    for k in (1, 2, 5, 8):
        hist, log_hist = same_edge_histogram(k), log_same_edge_histogram(k)
        assert log_hist is log_same_edge_histogram(k) and not log_hist.flags.writeable
        np.testing.assert_array_equal(log_hist, np.where(hist > 0, np.log(np.maximum(hist, 1.0)), -np.inf))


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


def test_posterior_summary_rejects_bad_prior_and_matches_traced_core():
    counts = np.zeros((4, 4, 4), np.float32)
    with pytest.raises(ValueError, match="prior must be one of"):
        exact.posterior_summary(counts, PARAMS, prior="dirichlet")
    with pytest.raises(ValueError, match="alpha"):
        exact.posterior_summary(counts, PARAMS, prior="crp", alpha=-1.0)
    _, arr = random_counts(4, 12, 4)
    summary = exact.posterior_summary(arr, PARAMS, chunk_size=4)
    assert isinstance(summary, exact.PosteriorSummary)
    assert summary.q.shape == (6,) and summary.log_norm.shape == summary.best_score.shape == ()
    assert summary.best_labels.shape == (4,) and summary.best_labels.dtype == jnp.int32
    chunks, valid = exact.partition_chunks(4, 4)
    alpha = jnp.asarray(1.0, jnp.float32)
    traced = jax.jit(exact.posterior_summary_traced, static_argnames=("prior",))(
        chunks, valid, jnp.asarray(arr), PARAMS, alpha, "edge"
    )
    for got, want in zip(summary, traced, strict=True):
        np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(
        exact.edge_marginals(arr, PARAMS, chunk_size=4), exact.edges_to_matrix(summary.q, 4)
    )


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
        pi = float(exact.fit_restricted_pi(target, k, 0.5, num_steps=500))
        w = hist * pi**s * (1 - pi) ** (s[-1] - s)
        assert abs((w * s).sum() / w.sum() - target) < 1e-3


def test_exact_em_does_not_decrease_marginal_likelihood():
    _, arr = random_counts(5, 11, 8)
    params = model.default_params()
    values = [float(exact.log_marginal_likelihood(arr, params))]
    for _ in range(6):
        params = exact.em_step(arr, params)
        values.append(float(exact.log_marginal_likelihood(arr, params)))
    assert np.all(np.diff(values) > -1e-4 * (1 + np.abs(values[:-1]))), values
    assert values[-1] > values[0] + 0.1
    fitted = exact.fit(arr, model.default_params(), num_iters=20)
    assert float(fitted.theta[1, 0]) > float(fitted.theta[0, 0])


# ----------------------------------------------------------------------------- module structure

EXACT_MODULES = ("_exact.enum", "_exact.core", "_exact.fit", "exact")  # bottom to top
PRIVATE_MODULES = EXACT_MODULES[:-1]
PACKAGE_DIR = pathlib.Path(exact.__file__).parent
EXACT_PREFIXES = ("miil_jax.exact", "miil_jax._exact")


def _imports(name):
    """Modules ``miil_jax.<name>`` imports: ``{module: imported names}`` (``from miil_jax import x`` -> x)."""
    tree = ast.parse((PACKAGE_DIR / f"{name.replace('.', '/')}.py").read_text())
    found = {}
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                found.setdefault(alias.name, set())
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            if node.module == "miil_jax":
                for alias in node.names:
                    found.setdefault(f"miil_jax.{alias.name}", set())
            else:
                found.setdefault(node.module, set()).update(alias.name for alias in node.names)
    return found, tree


def test_exact_modules_import_in_one_direction_and_no_private_names():
    for pos, name in enumerate(EXACT_MODULES):
        found, tree = _imports(name)
        later = {f"miil_jax.{m}" for m in EXACT_MODULES[pos:]}  # itself and every module above it
        assert not later & set(found), (name, sorted(later & set(found)))
        for module, names in found.items():
            if module.startswith(EXACT_PREFIXES):
                assert not any(n.startswith("_") for n in names), (name, module, names)
        bound = {m.rsplit(".", 1)[1] for m in found if m.startswith(EXACT_PREFIXES)}
        for node in ast.walk(tree):
            if isinstance(node, ast.Attribute) and getattr(node.value, "id", None) in bound:
                assert not node.attr.startswith("_"), (name, f"{node.value.id}.{node.attr}")
    for name in PRIVATE_MODULES:
        assert "miil_jax.exact" not in _imports(name)[0], name


def test_every_module_has_all_and_exact_keeps_its_names():
    # the private modules are reached here only to check their structure; callers import miil_jax.exact
    modules = {name: importlib.import_module(f"miil_jax.{name}") for name in EXACT_MODULES}
    for module in modules.values():
        name = module.__name__
        assert all(hasattr(module, n) for n in module.__all__), name
        assert not any(n.startswith("_") for n in module.__all__), name
    kept = [
        "MAX_K", "PRIORS", "bell_number", "set_partitions", "edge_marginals", "expected_info_gain",
        "map_partition", "partition_log_prob", "log_marginal_likelihood", "fit", "canonical_labels",
        "marginal_chunk", "gain_chunk", "log_edge_prior_normaliser", "posterior_summary",
        "posterior_summary_traced", "expected_info_gain_traced", "edge_weights", "PosteriorSummary",
    ]  # fmt: skip
    assert set(kept) <= set(exact.__all__)
    core, em = modules["_exact.core"], modules["_exact.fit"]
    assert exact.fit is em.fit and exact.posterior_summary_traced is core.posterior_summary_traced


@pytest.mark.parametrize("chunk_size", [-3, 0, 2.5, True, "4"])
def test_chunk_size_must_be_a_positive_integer(chunk_size):
    """-3 failed with a reshape message; 0 silently meant the default; 2.5 was truncated."""
    counts = np.zeros((4, 4, 4), np.float32)
    for fn in (exact.edge_marginals, exact.posterior_summary, exact.expected_info_gain):
        with pytest.raises(ValueError, match="chunk_size must be an integer >= 1"):
            fn(counts, PARAMS, chunk_size=chunk_size)


def test_chunk_size_above_bell_is_one_chunk():
    """A huge chunk_size would have padded the table to that many rows (10**9 x k bytes)."""
    _, arr = random_counts(4, 12, 5)
    np.testing.assert_allclose(
        exact.edge_marginals(arr, PARAMS, chunk_size=10**9), exact.edge_marginals(arr, PARAMS, chunk_size=15)
    )


def test_gain_work_and_budget():
    assert [exact.gain_work(k) for k in (1, 3, 10)] == [1, 5 * 3 * 4, 115975 * 10 * 512]
    assert exact.gain_work(10) <= exact.GAIN_WORK_BUDGET < exact.gain_work(11)
    with pytest.raises(ValueError, match="k must be an integer >= 1"):
        exact.gain_work(0)


def test_gain_refuses_above_the_budget_before_any_work():
    """k = 12 on a CPU would run for many minutes with no word (about 25 at the k = 10 rate); now
    the cost is estimated from Bell(k) first and the call is refused at once, saying how to lift
    the limit."""
    import time

    counts = np.zeros((12, 12, 4), np.float32)
    start = time.perf_counter()
    assert jax.default_backend() == "cpu"  # the tests run on CPU (conftest)
    for k in (11, 12):
        with pytest.raises(ValueError, match=rf"max_work: .* k = {k} .*max_work=None"):
            exact.expected_info_gain(counts[:k, :k], PARAMS)
    assert time.perf_counter() - start < 5.0
    small = np.zeros((3, 3, 4), np.float32)
    with pytest.raises(ValueError, match="above max_work = 1.00e"):
        exact.expected_info_gain(small, PARAMS, max_work=10)  # an integer limits any backend
    lifted = exact.expected_info_gain(small, PARAMS, max_work=None)
    np.testing.assert_array_equal(lifted, exact.expected_info_gain(small, PARAMS, max_work=60))
    for bad in (0, -1, 2.5, "big"):
        with pytest.raises(ValueError, match="max_work must be an integer >= 1"):
            exact.expected_info_gain(small, PARAMS, max_work=bad)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"num_iters": -1}, "num_iters"),
        ({"tol": np.nan}, "tol"),
        ({"pi_steps": -2}, "pi_steps"),
        ({"theta_prior": (1, 2)}, "theta_prior must be an em.BetaPrior"),
    ],
)
def test_exact_fit_checks_its_options(kwargs, message):
    with pytest.raises(ValueError, match=message):
        exact.fit(np.zeros((3, 3, 4), np.float32), **kwargs)


@pytest.mark.parametrize("k", [float("nan"), float("inf"), "3", 2.5, True, None])
def test_set_partitions_names_k_for_a_non_integer(k):
    """NaN used to fail inside int() with a message that named nothing (issue 21)."""
    with pytest.raises(ValueError, match="k must be an integer >= 1"):
        set_partitions(k)


@pytest.mark.parametrize("k", [13, 200, 1000, 1001])
def test_large_k_is_a_value_error_naming_the_size_at_any_k(k):
    """Issue 34, case 7: k = 1000 raised OverflowError (the GiB of Bell(1000) as a float)."""
    import time

    start = time.perf_counter()
    with pytest.raises(ValueError, match=rf"k = {k} is above the largest supported k = 12: Bell\({k}\)"):
        exact.edge_marginals(np.zeros((k, k, 4), np.float32), PARAMS)
    assert time.perf_counter() - start < 10.0


def test_gain_work_answers_or_refuses_at_once():
    """Issue 34, case 7: gain_work(10**6) ran the Bell triangle for days."""
    import time

    from miil_jax._exact.enum import MAX_BELL_K

    start = time.perf_counter()
    assert exact.gain_work(MAX_BELL_K) == bell_number(MAX_BELL_K) * MAX_BELL_K * 2 ** (MAX_BELL_K - 1)
    for k in (MAX_BELL_K + 1, 10**6, 10**30):
        with pytest.raises(ValueError, match=rf"k = {k}: Bell numbers are computed up to k = {MAX_BELL_K}"):
            exact.gain_work(k)
    assert time.perf_counter() - start < 5.0


def test_partition_log_prob_takes_whole_labels_only():
    """Issue 34, case 15: float labels were compared as given (0.4 and 0.6 two objects, a float32
    2**24 + 1 the same as 2**24); now whole numbers of any dtype, compared exactly."""
    _, counts = random_counts(4, 12, 3)
    want = exact.partition_log_prob(np.array([0, 0, 1, 2]), counts, PARAMS)
    for same in (np.array([5.0, 5.0, -1.0, 7.0]), np.array([2**40, 2**40, 0, 2**40 + 1]),
                 np.array([2**24, 2**24, 2**24 + 1, 0], np.int64), [3, 3, 1, 2]):  # fmt: skip
        np.testing.assert_allclose(exact.partition_log_prob(same, counts, PARAMS), want, rtol=1e-6)
    for bad in ([0.0, 0.4, 0.6, 1.0], [0.0, np.nan, 1.0, 1.0], [0.0, np.inf, 1.0, 1.0]):
        with pytest.raises(ValueError, match="labels must be whole numbers"):
            exact.partition_log_prob(np.array(bad), counts, PARAMS)
    with pytest.raises(ValueError, match="labels must be integer object labels"):
        exact.partition_log_prob(np.array(["a", "a", "b", "c"]), counts, PARAMS)
    with pytest.raises(ValueError, match=r"labels must have shape \(4,\)"):
        exact.partition_log_prob(np.zeros(3, int), counts, PARAMS)
