"""Parameter estimation by expectation-maximisation (paper III-D/E; docs/model.md, section 4).

E-step: the edge-independent posterior ``q`` (``model.edge_posterior``). M-step (eq. 5):

    theta[h, 0] = sum w_h n / sum w_h N,   theta[h, 1] = sum w_h m / sum w_h M,
    pi = mean(q),                         w_1 = q, w_0 = 1 - q,

sums over edges ``i < j``. With a ``BetaPrior`` the M-step is the MAP update
(pseudo-counts ``a - 1`` and ``b - 1`` added to numerator and denominator), which tames
the paper's bootstrapping problem when few actions have been seen. A denominator of zero
keeps the previous value. The label convention ``theta[1, 0] > theta[0, 0]`` is
enforced by swapping ``h`` (and ``pi -> 1 - pi``) when an update violates it; under
maximum likelihood the swap leaves the likelihood unchanged.

This module is the EM map (the E- and M-steps on the dense counts or on the list of edges) and the
fit's face (``fit``, ``fit_traced``, ``fit_info_traced``); the loops that run a map (plain EM,
SQUAREM, a batch compacted as it converges) are ``miil_jax.em_loops``.
"""

from __future__ import annotations

import functools
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from miil_jax import _checks, em_loops, model
from miil_jax.em_loops import FitInfo
from miil_jax.model import Params

__all__ = [
    "METHODS",
    "DIRECTIONAL",
    "LABEL_RULES",
    "PI_UPDATES",
    "BetaPrior",
    "FitInfo",
    "check_method",
    "check_options",
    "check_prior",
    "check_rules",
    "default_prior",
    "em_step",
    "fit",
    "fit_info_traced",
    "fit_traced",
    "log_likelihood",
    "log_prior",
    "m_step",
]


class BetaPrior(NamedTuple):
    """Beta pseudo-counts for MAP-EM.

    Attributes:
      theta_a, theta_b: ``(2, 2)`` Beta(a, b) parameters of every ``theta[h, c]``.
      pi_a, pi_b: ``()`` Beta parameters of ``pi``.
    """

    theta_a: jax.Array
    theta_b: jax.Array
    pi_a: jax.Array
    pi_b: jax.Array


# default_prior()'s pseudo-counts as NumPy constants (usable while tracing).
DIRECTIONAL = BetaPrior(
    theta_a=np.asarray([[2.0, 2.0], [4.0, 4.0]]),
    theta_b=np.asarray([[4.0, 4.0], [2.0, 2.0]]),
    pi_a=np.asarray(1.5),
    pi_b=np.asarray(1.5),
)


def default_prior() -> BetaPrior:
    """Weak pseudo-counts: Beta(2, 4) on ``theta[0]`` (different objects rarely move
    together), Beta(4, 2) on ``theta[1]`` and Beta(1.5, 1.5) on ``pi`` (``DIRECTIONAL``; the
    learning configuration's prior ``"directional"``, its default).

    Worth about four observations per parameter: it keeps the first few M-steps away
    from 0 and 1 and is swamped after a handful of pushes.
    """
    return BetaPrior(*(jnp.asarray(x) for x in DIRECTIONAL))


def log_likelihood(counts: jax.Array, params: Params) -> jax.Array:
    """Marginal log-likelihood ``sum_{i<j} log sum_h p(g_ij = h) p(D_ij | h)``.

    The edge-independent model's objective; EM never decreases it. Binomial
    coefficients are dropped (they do not depend on the parameters).
    """
    ll = model.log_likelihoods(counts, params.theta)  # (K, K, 2)
    log_pi, log_1mpi = model.log_prob(params.pi)
    per_edge = jnp.logaddexp(ll[..., 1] + log_pi, ll[..., 0] + log_1mpi)
    return jnp.sum(jnp.where(model.upper_triangle(counts.shape[0]), per_edge, 0.0))


