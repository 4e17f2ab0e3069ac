"""Property-based checks of the public API (hypothesis): bad input is refused by name, good input
gives finite values of the documented shape.

In half the examples of a call every argument is valid; in the other half exactly one is
corrupted (wrong shape, dtype or type, out of range, negative, NaN, infinite). A call must
either raise a ``ValueError``/``TypeError`` whose message names the corrupted argument, or,
when none was corrupted, return finite values of the documented shape. A valid input refused,
a bad one accepted, an error from deep inside JAX, a NaN or a wrong shape fails the test.

The examples are fixed: every test runs with ``derandomize=True`` and no example database, so
each run draws the same inputs (until hypothesis or this module changes). Shapes are few and
tiny (K = 3 segments, P = 8 points) and static arguments take few values, so that JAX compiles
few programs: the module took 25 s on a 2-core CPU (50 s with JAX_ENABLE_X64=1).
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

import miil_jax.perception as perception
from miil_jax import em, exact, infogain, model, planner
from miil_jax.learning import ML_RESTART, Learning

K = 3  # segments everywhere: one shape, one compilation per static configuration
P = 8  # points of the perception clouds
EDGES = K * (K - 1) // 2

SETTINGS = settings(
    max_examples=30,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)


# ----------------------------------------------------------------------------- the property


def check(call, drawn, ok):
    """Runs ``call``; ``drawn`` maps argument names to whether they were corrupted.

    Bad input must raise ValueError/TypeError naming a corrupted argument; good input must
    return a value that passes ``ok`` (finite, documented shape).
    """
    bad = [name for name, corrupted in drawn.items() if corrupted]
    try:
        result = call()
    except (ValueError, TypeError) as error:
        message = str(error)
        assert bad, f"valid input refused: {type(error).__name__}: {message}"
        assert any(name in message for name in bad), f"corrupted {bad}, but the error says: {message}"
        event("refused")
        return None
    assert not bad, f"corrupted {bad} accepted; returned {result!r}"
    ok(result)
    event("computed")
    return result


def finite(x, shape=None, low=-np.inf, high=np.inf):
    x = np.asarray(x)
    if shape is not None:
        assert x.shape == shape, (x.shape, shape)
    v = x.astype(np.float64)
    assert np.all(np.isfinite(v)), x
    assert np.all((v >= low) & (v <= high)), x


def either(name, good, bad):
    """An argument: a strategy of valid values and one of corrupted ones (``name`` documents)."""
    return good, bad


class Drawn:
    """Draws the ``n`` arguments of one call: none corrupted (half the examples) or exactly one.

    Collects ``name -> value`` and ``name -> corrupted``.
    """

    def __init__(self, data, n):
        self.data, self.values, self.bad = data, {}, {}
        corrupt = data.draw(st.booleans(), label="corrupt one argument")
        self.target = data.draw(st.sampled_from(range(n)), label="which") if corrupt else -1

    def __call__(self, name, arg):
        corrupted = len(self.values) == self.target
        value = self.data.draw(arg[1] if corrupted else arg[0], label=name)
        self.values[name], self.bad[name] = value, corrupted
        return value


# ----------------------------------------------------------------------------- strategies

DTYPES = [np.float32, np.float64, np.int32, np.int64]


@st.composite
def good_counts(draw):
    """Valid symmetric counts, small or up to 2**24 - 1 (the float32 limit), in several dtypes."""
    hi = draw(st.sampled_from([4, 10**6, 2**24 - 1]))
    c = np.zeros((K, K, 4))
    for i in range(K):
        for j in range(i + 1, K):
            big_n = draw(st.integers(0, hi))
            big_m = draw(st.integers(0, hi))
            c[i, j] = c[j, i] = (draw(st.integers(0, big_n)), big_n, draw(st.integers(0, big_m)), big_m)
    form = draw(st.sampled_from(["array", "array", "jax", "list"]))
    c = c.astype(draw(st.sampled_from(DTYPES)))
    return {"array": c, "jax": jnp.asarray(c), "list": c.tolist()}[form]


@st.composite
def bad_counts(draw):
    c = np.zeros((K, K, 4), np.float32)
    c[0, 1] = c[1, 0] = (1, 2, 1, 3)
    kind = draw(
        st.sampled_from(
            [
                "negative",
                "nan",
                "inf",
                "fraction",
                "n>N",
                "m>M",
                "asymmetric",
                "huge",
                "shape",
                "dtype",
                "type",
            ]
        )
    )
    i, j = 0, 2
    if kind == "negative":
        c[i, j, 1] = c[j, i, 1] = -1
    elif kind in ("nan", "inf"):
        c[i, j, draw(st.integers(0, 3))] = np.nan if kind == "nan" else np.inf
    elif kind == "fraction":
        c[i, j, 1] = c[j, i, 1] = 0.5
    elif kind == "n>N":
        c[i, j] = c[j, i] = (3, 2, 0, 0)
    elif kind == "m>M":
        c[i, j] = c[j, i] = (0, 0, 3, 2)
    elif kind == "asymmetric":
        c[i, j, 3] = 4
    elif kind == "huge":  # above 2**53: exact in no float dtype
        c = c.astype(np.float64)
        c[i, j, 1] = c[j, i, 1] = 2.0**60
    elif kind == "shape":
        return draw(st.sampled_from([c[..., :3], c[:, :2], c[:1, :1], c[0], np.zeros((K, K, 4, 1))]))
    elif kind == "dtype":
        return draw(st.sampled_from([c.astype(bool), c.astype(np.complex64), c.astype(str)]))
    else:
        return draw(st.sampled_from([None, "counts", 3, [[1, 2], [3]]]))
    return c


COUNTS = either("counts", good_counts(), bad_counts())

PROBABILITY = st.one_of(st.sampled_from([0.0, 1.0, 0.5, 1e-30]), st.floats(0, 1))
BAD_PROBABILITY = st.sampled_from([np.nan, np.inf, -0.1, 1.5, -np.inf])


@st.composite
def good_params(draw):
    theta = np.array([[draw(PROBABILITY) for _ in range(2)] for _ in range(2)])
    pi = draw(PROBABILITY)
    form = draw(st.sampled_from(["numpy", "jax", "python"]))
    if form == "numpy":
        return model.Params(theta.astype(np.float32), np.float32(pi))
    if form == "jax":
        return model.Params(jnp.asarray(theta, jnp.float32), jnp.asarray(pi, jnp.float32))
    return model.Params(theta.tolist(), pi)


@st.composite
def bad_params(draw):
    theta, pi = np.full((2, 2), 0.5), 0.5
    kind = draw(st.sampled_from(["theta", "pi", "shape", "type", "dtype"]))
    if kind == "theta":
        theta[draw(st.integers(0, 1)), draw(st.integers(0, 1))] = draw(BAD_PROBABILITY)
    elif kind == "pi":
        pi = draw(BAD_PROBABILITY)
    elif kind == "shape":
        return draw(
            st.sampled_from([model.Params(np.full(2, 0.5), 0.5), model.Params(theta, np.full(2, 0.5))])
        )
    elif kind == "dtype":
        return model.Params(np.full((2, 2), "a"), pi)
    else:
        return draw(st.sampled_from([(0.2, 0.5), None, {"theta": theta, "pi": pi}]))
    return model.Params(theta, pi)


PARAMS = either("params", good_params(), bad_params())
PARAMS_OR_NONE = either(
    "params", st.one_of(st.none(), good_params()), bad_params().filter(lambda p: p is not None)
)

INDEX = either(
    "pushed",
    st.one_of(st.integers(0, K - 1), st.integers(0, K - 1).map(np.int64), st.integers(0, K - 1).map(float)),
    st.sampled_from([K, -1, 1.5, np.nan, True, None, "1", np.array([1]), 2**70]),
)


@st.composite
def good_mask(draw, n=K):
    bits = np.array(draw(st.lists(st.booleans(), min_size=n, max_size=n)))
    return draw(st.sampled_from([bits, bits.astype(np.int32), bits.tolist(), jnp.asarray(bits)]))


def bad_mask(n=K, none=True):
    bad = [np.ones(n + 1, bool), np.full(n, 2), np.full(n, np.nan), np.full(n, "a"), 1] + [None] * none
    return st.sampled_from(bad)


def keys_good():
    return st.integers(0, 2**31 - 1).flatmap(
        lambda s: st.sampled_from([jax.random.key(s), jax.random.PRNGKey(s)])
    )


KEY = either(
    "key",
    keys_good(),
    st.sampled_from([None, 0, np.zeros(2, np.int32), jax.random.split(jax.random.key(0), 2), "key"]),
)

ITERS = either("num_iters", st.sampled_from([0, 3]), st.sampled_from([-1, 2.5, True, None, "3"]))
TOL = either(
    "tol",
    st.sampled_from([0.0, 1e-6, 0.1, np.float32(1e-3)]),
    st.sampled_from([np.nan, -1.0, np.inf, "small", np.zeros(2)]),
)


@st.composite
def good_prior(draw):
    if draw(st.booleans()):
        return None
    v = st.floats(1, 50)
    return em.BetaPrior(
        np.array([[draw(v), draw(v)], [draw(v), draw(v)]]), np.full((2, 2), draw(v)), draw(v), draw(v)
    )


PRIOR = either(
    "prior",
    good_prior(),
    st.sampled_from(
        [
            em.default_prior()._replace(pi_a=np.inf),
            em.default_prior()._replace(theta_b=np.full((2, 2), np.nan)),
            em.default_prior()._replace(theta_a=np.full((2, 2), 0.5)),
            em.default_prior()._replace(pi_b=np.ones(2)),
            em.default_prior()._replace(pi_a=1e38),
            (1.0, 2.0),
        ]
    ),
)


LEARNING = either(
    "learning",
    # A few static configurations (each one compiles the update once): every prior, method, pi
    # update and label rule, both starts, iterations 0 and 3, and a coarse tolerance.
    st.sampled_from(
        [
            None,
            Learning(),
            ML_RESTART,
            Learning(iterations=0, method="squarem", init_theta=(0.0, 0.3, 1.0, 0.6)),
            Learning(prior="directional", prior_strength=3.5, labels="none", tol=0.1, iterations=3),
        ]
    ),
    st.sampled_from(
        [
            Learning(prior="beta"),
            Learning(iterations=-1),
            Learning(iterations=2.5),
            Learning(iterations=True),
            Learning(tol=np.nan),
            Learning(tol=-1.0),
            Learning(prior_strength=np.inf),
            Learning(init_theta=(0.9, 0.3, 0.1, 0.6)),
            Learning(init_theta=(0.1, 0.3, 0.9)),
            Learning(init_pi=1.0),
            Learning(method="newton"),
            Learning(warm_start="yes"),
            {"prior": "ml"},
        ]
    ),
)


# ----------------------------------------------------------------------------- model

MOVED = either("moved", good_mask(), bad_mask())


@SETTINGS
@given(st.data())
def test_update_counts(data):
    d = Drawn(data, 3)
    counts, pushed, moved = d("counts", COUNTS), d("pushed", INDEX), d("moved", MOVED)
    result = check(
        lambda: model.update_counts(counts, pushed, moved), d.bad, lambda c: finite(c, (K, K, 4), 0)
    )
    if result is not None:  # one action adds 0 or 1 to every count
        grown = np.asarray(result, np.float64) - np.asarray(counts, np.float64)
        assert np.all((grown == 0) | (grown == 1))


@SETTINGS
@given(st.data())
def test_edge_posterior(data):
    d = Drawn(data, 2)
    counts, params = d("counts", COUNTS), d("params", PARAMS)
    check(lambda: model.edge_posterior(counts, params), d.bad, lambda q: finite(q, (K, K), 0, 1))


LABELS = either(
    "labels",
    st.lists(st.integers(-3, 3), min_size=K, max_size=K).map(np.array),
    st.sampled_from([np.zeros((K, 2), int), np.array([0.0, np.nan, 1.0]), np.array(["a"] * K), None]),
)
Q = either(
    "q",
    st.lists(PROBABILITY, min_size=K * K, max_size=K * K).map(lambda v: np.reshape(v, (K, K))),
    st.sampled_from([np.full((K, K), np.nan), np.full((K, K), 1.5), np.zeros((K, K + 1)), None, "q"]),
)
SAME = either(
    "same_object",
    good_mask(K * K).map(lambda m: np.reshape(np.asarray(m), (K, K))),
    st.sampled_from([np.full((K, K), 2), np.full((K, K), np.nan), np.zeros((K, 1), bool), "g"]),
)
MASK_OR_NONE = either("valid", st.one_of(st.none(), good_mask()), bad_mask(none=False))


@SETTINGS
@given(st.data())
def test_same_object_and_average_edge_error(data):
    d = Drawn(data, 1)
    labels = d("labels", LABELS)
    check(lambda: model.same_object(labels), d.bad, lambda g: finite(g, (K, K)))
    d = Drawn(data, 3)
    q, g, valid = d("q", Q), d("same_object", SAME), d("valid", MASK_OR_NONE)
    check(lambda: model.average_edge_error(q, g, valid), d.bad, lambda e: finite(e, (), 0, 1))


# ----------------------------------------------------------------------------- em and infogain


def _params_ok(p):
    finite(p.theta, (2, 2), 0, 1)
    finite(p.pi, (), 0, 1)


EM_METHOD = either("method", st.sampled_from(em.METHODS), st.sampled_from(["newton", None, 3]))


@SETTINGS
@given(st.data())
def test_em_fit(data):
    d = Drawn(data, 6)
    counts, params = d("counts", COUNTS), d("params", PARAMS_OR_NONE)
    prior, num_iters, tol = d("prior", PRIOR), d("num_iters", ITERS), d("tol", TOL)
    method = d("method", EM_METHOD)
    check(
        lambda: em.fit(counts, params, prior=prior, num_iters=num_iters, tol=tol, method=method),
        d.bad,
        _params_ok,
    )


def _vector(p):
    return np.concatenate([np.asarray(p.theta, np.float64).ravel(), [float(p.pi)]])


@SETTINGS
@given(counts=good_counts(), params=st.one_of(st.none(), good_params()), prior=good_prior())
def test_em_squarem_reaches_what_plain_em_reaches(counts, params, prior):
    """In float64, 1,000 EM steps of SQUAREM against 1,000 plain EM steps from the same start: an
    objective (log-likelihood plus log-prior) at least as high; where those steps reached a fixed
    point (one more moves nothing by more than 1e-10), parameters within 1e-5 of it, or, on a ridge
    of maximisers (the objective flat to rounding between the two), anywhere on the ridge."""
    with jax.enable_x64(True):
        _squarem_against_plain(counts, params, prior)


def _squarem_against_plain(counts, params, prior):
    counts = np.asarray(counts, np.float64)
    start = model.default_params(jnp.float64) if params is None else params  # None would be float32
    start = model.Params(np.asarray(start.theta, np.float64), np.float64(start.pi))
    if prior is not None:
        prior = em.BetaPrior(*(np.asarray(x, np.float64) for x in prior))
    plain = em.fit(counts, start, prior=prior, num_iters=1000, tol=0.0, method="plain")
    new = em.fit(counts, start, prior=prior, num_iters=1000, tol=0.0, method="squarem")
    prior_j = None if prior is None else em.BetaPrior(*(jnp.asarray(x) for x in prior))

    def objective(p):
        p = model.Params(jnp.asarray(p.theta), jnp.asarray(p.pi))
        return float(em.log_likelihood(jnp.asarray(counts), p) + em.log_prior(p, prior_j))

    assert plain.pi.dtype == new.pi.dtype == np.float64
    f_plain, f_new = objective(plain), objective(new)
    assert f_new >= f_plain - 1e-9 * max(1.0, abs(f_plain)), (f_new, f_plain)
    again = em.em_step(jnp.asarray(counts), plain, prior_j)
    if np.abs(_vector(again) - _vector(plain)).max() > 1e-10:
        event("plain EM not at a fixed point after 1,000 steps")
        return
    distance = np.abs(_vector(new) - _vector(plain)).max()
    if distance <= 1e-5:
        event("the same fixed point")
        return
    mid = jax.tree_util.tree_map(lambda a, b: (a + b) / 2, plain, new)
    flat = 1e-12 * max(1.0, abs(f_plain))
    assert abs(objective(mid) - f_plain) <= flat, (distance, objective(mid), f_plain)
    event("a ridge of maximisers")


@pytest.mark.slow
@settings(SETTINGS, max_examples=12)
@given(counts=good_counts(), params=good_params(), prior=good_prior(), method=st.sampled_from(em.METHODS))
def test_em_implementations_agree(counts, params, prior, method):
    """In float64 the default refit (over the edge list, compacted under vmap) and the dense one of
    the code before issue 36 take the same EM steps to the same point (within tol) in a batch of three
    (the counts, doubled, halved). Fewer examples than the others: each compiles two batched fits."""
    with jax.enable_x64(True):
        counts = jnp.asarray(counts, jnp.float64)
        start = model.Params(jnp.asarray(params.theta, jnp.float64), jnp.asarray(params.pi, jnp.float64))
        if prior is not None:
            prior = em.BetaPrior(*(jnp.asarray(x, jnp.float64) for x in prior))
        tol = jnp.asarray(1e-9, jnp.float64)
        batch = jnp.stack([counts, 2 * counts, jnp.round(0.5 * counts)])

        def fit(implementation):
            rules = {"method": method, "pi_update": "observed", "labels": "none"}
            one = partial(
                em.fit_info_traced,
                params=start,
                prior=prior,
                num_iters=300,
                tol=tol,
                implementation=implementation,
                **rules,
            )
            return jax.jit(jax.vmap(one))(batch)

        dense_b, dense_b_info = fit("dense")
        new_b, new_b_info = fit("compact")
        np.testing.assert_array_equal(np.asarray(new_b_info.em_steps), np.asarray(dense_b_info.em_steps))
        for b in range(3):
            np.testing.assert_allclose(
                _vector(jax.tree_util.tree_map(lambda x, b=b: x[b], new_b)),
                _vector(jax.tree_util.tree_map(lambda x, b=b: x[b], dense_b)), rtol=0, atol=1e-8,
            )  # fmt: skip


PRECISION = either("precision", st.just("highest"), st.sampled_from(["fp8", None, 3]))
GAIN_METHOD = either("method", st.sampled_from(infogain.METHODS), st.sampled_from(["fast", None, 3]))
NUM_SAMPLES = either("num_samples", st.just(2), st.sampled_from([0, -1, 2.5, True, None]))


@SETTINGS
@given(st.data())
def test_expected_info_gain(data):
    d = Drawn(data, 4)
    counts, params, precision = d("counts", COUNTS), d("params", PARAMS), d("precision", PRECISION)
    method = d("method", GAIN_METHOD)
    check(
        lambda: infogain.expected_info_gain(counts, params, precision=precision, method=method),
        d.bad,
        lambda g: finite(g, (K,), 0),
    )


@SETTINGS
@given(counts=good_counts(), params=good_params())
def test_fused_gain_equals_the_reference(counts, params):
    """In float64 the fused gain is the term-by-term closed form to rounding."""
    with jax.enable_x64(True):
        _fused_against_reference(counts, params)


def _fused_against_reference(counts, params):
    counts = np.asarray(counts, np.float64)
    params = model.Params(np.asarray(params.theta, np.float64), float(params.pi))
    fused = np.asarray(infogain.expected_info_gain(counts, params))
    ref = np.asarray(infogain.expected_info_gain(counts, params, method="reference"))
    assert fused.dtype == np.float64
    np.testing.assert_allclose(fused, ref, rtol=1e-10, atol=1e-15)


@SETTINGS
@given(st.data())
def test_expected_info_gain_mc(data):
    d = Drawn(data, 4)
    counts, params, key = d("counts", COUNTS), d("params", PARAMS), d("key", KEY)
    num_samples = d("num_samples", NUM_SAMPLES)
    check(
        lambda: infogain.expected_info_gain_mc(counts, params, key, num_samples),
        d.bad,
        lambda g: finite(g, (K,), 0),
    )


# ----------------------------------------------------------------------------- planner


def _state_ok(state):
    finite(state.counts, (K, K, 4), 0)
    _params_ok(state.params)
    finite(state.pushes, (K, 2), 0)


SIZE = either("K", st.just(K), st.sampled_from([1, 2.5, None, True, "3"]))
FEASIBLE = either(
    "feasible",
    st.one_of(st.none(), good_mask().filter(lambda m: np.any(m))),
    st.sampled_from([np.zeros(K, bool), np.ones(K + 1, bool), np.full(K, 0.5), "all"]),
)
POLICY = either("policy", st.sampled_from(planner.POLICIES), st.sampled_from(["best", None]))
WARMUP = either("warmup", st.just(0), st.sampled_from([-1, 1.5, None, False]))


@SETTINGS
@given(st.data())
def test_planner_loop(data):
    """init, then a few (possibly bad) observe and select calls, and the posterior after each."""
    d = Drawn(data, 2)
    k, params = d("K", SIZE), d("params", PARAMS_OR_NONE)
    state = check(lambda: planner.init(k, params), d.bad, _state_ok)
    if state is None:
        return
    for _ in range(data.draw(st.integers(1, 3), label="steps")):
        a = Drawn(data, 5)
        a("pushed", INDEX), a("moved", MOVED), a("learning", LEARNING)
        new = check(
            lambda now=state, a=a.values: planner.update(
                now, a["pushed"], a["moved"], learning=a["learning"]
            ),
            a.bad,
            _state_ok,
        )
        if new is not None:
            assert int(new.num_actions) == int(state.num_actions) + 1
            state = new
        check(lambda now=state: planner.posterior(now), {}, lambda q: finite(q, (K, K), 0, 1))
        c = Drawn(data, 4)
        c("key", KEY), c("feasible", FEASIBLE), c("policy", POLICY), c("warmup", WARMUP)
        v = check(
            lambda now=state, a=c.values: planner.select(
                now, a["key"], a["feasible"], policy=a["policy"], warmup=a["warmup"]
            ),
            c.bad,
            lambda v: finite(v, (), 0, K - 1),
        )
        if v is not None and c.values["feasible"] is not None:
            assert bool(np.asarray(c.values["feasible"], bool)[int(v)])


def test_planner_rejects_a_foreign_state():
    for fn in (planner.posterior, lambda s: planner.select(s, jax.random.key(0))):
        with pytest.raises(ValueError, match="state must be a planner.PlannerState"):
            fn((np.zeros((K, K, 4)), model.default_params()))


# ----------------------------------------------------------------------------- exact inference

ALPHA = either("alpha", st.floats(0.05, 20), st.sampled_from([0.0, -1.0, np.nan, np.inf, "a", np.ones(2)]))
EXACT_PRIOR = either("prior", st.sampled_from(exact.PRIORS), st.sampled_from(["dirichlet", None, 3]))
CHUNK = either("chunk_size", st.sampled_from([None, 2]), st.sampled_from([0, -3, 2.5, True, "2"]))
MAX_WORK = either("max_work", st.sampled_from(["auto", None, 10**6]), st.sampled_from([0, 2.5, "big", 10]))


@SETTINGS
@given(st.data())
def test_exact_posterior_summary(data):
    d = Drawn(data, 5)
    counts, params = d("counts", COUNTS), d("params", PARAMS)
    prior, alpha, chunk = d("prior", EXACT_PRIOR), d("alpha", ALPHA), d("chunk_size", CHUNK)

    def ok(s):
        finite(s.q, (EDGES,), 0, 1)
        finite(s.log_norm, ())
        finite(s.best_score, ())
        finite(s.best_labels, (K,), 0, K - 1)
        assert float(s.best_score) <= float(s.log_norm) + 1e-4 + 1e-6 * abs(float(s.log_norm))

    check(lambda: exact.posterior_summary(counts, params, prior, alpha=alpha, chunk_size=chunk), d.bad, ok)


@SETTINGS
@given(st.data())
def test_exact_expected_info_gain(data):
    d = Drawn(data, 5)
    counts, params = d("counts", COUNTS), d("params", PARAMS)
    prior, alpha, max_work = d("prior", EXACT_PRIOR), d("alpha", ALPHA), d("max_work", MAX_WORK)
    check(
        lambda: exact.expected_info_gain(counts, params, prior, alpha=alpha, max_work=max_work),
        d.bad,
        lambda g: finite(g, (K,), 0),
    )


# ----------------------------------------------------------------------------- perception


@st.composite
def good_cloud(draw):
    """``(points, colors)`` of P points in a 25 cm cube; some rows NaN (holes are documented)."""
    coords = st.lists(st.floats(0.0, 0.25, width=32), min_size=3 * P, max_size=3 * P)
    points = np.array(draw(coords), np.float32).reshape(P, 3)
    colors = np.array(draw(st.lists(st.floats(0, 1, width=32), min_size=3 * P, max_size=3 * P)), np.float32)
    colors = colors.reshape(P, 3)
    if draw(st.booleans()):
        points[draw(st.integers(0, P - 1))] = np.nan
    if draw(st.booleans()):
        colors[draw(st.integers(0, P - 1)), 0] = np.inf
    return points.astype(draw(st.sampled_from([np.float32, np.float64]))), colors


def bad_points(points):
    return st.sampled_from([points[:, :2], points[:0], points.astype(str), None, points[None]])


def bad_colors(colors):
    out_of_range = np.where(np.isfinite(colors), colors + 1.5, colors)
    return st.sampled_from([out_of_range, -colors - 0.1, colors[:-1], colors.astype(bool), "red"])


def colors_checked(points, valid):
    """Colours are range-checked on the rows that are used: finite points and ``valid``."""
    rows = np.all(np.isfinite(np.asarray(points, np.float64)), -1)
    return bool((rows & (True if valid is None else np.asarray(valid, bool))).any())


def _segmentation_ok(seg, k):
    for name in ("centers", "lab", "normals"):
        finite(getattr(seg, name), (k, 3))
    finite(seg.labels, (P,), -1, k - 1)
    finite(seg.counts, (k,), 0, P)
    for name in ("active", "valid", "reliable"):
        flags = np.asarray(getattr(seg, name))
        assert flags.shape == (k,) and flags.dtype == bool
    finite(seg.spatial_weight, ())


POSITIVE = st.sampled_from([10.0, 0.05, 1, np.float32(3.0)])
BAD_POSITIVE = st.sampled_from([0.0, -1.0, np.nan, np.inf, "a", np.ones(2)])
MIN_POINTS = either(
    "min_points", st.sampled_from([1, 5, np.int64(2)]), st.sampled_from([0, -1, np.nan, 2.5, True, None])
)
UP = either(
    "up",
    st.sampled_from([(0.0, 0.0, 1.0), np.array([0, 0, 1], np.float32)]),
    st.sampled_from([(0.0, 1.0), (0.0, np.nan, 1.0), ("a", "b", "c")]),
)
VALID = either(
    "valid",
    st.one_of(st.none(), st.lists(st.booleans(), min_size=P, max_size=P).map(np.array)),
    st.sampled_from([np.ones(P, np.float32), np.ones(P - 1, bool), np.ones(P, int), "all"]),
)
SEGMENTS = either("num_segments", st.just(2), st.sampled_from([0, -1, 2.0, True, None]))


def draw_cloud(data, d):
    points, colors = data.draw(good_cloud(), label="cloud")
    points = d("points", either("points", st.just(points), bad_points(points)))
    colors = d("colors", either("colors", st.just(colors), bad_colors(colors)))
    valid = d("valid", VALID)
    if d.bad["colors"] and np.shape(colors) == np.shape(points) and colors.dtype != bool:
        d.bad["colors"] = d.bad["valid"] or colors_checked(points, valid)  # out of range, on rows used
    return points, colors, valid


@SETTINGS
@given(st.data())
def test_oversegment(data):
    d = Drawn(data, 10)
    points, colors, valid = draw_cloud(data, d)
    key, num = d("key", KEY), d("num_segments", SEGMENTS)
    compactness = d("compactness", either("compactness", POSITIVE, BAD_POSITIVE))
    spacing = d("spacing", either("spacing", POSITIVE, BAD_POSITIVE))
    min_points, up = d("min_points", MIN_POINTS), d("up", UP)
    check(
        lambda: perception.oversegment(
            points, colors, num, key, valid=valid, compactness=compactness, spacing=spacing,
            iterations=2, min_points=min_points, up=up,
        ),
        d.bad,
        lambda seg: _segmentation_ok(seg, 2),
    )  # fmt: skip


PREVIOUS = perception.oversegment(
    np.linspace(0, 0.2, 3 * P, dtype=np.float32).reshape(P, 3),
    np.linspace(0, 1, 3 * P, dtype=np.float32).reshape(P, 3),
    2,
    jax.random.key(0),
    iterations=2,
)
PREVIOUS_ARG = either(
    "previous",
    st.just(PREVIOUS),
    st.sampled_from([None, {"centers": np.zeros((2, 3))}, PREVIOUS._replace(centers=np.zeros(3))]),
)


@SETTINGS
@given(st.data())
def test_track(data):
    d = Drawn(data, 7)
    points, colors, valid = draw_cloud(data, d)
    previous = d("previous", PREVIOUS_ARG)
    bandwidth = d("bandwidth", either("bandwidth", POSITIVE, BAD_POSITIVE))
    min_points, up = d("min_points", MIN_POINTS), d("up", UP)
    check(
        lambda: perception.track(
            points, colors, previous, valid=valid, iterations=2, min_points=min_points, up=up,
            bandwidth=bandwidth,
        ),
        d.bad,
        lambda seg: _segmentation_ok(seg, 2),
    )  # fmt: skip


# ------------------------------------------------------------- seeds and sweep configurations
SEED_INTS = st.one_of(
    st.integers(-(2**70), 2**70),
    st.sampled_from([0, 1, 2**31 - 1, 2**31, 2**32 - 1, 2**32, 2**32 + 1, -1, 2**63, 2**64]),
)


@SETTINGS
@given(SEED_INTS, SEED_INTS)
def test_seeds_in_the_range_give_distinct_keys_and_the_rest_are_refused(a, b):
    """The documented rule (studies.seeds): 0 <= seed <= 2**32 - 1 is accepted and its key is
    [0, seed], so two distinct accepted seeds never share a key; any other integer is refused."""
    from studies import seeds

    keys = []
    for s in (a, b):
        if 0 <= s <= seeds.SEED_MAX:
            assert seeds.check_seed(s) == s and seeds.seed(str(s)) == s
            keys.append(tuple(np.asarray(jax.random.key_data(jax.random.PRNGKey(s))).tolist()))
        else:
            with pytest.raises(ValueError, match=r"--seed .* outside \[0, 4294967295\]"):
                seeds.check_seed(s)
    if len(keys) == 2:
        assert (keys[0] == keys[1]) == (a == b)


AXIS_VALUES = {
    "seed": SEED_INTS,
    "flip": st.one_of(st.floats(0, 0.5), st.sampled_from([0.6, -0.1, 1.0])),
    "stuck": st.one_of(st.floats(0, 0.9), st.sampled_from([1.5, -0.2])),
    "objects": st.integers(0, 8),
}


@SETTINGS
@given(data=st.data())
def test_a_sweep_configuration_is_a_clear_error_or_cells_miil_study_would_run(tmp_path_factory, data):
    """Any grid over seed, flip, stuck and objects (values in and out of range, repeats, a cell
    limit) is refused with a SweepError naming a cell or the limit, or gives the full grid: one
    cell per combination, no two alike, each one's argv parsed by `miil study` into its config."""
    import itertools

    from studies import abstract_study, cli, sweep

    names = data.draw(st.lists(st.sampled_from(sorted(AXIS_VALUES)), min_size=1, max_size=3, unique=True))
    axes = {n: data.draw(st.lists(AXIS_VALUES[n], min_size=1, max_size=3)) for n in names}
    max_cells = data.draw(st.sampled_from([None, 1, 4, 27]))
    lines = ['study = "abstract"', "[base]", "trials = 2", "actions = 2", "segments = 8"]
    if max_cells is not None:
        lines += ["[sweep]", f"max_cells = {max_cells}"]
    lines += ["[axes]", *(f"{n} = [{', '.join(repr(v) for v in vs)}]" for n, vs in axes.items())]
    path = tmp_path_factory.mktemp("sweep-property") / "c.toml"
    path.write_text("\n".join(lines) + "\n")
    size = int(np.prod([len(v) for v in axes.values()]))
    try:
        config = sweep.load_config(path, cli._study_parser)
    except sweep.SweepError as e:
        message = str(e)
        event(message.split(":")[1][:30] if ":" in message else message[:30])
        assert str(path) in message and "\n" not in message
        too_many = size > (max_cells or sweep.MAX_CELLS)
        assert too_many == ("more than the limit" in message), message
        if not too_many:
            assert "cell " in message or "cells " in message, message
        return
    assert size <= (max_cells or sweep.MAX_CELLS)
    assert len(config.cells) == size == len({c.config for c in config.cells})
    parser = cli._study_parser("abstract")
    for cell, combo in zip(config.cells, itertools.product(*axes.values()), strict=True):
        assert 0 <= cell.config.seed <= 2**32 - 1
        assert {n: getattr(cell.config, n) for n in axes} == pytest.approx(
            dict(zip(axes, combo, strict=True))
        )
        assert abstract_study.config_from_args(parser.parse_args(cell.argv)) == cell.config
