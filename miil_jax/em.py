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
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from miil_jax import _checks, model
from miil_jax.model import Params

__all__ = [
    "BetaPrior",
    "check_options",
    "check_prior",
    "default_prior",
    "em_step",
    "fit",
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


def default_prior() -> BetaPrior:
    """Weak pseudo-counts: Beta(2, 4) on ``theta[0]`` (different objects rarely move
    together), Beta(4, 2) on ``theta[1]`` and Beta(1.5, 1.5) on ``pi``.

    Worth about four observations per parameter: it keeps the first few M-steps away
    from 0 and 1 and is swamped after a handful of pushes.
    """
    return BetaPrior(
        theta_a=jnp.asarray([[2.0, 2.0], [4.0, 4.0]]),
        theta_b=jnp.asarray([[4.0, 4.0], [2.0, 2.0]]),
        pi_a=jnp.asarray(1.5),
        pi_b=jnp.asarray(1.5),
    )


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


def m_step(counts: jax.Array, q: jax.Array, previous: Params, prior: BetaPrior | None = None) -> Params:
    """The M-step (eq. 5) from any edge marginals ``q`` (approximate or exact).

    Args:
      counts: ``(K, K, 4)``.
      q: ``(K, K)`` ``p(g_ij = 1 | D)``; only ``i < j`` is read.
      previous: parameters kept where a denominator is zero.
      prior: optional ``BetaPrior`` for the MAP update.

    Returns:
      ``Params`` with ``theta[1, 0] >= theta[0, 0]`` (labels swapped if needed).
    """
    K = counts.shape[0]
    upper = model.upper_triangle(K).astype(q.dtype)
    w = jnp.stack([(1 - q) * upper, q * upper])  # (2, K, K) indexed [h]
    sums = jnp.einsum("hij,ijc->hc", w, counts)  # (2, 4): (n, N, m, M) weighted per h
    num = sums[:, 0::2]  # (2, 2) [h, c]: n, m
    den = sums[:, 1::2]  # N, M
    q_sum = jnp.sum(q * upper)
    num_edges = jnp.asarray(K * (K - 1) / 2, q.dtype)
    if prior is not None:
        num = num + prior.theta_a - 1
        den = den + prior.theta_a + prior.theta_b - 2
        q_sum = q_sum + prior.pi_a - 1
        num_edges = num_edges + prior.pi_a + prior.pi_b - 2
    theta = jnp.where(den > 0, num / jnp.where(den > 0, den, 1), previous.theta)
    pi = jnp.where(num_edges > 0, q_sum / num_edges, previous.pi)
    theta, pi = jnp.clip(theta, 0.0, 1.0), jnp.clip(pi, 0.0, 1.0)
    swap = theta[1, 0] < theta[0, 0]
    theta = jnp.where(swap, theta[::-1], theta)
    pi = jnp.where(swap, 1 - pi, pi)
    return Params(theta.astype(previous.theta.dtype), pi.astype(previous.pi.dtype))


def em_step(counts: jax.Array, params: Params, prior: BetaPrior | None = None) -> Params:
    """One EM iteration: E-step ``q = edge_posterior``, then ``m_step``."""
    q = jax.nn.sigmoid(model.log_odds(counts, params))
    return m_step(counts, q, params, prior)


def fit_traced(counts, params, prior, num_iters: int, tol):
    """``fit`` without input checks, for use inside a caller's ``jit``/``vmap``."""

    def cond(carry):
        i, _, change = carry
        return (i < num_iters) & (change > tol)

    def body(carry):
        i, p, _ = carry
        new = em_step(counts, p, prior)
        change = jnp.maximum(jnp.max(jnp.abs(new.theta - p.theta)), jnp.abs(new.pi - p.pi))
        return i + 1, new, change

    init = (jnp.asarray(0), params, jnp.asarray(jnp.inf, params.pi.dtype))
    return jax.lax.while_loop(cond, body, init)[1]


@partial(jax.jit, static_argnames=("num_iters",))
def _fit_jit(counts, params, prior, num_iters, tol):
    return fit_traced(counts, params, prior, num_iters, tol)


def fit(
    counts: jax.Array,
    params: Params | None = None,
    *,
    prior: BetaPrior | None = None,
    num_iters: int = 100,
    tol: float = 1e-6,
) -> Params:
    """Fits ``Params`` to the counts by EM (docs/model.md, section 4).

    Args:
      counts: ``(K, K, 4)`` counts ``(n, N, m, M)``.
      params: starting point; ``model.default_params()`` when None. The planner warm-starts
        from the previous action's estimate, as Algorithm 1 does.
      prior: None for maximum likelihood (the paper), or a ``BetaPrior`` for MAP-EM
        (``default_prior()`` gives the documented weak pseudo-counts).
      num_iters: maximum number of EM iterations, an integer >= 0.
      tol: stop once no parameter changes by more than ``tol`` (finite, >= 0) in one iteration.

    Returns:
      The fitted ``Params``. jit- and vmap-able (``num_iters`` is static).

    Raises:
      ValueError: naming ``counts``, ``params``, ``prior``, ``num_iters`` or ``tol``.
    """
    params = model.default_params() if params is None else model.as_params(params)
    _checks.check_counts(counts, dtype=params.pi.dtype)
    num_iters, tol = check_options(num_iters, tol)
    if prior is not None:
        check_prior(prior, params.pi.dtype)
        prior = BetaPrior(*(jnp.asarray(x, params.pi.dtype) for x in prior))
    counts = jnp.asarray(counts, params.pi.dtype)
    return _fit_jit(counts, params, prior, num_iters, jnp.asarray(tol, params.pi.dtype))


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