def log_prior(params: Params, prior: BetaPrior | None) -> jax.Array:
    """``log p(params)`` under ``prior`` up to a constant; 0 for maximum likelihood."""
    if prior is None:
        return jnp.zeros((), params.pi.dtype)
    log_t, log_1mt = model.log_prob(params.theta)
    log_pi, log_1mpi = model.log_prob(params.pi)
    return (
        jnp.sum((prior.theta_a - 1) * log_t + (prior.theta_b - 1) * log_1mt)
        + (prior.pi_a - 1) * log_pi
        + (prior.pi_b - 1) * log_1mpi
    )


PI_UPDATES = ("all", "observed")
LABEL_RULES = ("relabel", "none")


def m_step(
    counts: jax.Array,
    q: jax.Array,
    previous: Params,
    prior: BetaPrior | None = None,
    pi_update: str = "all",
    labels: str = "relabel",
) -> Params:
    """The M-step (eq. 5) from any edge marginals ``q`` (approximate or exact).

    Args:
      counts: ``(K, K, 4)``.
      q: ``(K, K)`` ``p(g_ij = 1 | D)``; only ``i < j`` is read.
      previous: parameters kept where a denominator is zero.
      prior: optional ``BetaPrior`` for the MAP update.
      pi_update: ``"all"`` (the paper's ``pi = mean(q)`` over every edge) or ``"observed"`` (the
        mean over edges with data, ``N + M > 0``). Under edge independence both have the same
        fixed points: an edge without data has ``q = pi`` and adds nothing to the likelihood, so
        ``"all"`` only drags ``pi`` towards its previous value by the share of such edges, and
        converges at that rate (docs/model.md, section 4). Only for approximate ``q``: exact
        marginals of unobserved edges are not ``pi``.
      labels: ``"relabel"`` swaps the labels ``h`` (``theta``'s rows and ``pi -> 1 - pi``) when
        ``theta[1, 0] < theta[0, 0]``; ``"none"`` leaves them.

    Returns:
      ``Params`` (with ``theta[1, 0] >= theta[0, 0]`` under ``"relabel"``).
    """
    K = counts.shape[0]
    upper = model.upper_triangle(K).astype(q.dtype)
    w = jnp.stack([(1 - q) * upper, q * upper])  # (2, K, K) indexed [h]
    sums = jnp.einsum("hij,ijc->hc", w, counts)  # (2, 4): (n, N, m, M) weighted per h
    if pi_update == "observed":
        seen = upper * ((counts[..., 1] + counts[..., 3]) > 0)
        q_sum, num_edges = jnp.sum(q * seen), jnp.sum(seen)
    else:
        q_sum = jnp.sum(q * upper)
        num_edges = jnp.asarray(K * (K - 1) / 2, q.dtype)
    return _m_step_from_sums(sums, q_sum, num_edges, previous, prior, labels)


def _m_step_from_sums(sums, q_sum, num_edges, previous, prior, labels):
    """The M-step's ratios from its sums: ``sums`` ``(2, 4)`` the counts ``(n, N, m, M)`` weighted by
    ``w_h``, ``q_sum`` and ``num_edges`` pi's numerator and denominator (``m_step``)."""
    num = sums[:, 0::2]  # (2, 2) [h, c]: n, m
    den = sums[:, 1::2]  # N, M
    if prior is not None:
        num = num + prior.theta_a - 1
        den = den + prior.theta_a + prior.theta_b - 2
        q_sum = q_sum + prior.pi_a - 1
        num_edges = num_edges + prior.pi_a + prior.pi_b - 2
    theta = jnp.where(den > 0, num / jnp.where(den > 0, den, 1), previous.theta)
    pi = jnp.where(num_edges > 0, q_sum / num_edges, previous.pi)
    theta, pi = jnp.clip(theta, 0.0, 1.0), jnp.clip(pi, 0.0, 1.0)
    swap = (theta[1, 0] < theta[0, 0]) & (labels == "relabel")
    theta = jnp.where(swap, theta[::-1], theta)
    pi = jnp.where(swap, 1 - pi, pi)
    return Params(theta.astype(previous.theta.dtype), pi.astype(previous.pi.dtype))


def em_step(
    counts: jax.Array,
    params: Params,
    prior: BetaPrior | None = None,
    pi_update: str = "all",
    labels: str = "relabel",
) -> Params:
    """One EM iteration: E-step ``q = edge_posterior``, then ``m_step`` (``pi_update``, ``labels``:
    its rules)."""
    q = jax.nn.sigmoid(model.log_odds(counts, params))
    return m_step(counts, q, params, prior, pi_update=pi_update, labels=labels)


