"""Expected information gain of every candidate push (paper III-C/E; docs/model.md, section 5).

Pushing ``v`` (assumed to move), segment ``i`` moves with ``r_vi = q_vi theta_10 +
(1 - q_vi) theta_00``, independently. The score is ``E_o[sum_{i<j} KL(q'_ij || q_ij)]``
with ``q'`` the edge posterior after the count update, parameters held fixed.

Every hypothetical update shifts an edge's log-odds by a constant (``model.log_odds`` is
affine in the counts), so each KL term is an elementwise function of the current
log-odds, and the expectation over all ``2^(K-1)`` outcomes collapses to

    IG_v = sum_j [r_vj P1_vj + (1 - r_vj) P0_vj]                    (edges at v)
         + (S * (R @ A)).sum(1)[v]                                   (one of i, j moved)
         + 0.5 (R * (R @ B)).sum(1)[v]                               (both moved)

with ``R[v, v] = 0`` and ``S = 1 - R`` off the diagonal (zero on it): one
``(K, K) @ (K, 2K)`` product for all candidates (docs/model.md, section 5, derives it, and says
why the shorter ``C = B - 2A`` form is not used: it subtracts large terms and loses float32
precision). ``expected_info_gain_mc`` is the paper's sampled estimate, the baseline this closed
form must agree with.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from miil_jax import _checks, model
from miil_jax.model import Params

__all__ = [
    "METHODS",
    "bernoulli_kl_logits",
    "expected_info_gain",
    "expected_info_gain_mc",
    "expected_info_gain_mc_traced",
    "expected_info_gain_reference_traced",
    "expected_info_gain_traced",
    "info_gain_terms",
    "move_probabilities",
]


def bernoulli_kl_logits(new_logit: jax.Array, old_logit: jax.Array) -> jax.Array:
    """``KL(Bern(sigmoid(a)) || Bern(sigmoid(b)))`` in nats, stable for any finite logits."""
    p = jax.nn.sigmoid(new_logit)
    log_p, log_1mp = jax.nn.log_sigmoid(new_logit), jax.nn.log_sigmoid(-new_logit)
    log_q, log_1mq = jax.nn.log_sigmoid(old_logit), jax.nn.log_sigmoid(-old_logit)
    kl = p * (log_p - log_q) + (1 - p) * (log_1mp - log_1mq)
    return jnp.maximum(kl, 0.0)  # rounding can leave a tiny negative


def move_probabilities(q: jax.Array, theta: jax.Array) -> jax.Array:
    """``R[v, i] = q_vi theta_10 + (1 - q_vi) theta_00``: ``i`` moves when ``v`` is pushed.

    The diagonal is set to zero (the pushed segment is assumed to move; its own edges
    are scored separately).
    """
    r = q * theta[1, 0] + (1 - q) * theta[0, 0]
    return jnp.where(jnp.eye(q.shape[0], dtype=bool), 0.0, r)


def info_gain_terms(counts: jax.Array, params: Params):
    """The ``O(K^2)`` pieces of the closed form.

    Returns:
      ``(R, P1, P0, A, B)``, each ``(K, K)`` with zero diagonal: move probabilities, the
      KL of a pushed edge when the other end moved / stayed, and the KL of an unpushed
      edge when one / both of its ends moved.
    """
    K = counts.shape[0]
    w, b = model.log_odds_weights(params)
    logit = counts @ w + b  # (K, K)
    off = ~jnp.eye(K, dtype=bool)

    def kl_after(shift):
        return jnp.where(off, bernoulli_kl_logits(logit + shift, logit), 0.0)

    p1 = kl_after(w[0] + w[1])  # N + 1, n + 1
    p0 = kl_after(w[1])  # N + 1
    a = kl_after(w[3])  # M + 1
    b_ = kl_after(w[2] + w[3])  # M + 1, m + 1
    r = move_probabilities(jax.nn.sigmoid(logit), params.theta)
    return r, p1, p0, a, b_


def expected_info_gain_reference_traced(counts, params, precision="highest"):
    """``expected_info_gain(method="reference")`` without input checks: the closed form term by
    term (``info_gain_terms``, four ``bernoulli_kl_logits``), the baseline of the fused form."""
    r, p1, p0, a, b = info_gain_terms(counts, params)
    pushed = jnp.sum(r * p1 + (1 - r) * p0, axis=1)
    # Unpushed edges, summed over ordered pairs with r_v = 0 removing those at v:
    #   one moved:  sum_{i != j} r_i (1 - r_j) A_ij = (S * (R @ A)).sum(1), S = 1 - R off v
    #   both moved: 0.5 sum_{i != j} r_i r_j B_ij  = 0.5 (R * (R @ B)).sum(1)
    # Every term is non-negative, so float32 loses nothing to cancellation (the
    # equivalent C = B - 2A form does). One product: R @ [A | B].
    K = r.shape[0]
    s = jnp.where(jnp.eye(K, dtype=bool), 0.0, 1 - r)
    rab = jnp.matmul(r, jnp.concatenate([a, b], axis=1), precision=precision)
    one_moved = jnp.sum(s * rab[:, :K], axis=1)
    both_moved = 0.5 * jnp.sum(r * rab[:, K:], axis=1)
    return pushed + one_moved + both_moved


def _softplus_parts(x):
    """``(e, t)`` with ``e = exp(-|x|)`` and ``t = log1p(e)``: ``softplus(+-x) = max(+-x, 0) + t`` and
    ``sigmoid(x) = where(x >= 0, 1, e) / (1 + e)``, one exponential and one logarithm for all four."""
    e = jnp.exp(-jnp.abs(x))
    return e, jnp.log1p(e)


def _kl_shifted(logit, e, t, shift):
    """``KL(sigmoid(logit + shift) || sigmoid(logit))`` from the log-sigmoids of ``logit``
    (``_softplus_parts``), computed once for every shift. With ``x = logit + shift`` and
    ``softplus`` differences split into their exact ``max`` parts and the small ``log1p`` parts,

        KL = sigmoid(x) [softplus(-logit) - softplus(-x)] + sigmoid(-x) [softplus(logit) - softplus(x)],

    ``bernoulli_kl_logits`` term by term, without cancellation when both logits are large."""
    x = logit + shift
    ex, tx = _softplus_parts(x)
    inv = 1 / (1 + ex)
    up = x >= 0
    dt = t - tx
    d_neg = (jnp.maximum(-logit, 0) - jnp.maximum(-x, 0)) + dt  # log p' - log q
    d_pos = (jnp.maximum(logit, 0) - jnp.maximum(x, 0)) + dt  # log(1 - p') - log(1 - q)
    kl = jnp.where(up, 1.0, ex) * inv * d_neg + jnp.where(up, ex, 1.0) * inv * d_pos
    return jnp.maximum(kl, 0.0)  # rounding can leave a tiny negative


def expected_info_gain_traced(counts, params, precision="highest"):
    """``expected_info_gain`` without input checks, for use inside a caller's ``jit``.

    The fused form: the log-sigmoids of the current log-odds are computed once (one exponential and
    one ``log1p`` per edge) and shared by the four KL terms (one more of each per term and edge),
    the pushed edges' terms are reduced where they are made, and ``[A | B]`` is written as one
    ``(K, 2K)`` array straight into the product ``R @ [A | B]``; on a CPU at large ``K`` the terms are
    held before the sums and the product that read them (``_held``). Equal to
    ``expected_info_gain_reference_traced`` to rounding (docs/model.md, section 5).
    """
    K = counts.shape[0]
    held = _held if K >= _HOLD_FROM and jax.default_backend() == "cpu" else (lambda x: x)
    w, b = model.log_odds_weights(params)
    logit = counts @ w + b  # (K, K)
    logit, e, t = held((logit, *_softplus_parts(logit)))
    off = ~jnp.eye(K, dtype=bool)
    q = jnp.where(logit >= 0, 1.0, e) / (1 + e)
    r = jnp.where(off, q * params.theta[1, 0] + (1 - q) * params.theta[0, 0], 0.0)
    # Edges at v: r P1 + (1 - r) P0, reduced along the row.
    p1 = _kl_shifted(logit, e, t, w[0] + w[1])  # N + 1, n + 1
    p0 = _kl_shifted(logit, e, t, w[1])  # N + 1
    pushed = jnp.sum(jnp.where(off, r * p1 + (1 - r) * p0, 0.0), axis=1)
    # Unpushed edges: A and B as two (K, K) arrays joined into the product's (K, 2K) operand. (One
    # (K, 2, K) array of both, read as (K, 2K), holds the same numbers but was 1.47 times slower than
    # the reference at K = 1024 on XLA's CPU backend: benchmarks/bench_core.py at commit e85c1a0.)
    a = jnp.where(off, _kl_shifted(logit, e, t, w[3]), 0.0)  # M + 1
    b_ = jnp.where(off, _kl_shifted(logit, e, t, w[2] + w[3]), 0.0)  # M + 1, m + 1
    r, rhs = held((r, jnp.concatenate([a, b_], axis=1)))
    rab = jnp.matmul(r, rhs, precision=precision)
    s = jnp.where(off, 1 - r, 0.0)
    one_moved = jnp.sum(s * rab[:, :K], axis=1)
    both_moved = 0.5 * jnp.sum(r * rab[:, K:], axis=1)
    return pushed + one_moved + both_moved


def _held(x):
    """``x`` computed where it stands (``lax.optimization_barrier``): on XLA's CPU backend, from
    about K = 1,024, a row sum or product that fuses the log-sigmoids and KL terms feeding it
    recomputes them in a slow loop (one KL term summed: 13 ms against 2.6 ms written out first);
    holding them makes the fused gain 18.3 ms against 28.7 ms at K = 1,024, the same numbers bit for
    bit, and would slow it at K = 240 (1.35 against 0.94 ms; docs/benchmarks.md)."""
    return jax.lax.optimization_barrier(x)


_HOLD_FROM = 768  # K from which the CPU's fused gain holds its terms (`_held`): equal at 512, faster at 1,024


METHODS = ("fused", "reference")


_expected_info_gain_jit = {  # one per method
    "fused": _checks.jitted(expected_info_gain_traced, static_argnames=("precision",)),
    "reference": _checks.jitted(expected_info_gain_reference_traced, static_argnames=("precision",)),
}


def expected_info_gain(
    counts: jax.Array, params: Params, *, precision: str = "highest", method: str = "fused"
) -> jax.Array:
    """Exact expected information gain of pushing each segment (docs/model.md, section 5).

    Args:
      counts: ``(K, K, 4)`` counts ``(n, N, m, M)``.
      params: ``Params``, held fixed over the look-ahead.
      precision: ``jax.lax.Precision`` name of the matrix product (``"highest"`` is full
        float32; ``"default"`` lets GPUs use TF32).
      method: ``"fused"`` (default; the log-sigmoids computed once, ``expected_info_gain_traced``)
        or ``"reference"`` (term by term, ``expected_info_gain_reference_traced``); equal to rounding.

    Returns:
      ``(K,)`` expected KL in nats, one per candidate push. ``O(K^3)``; jit/vmap-able.
    """
    _checks.check_counts(counts)
    params = model.as_params(params)
    if not isinstance(precision, str) or precision not in ("highest", "high", "default"):
        raise ValueError(f"precision must be 'highest', 'high' or 'default'; got {precision!r}")
    if not isinstance(method, str) or method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}; got {method!r}")
    return _expected_info_gain_jit[method](jnp.asarray(counts, params.pi.dtype), params, precision)


def expected_info_gain_mc_traced(counts: jax.Array, params: Params, key: jax.Array, num_samples: int):
    """``expected_info_gain_mc`` without input checks, for use inside a caller's ``jit``.

    For each candidate ``v``: draw ``o_i ~ Bern(r_vi)`` with ``o_v = 1``, apply the
    count update, recompute the edge posterior and sum the edge KLs; average over
    samples. Costs ``O(num_samples K^3)``.
    """
    K = counts.shape[0]
    q = jax.nn.sigmoid(model.log_odds(counts, params))
    r = move_probabilities(q, params.theta)
    old_logit = model.log_odds(counts, params)
    upper = model.upper_triangle(K)

    def one_candidate(v, key):
        p = jnp.broadcast_to(r[v], (num_samples, K))
        moved = jax.random.bernoulli(key, p, (num_samples, K)).at[:, v].set(True)

        def kl_sum(o):
            new = model.update_counts_traced(counts, v, o)
            kl = bernoulli_kl_logits(model.log_odds(new, params), old_logit)
            return jnp.sum(jnp.where(upper, kl, 0.0))

        return jnp.mean(jax.lax.map(kl_sum, moved, batch_size=min(num_samples, 64)))

    keys = jax.random.split(key, K)
    return jax.lax.map(lambda a: one_candidate(*a), (jnp.arange(K), keys))


_expected_info_gain_mc_jit = _checks.jitted(expected_info_gain_mc_traced, static_argnames=("num_samples",))


def expected_info_gain_mc(counts: jax.Array, params: Params, key: jax.Array, num_samples: int) -> jax.Array:
    """The paper's Monte-Carlo estimate of the expected information gain (III-E).

    Args:
      counts: ``(K, K, 4)``.
      params: ``Params``.
      key: a ``jax.random`` key (``jax.random.key(seed)``, or a legacy ``jax.random.PRNGKey``).
      num_samples: outcomes sampled per candidate, an integer >= 1 (static).

    Returns:
      ``(K,)`` estimates; unbiased for ``expected_info_gain``, with standard error
      ``O(1 / sqrt(num_samples))``.

    Raises:
      ValueError: naming ``counts``, ``params``, ``key`` or ``num_samples``.
    """
    _checks.check_counts(counts)
    params = model.as_params(params)
    _checks.check_key(key)
    num_samples = _checks.check_int(num_samples, "num_samples", 1)
    return _expected_info_gain_mc_jit(jnp.asarray(counts, params.pi.dtype), params, key, num_samples)
