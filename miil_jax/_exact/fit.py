"""Exact EM over set partitions (docs/model.md, sections 4 and 6).

E-step: exact edge marginals ``p(g_ij = 1 | D)`` (``_exact.core.posterior_summary``). M-step for
``theta``: eq. 5 needs only edge marginals, so ``em.m_step`` is reused unchanged. M-step
for the prior's ``pi`` under the restricted edge prior
``p(G | pi) = pi^s (1 - pi)^(E - s) / Z(pi)``, ``s = s(G)`` the number of same-object edges:

    Q(pi) = S log pi + (E - S) log(1 - pi) - log Z(pi),   S = sum_{i<j} p(g_ij = 1 | D),

whose optimum matches moments, ``E_{p(G | pi)}[s] = S``; ``Z`` has no closed form but
depends on a partition only through ``s``, so ``log Z`` is a log-sum-exp over ``E + 1``
values (``_exact.enum.log_same_edge_histogram``). ``Q`` is concave in ``logit(pi)``; it is
maximised by Adam (optax) on the logit. Under ``"uniform"`` and ``"crp"`` priors ``pi``
is unused and kept.

Imports ``_exact.core`` and ``_exact.enum`` only; ``exact`` re-exports ``fit``.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import optax

from miil_jax import _checks, em, model
from miil_jax._exact.core import edges_to_matrix, posterior_summary, prepare_inputs
from miil_jax._exact.enum import log_same_edge_histogram
from miil_jax.model import Params

__all__ = ["fit_restricted_pi", "em_step", "fit"]


def _pi_objective(logit, expected_same, log_hist):
    s = jnp.arange(log_hist.shape[0], dtype=logit.dtype)
    num_edges = s[-1]
    log_pi, log_1mpi = jax.nn.log_sigmoid(logit), jax.nn.log_sigmoid(-logit)
    log_z = jax.nn.logsumexp(log_hist + s * log_pi + (num_edges - s) * log_1mpi)
    return expected_same * log_pi + (num_edges - expected_same) * log_1mpi - log_z


@partial(jax.jit, static_argnames=("num_steps",))
def _fit_pi(expected_same, log_hist, pi_init, learning_rate, num_steps):
    optimizer = optax.adam(learning_rate)
    logit0 = jnp.log(pi_init) - jnp.log1p(-pi_init)
    grad = jax.grad(lambda x: -_pi_objective(x, expected_same, log_hist))

    def step(carry, _):
        x, state = carry
        updates, state = optimizer.update(grad(x), state)
        return (jnp.clip(optax.apply_updates(x, updates), -30.0, 30.0), state), None

    (logit, _), _ = jax.lax.scan(step, (logit0, optimizer.init(logit0)), None, length=num_steps)
    return jax.nn.sigmoid(logit)


def fit_restricted_pi(expected_same, k: int, pi_init=0.5, *, num_steps: int = 300, learning_rate=0.1):
    """Maximises ``Q(pi)`` (module docstring) by Adam on ``logit(pi)``.

    Args:
      expected_same: ``()`` expected number of same-object edges ``S`` in ``[0, E]``.
      k: number of segments.
      pi_init: starting value in ``(0, 1)``.
      num_steps: Adam steps (static).
      learning_rate: Adam step size on the logit.

    Returns:
      ``()`` fitted ``pi``.
    """
    log_hist = jnp.asarray(log_same_edge_histogram(k), jnp.float32)  # checks k
    _checks.check_scalar(expected_same, "expected_same", minimum=0)
    _checks.check_probability(pi_init, "pi_init", ())
    num_steps = _checks.check_int(num_steps, "num_steps", 0)
    _checks.check_positive(learning_rate, "learning_rate")
    pi_init = jnp.clip(jnp.asarray(pi_init, jnp.float32), 1e-6, 1 - 1e-6)
    return _fit_pi(
        expected_same=jnp.asarray(expected_same, jnp.float32),
        log_hist=log_hist,
        pi_init=pi_init,
        learning_rate=learning_rate,
        num_steps=num_steps,
    )


def em_step(counts, params: Params, prior: str = "edge", *, alpha=1.0, theta_prior=None, pi_steps: int = 300):
    """One exact EM iteration: exact marginals, then ``em.m_step`` for theta and ``fit_restricted_pi``."""
    k, counts, params, alpha = prepare_inputs(counts, params, prior, alpha)
    if theta_prior is not None:
        em.check_prior(theta_prior, params.pi.dtype, "theta_prior")
    pi_steps = _checks.check_int(pi_steps, "pi_steps", 0)
    q_edges = posterior_summary(counts, params, prior, alpha=alpha).q
    new = em.m_step(counts, edges_to_matrix(q_edges, k), params, theta_prior)
    pi = params.pi
    if prior == "edge":
        pi = fit_restricted_pi(jnp.sum(q_edges), k, params.pi, num_steps=pi_steps).astype(params.pi.dtype)
    return Params(new.theta, pi)


def fit(
    counts,
    params: Params | None = None,
    *,
    prior: str = "edge",
    alpha=1.0,
    theta_prior: em.BetaPrior | None = None,
    num_iters: int = 50,
    tol: float = 1e-6,
    pi_steps: int = 300,
) -> Params:
    """Exact EM: iterates ``em_step`` until no parameter moves by more than ``tol``.

    Args:
      counts: ``(k, k, 4)``, ``k <= MAX_K``.
      params: starting point (``model.default_params()`` when None).
      prior: partition prior (``"edge"``, ``"uniform"``, ``"crp"``); ``pi`` is fitted under ``"edge"`` only.
      alpha: CRP concentration.
      theta_prior: optional ``em.BetaPrior`` on theta (MAP-EM); its ``pi`` part is not used.
      num_iters: maximum iterations (a Python loop over jitted steps), an integer >= 0.
      tol: convergence threshold on ``max |change|`` of theta and pi, finite and >= 0.
      pi_steps: Adam steps of the ``pi`` update, an integer >= 0.

    Returns:
      Fitted ``Params``.

    Raises:
      ValueError: naming the argument (``counts``, ``params``, ``prior``, ``alpha``,
        ``theta_prior``, ``num_iters``, ``tol`` or ``pi_steps``), before any iteration.
    """
    params = model.default_params() if params is None else model.as_params(params)
    prepare_inputs(counts, params, prior, alpha)
    num_iters, tol = em.check_options(num_iters, tol)
    pi_steps = _checks.check_int(pi_steps, "pi_steps", 0)
    if theta_prior is not None:
        em.check_prior(theta_prior, params.pi.dtype, "theta_prior")
    for _ in range(num_iters):
        new = em_step(counts, params, prior, alpha=alpha, theta_prior=theta_prior, pi_steps=pi_steps)
        change = max(float(jnp.max(jnp.abs(new.theta - params.theta))), float(jnp.abs(new.pi - params.pi)))
        params = new
        if change <= tol:
            break
    return params