METHODS = ("plain", "squarem")


def _plain_traced(counts, params, prior, num_iters, tol, pi_update="all", labels="relabel"):
    """Plain EM on the dense counts: ``em_step`` until a step moves no parameter by more than ``tol``."""

    def step(p):
        return em_step(counts, p, prior, pi_update=pi_update, labels=labels), None

    return em_loops.run(em_loops.PLAIN, step, params, num_iters, tol)


def _objective_pieces(counts):
    """What ``_em_map`` needs of the counts besides themselves: the upper-triangle mask ``(K, K)``
    and the counts summed over the edges ``i < j`` ``(4,)``."""
    upper = model.upper_triangle(counts.shape[0])
    return upper, jnp.sum(jnp.where(upper[..., None], counts, 0.0), axis=(0, 1))


def _objective_from(total, num_edges, softplus_sum, params, prior):
    """The objective ``log_likelihood + log_prior`` from the E-step's log-odds ``L``: per edge
    ``log sum_h p(h) p(D | h) = log p(D | 0) + log(1 - pi) + softplus(L)``, and
    ``sum_{i<j} log p(D_ij | 0)`` is one dot product of the counts summed over the edges, ``total``."""
    log_t, log_1mt = model.log_prob(params.theta[0])
    _, log_1mpi = model.log_prob(params.pi)
    w0 = jnp.stack([log_t[0] - log_1mt[0], log_1mt[0], log_t[1] - log_1mt[1], log_1mt[1]])
    ll = total @ w0 + num_edges * log_1mpi + softplus_sum
    return ll + log_prior(params, prior)


def _em_map(counts, upper, upper_sum, params, prior, pi_update="all", labels="relabel"):
    """One EM step and the objective at its start: ``(em_step(params), objective(params))``
    (``_objective_from``) on the dense ``(K, K, 4)`` counts (``implementation="dense"``)."""
    logit = model.log_odds(counts, params)
    new = m_step(counts, jax.nn.sigmoid(logit), params, prior, pi_update=pi_update, labels=labels)
    num_edges = counts.shape[0] * (counts.shape[0] - 1) / 2
    softplus_sum = jnp.sum(jnp.where(upper, jax.nn.softplus(logit), 0.0))
    return new, _objective_from(upper_sum, num_edges, softplus_sum, params, prior)


class _Edges(NamedTuple):
    """A refit's counts as the list of its edges ``i < j`` (``implementation`` ``"edges"`` and
    ``"compact"``): each EM step reads ``E = K (K - 1) / 2`` edges, not the dense ``K^2``."""

    rows: jax.Array  # (5, E) n, N, m, M of every edge i < j, then 1.0 where N + M > 0 (seen)
    num_seen: jax.Array  # () the edges seen (pi's M-step over the edges with data)
    total: jax.Array  # (4,) the counts summed over the edges


def _edges(counts) -> _Edges:
    """The ``_Edges`` of ``(K, K, 4)`` counts (their upper triangle)."""
    i, j = np.triu_indices(counts.shape[0], 1)
    c = counts[i, j].T  # (4, E)
    seen = ((c[1] + c[3]) > 0).astype(c.dtype)
    rows = jnp.concatenate([c, seen[None]])
    return _Edges(rows=rows, num_seen=jnp.sum(seen), total=jnp.sum(c, axis=1))


def _edge_map(edges: _Edges, params, prior, pi_update="all", labels="relabel"):
    """``_em_map`` over the edge list: the same EM step and objective, with one exponential and one
    ``log1p`` per edge for both the E-step's ``q = sigmoid(L)`` and the objective's ``softplus(L)``,
    and the M-step's sums as two matrix-vector products, ``rows @ q`` and ``counts @ (1 - q)`` (on
    XLA's CPU backend a SQUAREM cycle 1.5-2.2x faster than with the weighted sums written out, in a
    batch of 100, and 7x in a batch of one; docs/benchmarks.md). Equal to the dense form to float
    rounding (the sums run in another order)."""
    rows = edges.rows
    c = rows[:4]
    w, b = model.log_odds_weights(params)
    logit = w[0] * c[0] + w[1] * c[1] + w[2] * c[2] + w[3] * c[3] + b  # (E,)
    e = jnp.exp(-jnp.abs(logit))
    q = jnp.where(logit >= 0, 1.0, e) / (1 + e)
    highest = jax.lax.Precision.HIGHEST  # full float32 also where a product may run in TF32 (GPUs)
    by_q = jnp.matmul(rows, q, precision=highest)  # (5,): the counts and the seen edges weighted by q
    by_1mq = jnp.matmul(c, 1 - q, precision=highest)  # (4,)
    sums = jnp.stack([by_1mq, by_q[:4]])  # (2, 4) per h
    if pi_update == "observed":
        q_sum, num_edges = by_q[4], edges.num_seen
    else:
        q_sum, num_edges = jnp.sum(q), jnp.asarray(c.shape[1], q.dtype)
    new = _m_step_from_sums(sums, q_sum, num_edges, params, prior, labels)
    softplus_sum = jnp.sum(jnp.maximum(logit, 0.0) + jnp.log1p(e))
    return new, _objective_from(edges.total, c.shape[1], softplus_sum, params, prior)


def _squarem_traced(counts, params, prior, num_iters, tol, pi_update="all", labels="relabel"):
    """SQUAREM (``em_loops.SQUAREM``: Varadhan and Roland 2008, scheme S3, in logit space, with its
    safeguards and per-trial stopping) on the dense EM map ``_em_map``. Under ``vmap`` the loop runs
    until every trial of the batch has finished (``implementation="compact"`` avoids that)."""
    upper, upper_sum = _objective_pieces(counts)
    em_map = partial(_em_map, counts, upper, upper_sum, prior=prior, pi_update=pi_update, labels=labels)
    return em_loops.run(em_loops.SQUAREM, em_map, params, num_iters, tol)


IMPLEMENTATIONS = ("compact", "edges", "dense")


def _edge_fit(counts, params, prior, num_iters, tol, method, pi_update, labels):
    """One fit over the edge list (``implementation="edges"``; ``"compact"`` outside ``vmap``)."""
    em_map = partial(_edge_map, _edges(counts), prior=prior, pi_update=pi_update, labels=labels)
    return em_loops.run(em_loops.LOOPS[method], em_map, params, num_iters, tol)


@functools.cache
def _compact_fit(method: str, pi_update: str, labels: str):
    """``_edge_fit`` for one trial, and under ``vmap`` the batch compacted as it converges
    (``em_loops.compacted``): ``jax.custom_batching.custom_vmap``, so callers write the one-trial fit and
    batch it with ``vmap`` as before."""
    loop = em_loops.LOOPS[method]
    em_map = partial(_edge_map, pi_update=pi_update, labels=labels)

    def one(counts, params, prior, num_iters, tol):
        return _edge_fit(counts, params, prior, num_iters, tol, method, pi_update, labels)

    fit = jax.custom_batching.custom_vmap(one)

    @fit.def_vmap
    def rule(axis_size, in_batched, counts, params, prior, num_iters, tol):
        counts_b, params_b, prior_b, iters_b, tol_b = in_batched
        spread = lambda x, b: x if b else jnp.broadcast_to(x, (axis_size, *jnp.shape(x)))  # noqa: E731
        edges = (
            jax.vmap(_edges)(counts)
            if counts_b
            else jax.tree_util.tree_map(partial(spread, b=False), _edges(counts))
        )
        params = jax.tree_util.tree_map(spread, params, params_b)
        trials, shared = {"edges": edges}, {}
        for name, value, batched in (("num_iters", num_iters, iters_b), ("tol", tol, tol_b)):
            (trials if batched else shared)[name] = value
        if prior is not None and any(jax.tree_util.tree_leaves(prior_b)):
            trials["prior"] = jax.tree_util.tree_map(spread, prior, prior_b)
        else:
            shared["prior"] = prior
        carry = jax.vmap(loop.init)(params)
        widths = em_loops.compaction_widths(axis_size)
        carry = em_loops.compacted(loop, em_map, trials, shared, carry, widths)
        tol_all = trials.get("tol", shared.get("tol"))
        out = jax.vmap(loop.result, in_axes=(0, 0 if "tol" in trials else None))(carry, tol_all)
        return out, jax.tree_util.tree_map(lambda _: True, out)

    return fit


def fit_info_traced(
    counts,
    params,
    prior,
    num_iters,
    tol,
    method: str = "plain",
    pi_update: str = "all",
    labels: str = "relabel",
    implementation: str = "compact",
):
    """``fit(..., return_info=True)`` without input checks: ``(Params, FitInfo)``. ``num_iters`` may
    be traced (an int32 scalar).

    ``implementation`` says how, not what: ``"compact"`` (default) runs EM over the list of edges
    ``i < j`` and, under ``vmap``, compacts the batch as its trials converge, so that the batch does
    not wait for its slowest trial (``em_loops.compacted``); ``"edges"`` the same steps batched by plain
    ``vmap`` (every trial's loop runs until the slowest is done); ``"dense"`` the code before
    issue 36, on the dense ``(K, K, 4)`` counts, plainly batched. All three take the same steps
    and agree to float rounding (docs/model.md, section 4)."""
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}; got {method!r}")
    if implementation == "dense":
        fit = _plain_traced if method == "plain" else _squarem_traced
        return fit(
            counts=counts,
            params=params,
            prior=prior,
            num_iters=num_iters,
            tol=tol,
            pi_update=pi_update,
            labels=labels,
        )
    if implementation == "edges":
        return _edge_fit(counts, params, prior, num_iters, tol, method, pi_update, labels)
    if implementation == "compact":
        fit = _compact_fit(method, pi_update, labels)
        return fit(
            counts, params, prior, jnp.asarray(num_iters, jnp.int32), jnp.asarray(tol, params.pi.dtype)
        )
    raise ValueError(f"implementation must be one of {IMPLEMENTATIONS}; got {implementation!r}")


def fit_traced(
    counts,
    params,
    prior,
    num_iters,
    tol,
    method: str = "plain",
    pi_update: str = "all",
    labels: str = "relabel",
):
    """``fit`` without input checks, for use inside a caller's ``jit``/``vmap``."""
    return fit_info_traced(
        counts=counts,
        params=params,
        prior=prior,
        num_iters=num_iters,
        tol=tol,
        method=method,
        pi_update=pi_update,
        labels=labels,
    )[0]


_fit_jit = _checks.jitted(
    fit_info_traced, static_argnames=("num_iters", "method", "pi_update", "labels", "implementation")
)


def fit(
    counts: jax.Array,
    params: Params | None = None,
    *,
    prior: BetaPrior | None = None,
    num_iters: int = 100,
    tol: float = 1e-6,
    method: str = "plain",
    pi_update: str = "all",
    labels: str = "relabel",
    return_info: bool = False,
):
    """Fits ``Params`` to the counts by EM (docs/model.md, section 4).

    Args:
      counts: ``(K, K, 4)`` counts ``(n, N, m, M)``.
      params: starting point; ``model.default_params()`` when None. The planner restarts EM from
        its initial parameters after every action (``planner.update``).
      prior: None for maximum likelihood (the paper), or a ``BetaPrior`` for MAP-EM
        (``default_prior()`` gives the documented weak pseudo-counts).
      num_iters: maximum number of EM steps, an integer >= 0.
      tol: stop once no parameter changes by more than ``tol`` (finite, >= 0) in one EM step.
      method: ``"plain"`` (default): one EM step after another, the reference. ``"squarem"``:
        EM accelerated by SQUAREM (``em_loops.SQUAREM``), cycles of three EM steps with safeguards
        that never let a cycle lower the objective below plain EM's; it reaches plain EM's fixed
        point in fewer steps, but where plain EM is stopped by ``num_iters`` far from it (often,
        on the study's counts) it returns another, better-fitting point (docs/model.md, section 4).
      pi_update: ``m_step``'s rule for ``pi``: ``"all"`` (the paper's mean over every edge) or
        ``"observed"`` (over edges with data: the same fixed points, reached much faster).
      labels: ``m_step``'s label rule, ``"relabel"`` (keep ``theta[1, 0] >= theta[0, 0]``) or ``"none"``.
      return_info: also return a ``FitInfo`` (iterations, EM steps, converged).

    Returns:
      The fitted ``Params`` (with a ``FitInfo`` when ``return_info``). jit- and vmap-able
      (``num_iters`` and ``method`` are static).

    Raises:
      ValueError: naming ``counts``, ``params``, ``prior``, ``num_iters``, ``tol`` or ``method``.
    """
    params = model.default_params() if params is None else model.as_params(params)
    _checks.check_counts(counts, dtype=params.pi.dtype)
    num_iters, tol = check_options(num_iters, tol)
    method = check_method(method)
    pi_update, labels = check_rules(pi_update, labels)
    if prior is not None:
        check_prior(prior, params.pi.dtype)
        prior = BetaPrior(*(jnp.asarray(x, params.pi.dtype) for x in prior))
    counts = jnp.asarray(counts, params.pi.dtype)
    fitted, info = _fit_jit(
        counts=counts,
        params=params,
        prior=prior,
        num_iters=num_iters,
        tol=jnp.asarray(tol, params.pi.dtype),
        method=method,
        pi_update=pi_update,
        labels=labels,
    )
    return (fitted, info) if return_info else fitted


def check_method(method) -> str:
    """Validates EM's ``method`` (one of ``METHODS``) and returns it."""
    if not isinstance(method, str) or method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}; got {method!r}")
    return method


def check_rules(pi_update, labels) -> tuple[str, str]:
    """Validates ``m_step``'s ``pi_update`` (one of ``PI_UPDATES``) and ``labels`` (one of
    ``LABEL_RULES``); returns them."""
    if not isinstance(pi_update, str) or pi_update not in PI_UPDATES:
        raise ValueError(f"pi_update must be one of {PI_UPDATES}; got {pi_update!r}")
    if not isinstance(labels, str) or labels not in LABEL_RULES:
        raise ValueError(f"labels must be one of {LABEL_RULES}; got {labels!r}")
    return pi_update, labels


def check_options(num_iters, tol):
    """Validates EM's ``num_iters`` (an integer >= 0) and ``tol`` (a finite number >= 0).

    Returns ``(num_iters, tol)`` with ``num_iters`` a Python int; ``tol`` may be a tracer.
    """
    num_iters = _checks.check_int(num_iters, "num_iters", 0)
    _checks.check_scalar(tol, "tol", minimum=0)
    return num_iters, tol


def check_prior(prior: BetaPrior, dtype=None, name: str = "prior") -> None:
    """Raises ``ValueError`` unless ``prior`` is a ``BetaPrior`` of the right shapes, pseudo-counts
    finite and >= 1, with ``a + b`` far below the largest number of ``dtype`` (default
    ``jnp.result_type(float)``), so that the M-step's sums cannot overflow."""
    if not isinstance(prior, BetaPrior):
        raise ValueError(f"{name} must be an em.BetaPrior or None; got {type(prior).__name__}")
    dtype = jnp.result_type(float) if dtype is None else dtype
    largest = float(jnp.finfo(dtype).max) / 4
    for field, shape in (("theta_a", (2, 2)), ("theta_b", (2, 2)), ("pi_a", ()), ("pi_b", ())):
        x, label = getattr(prior, field), f"{name}.{field}"
        if _checks.shape_of(x, label) != shape:
            raise ValueError(f"{label} must have shape {shape}; got {jnp.shape(x)}")
        _checks.check_real(x, label)
        v = _checks.concrete(x)
        if v is None:
            continue
        v = v.astype(np.float64)
        if not np.all(np.isfinite(v)):
            raise ValueError(f"{label} must be finite; got {v.tolist()}")
        if not (v >= 1).all():
            raise ValueError(f"{label} must be >= 1 (a mode inside [0, 1]); got {v.tolist()}")
        if not (v <= largest).all():
            raise ValueError(f"{label} must be at most {largest:.3g} (the M-step's sums would overflow)")
