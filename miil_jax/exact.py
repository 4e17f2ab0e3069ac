"""Exact inference over set partitions for small scenes (MODEL-NOTES section 6).

The edge-independent model (``model.edge_posterior``) lets every ``g_ij`` vary freely;
the true scene graph is a partition (transitivity holds). For ``k <= 12`` every
partition is enumerated (``exact_enum.set_partitions``) and the posterior is exact:

    log p(G | D) = log p(G) + sum_{i<j} log p(D_ij | g_ij(G)) - log Z.

Per partition this is a product of its ``(E,)`` 0/1 edge vector with per-edge weights;
for a chunk of ``C`` partitions, ``[g, 1 - g] (C, 2E) @ [a; b] (2E,)``. The weights are
shifted per edge so that ``a, b <= 0`` (``a = l1 - max(l0, l1)``): every term of the sum is
non-positive, so float32 loses nothing to cancellation and the partitions that matter
(score near 0) are computed to full relative precision.

Priors (``prior=``): ``"edge"`` the edge prior restricted to partitions,
``p(G) ∝ prod pi^g (1 - pi)^(1-g)`` (default); ``"uniform"``; ``"crp"`` the Ewens /
Chinese-restaurant prior ``p(G) = alpha^B prod_b (n_b - 1)! / alpha^(k rising)`` with
concentration ``alpha``.

Exact gain of pushing ``v`` (``expected_info_gain``): for each of the ``O = 2^(k-1)``
outcomes ``o``, the count update of MODEL-NOTES section 2 changes the log-likelihood of
every partition by ``Delta_Go`` (pushed edges, ``theta[., 0]``, and unpushed edges whose
``M``/``m`` grow, ``theta[., 1]``), again a product ``(C, 2E) @ (2E, 2 k O)`` for all
candidates at once. ``p(o | D, v) = sum_G p(G | D) p(o | G, v)`` (eq. 4, pushed edges
only) and ``KL(p(G | D, o) || p(G | D)) = E_{p'}[Delta] - log E_p[exp Delta]``. Sums over
partitions are streaming log-sum-exps over chunks (``lax.scan``), so memory is one chunk.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from miil_jax import _checks, model
from miil_jax.exact_enum import (
    MAX_K,
    bell_number,
    default_chunk,
    edge_index,
    partition_chunks,
    same_edge_histogram,
    set_partitions,
)
from miil_jax.model import Params

__all__ = [
    "MAX_K",
    "PRIORS",
    "bell_number",
    "set_partitions",
    "edge_marginals",
    "expected_info_gain",
    "map_partition",
    "partition_log_prob",
    "log_marginal_likelihood",
    "fit",
]

PRIORS = ("edge", "uniform", "crp")
_HIGHEST = jax.lax.Precision.HIGHEST


# ----------------------------------------------------------------------------- traceable cores


def _edge_weights(counts, params, prior):
    """Shifted per-edge log weights ``a (E,)`` (g = 1), ``b (E,)`` (g = 0), both <= 0, and their shift."""
    k = counts.shape[0]
    i, j = edge_index(k)
    ll = model.log_likelihoods(counts[i, j], params.theta)  # (E, 2) [h]
    if prior == "edge":
        log_pi, log_1mpi = model.log_prob(params.pi)
        ll = ll + jnp.stack([log_1mpi, log_pi])
    top = jnp.max(ll, axis=1)
    return ll[:, 1] - top, ll[:, 0] - top, jnp.sum(top)


def _block_sizes(labels):
    """``(C, k)`` sizes of blocks ``0..k-1`` of restricted growth strings ``(C, k)``."""
    k = labels.shape[-1]
    return jnp.sum(labels[..., :, None] == jnp.arange(k, dtype=labels.dtype), axis=-2)


def _partition_log_prior(labels, alpha, prior, dtype):
    """``(C,)`` log prior of each partition beyond the edge terms (normalised for ``crp``)."""
    k = labels.shape[-1]
    if prior != "crp":
        return jnp.zeros(labels.shape[:-1], dtype)
    sizes = _block_sizes(labels).astype(dtype)
    occupied = sizes > 0
    log_fact = jnp.where(occupied, jax.lax.lgamma(jnp.maximum(sizes, 1.0)), 0.0)  # log (n_b - 1)!
    num_blocks = jnp.sum(occupied, axis=-1).astype(dtype)
    log_rising = jnp.sum(jnp.log(alpha + jnp.arange(k, dtype=dtype)))
    return num_blocks * jnp.log(alpha) + jnp.sum(log_fact, axis=-1) - log_rising


def _chunk_scores(labels, valid, weights, alpha, prior):
    """Edge matrix ``[g, 1 - g]`` ``(C, 2E)`` and shifted log joint ``(C,)`` (-inf on padding)."""
    k = labels.shape[-1]
    i, j = edge_index(k)
    dtype = weights.dtype
    g = labels[:, i] == labels[:, j]
    g2 = jnp.concatenate([g, ~g], axis=1).astype(dtype)
    score = jnp.matmul(g2, weights, precision=_HIGHEST) + _partition_log_prior(labels, alpha, prior, dtype)
    return g2, jnp.where(valid, score, -jnp.inf)


def _combine(m, parts, m_new_chunk, parts_chunk):
    """Streaming log-sum-exp: merges sums ``parts`` taken relative to ``m`` with a chunk's."""
    m_new = jnp.maximum(m, m_new_chunk)
    old, new = jnp.exp(m - m_new), jnp.exp(m_new_chunk - m_new)
    return m_new, tuple(
        p * _bcast(old, p) + c * _bcast(new, c) for p, c in zip(parts, parts_chunk, strict=True)
    )


def _bcast(scale, x):
    return scale.reshape(scale.shape + (1,) * (x.ndim - scale.ndim))


def posterior_summary(chunks, valid, counts, params, alpha, prior):
    """One pass over all partitions: edge marginals, log normaliser and the MAP partition.

    Args:
      chunks: ``(n, C, k)`` int8 labels (``exact_enum.partition_chunks``); valid ``(n, C)``.
      counts, params, alpha: as in ``edge_marginals``; prior is a static string.

    Returns:
      ``(q (E,), log_norm (), best_score (), best_labels (k,))``; ``log_norm`` is
      ``log sum_G exp(score_G)`` of the unnormalised log joint (edge prior without its normaliser).
    """
    a, b, shift = _edge_weights(counts, params, prior)
    weights = jnp.concatenate([a, b])
    e = a.shape[0]

    def body(carry, xs):
        m, z, s, best, best_labels = carry
        labels, ok = xs
        g2, score = _chunk_scores(labels, ok, weights, alpha, prior)
        mc = jnp.max(score)
        w = jnp.exp(score - mc)
        m, (z, s) = _combine(m, (z, s), mc, (jnp.sum(w), w @ g2[:, :e]))
        top = jnp.argmax(score)
        better = score[top] > best
        best_labels = jnp.where(better, labels[top].astype(jnp.int32), best_labels)
        return (m, z, s, jnp.maximum(best, score[top]), best_labels), None

    dtype = weights.dtype
    init = (
        jnp.asarray(-jnp.inf, dtype),
        jnp.zeros((), dtype),
        jnp.zeros((e,), dtype),
        jnp.asarray(-jnp.inf, dtype),
        jnp.zeros(chunks.shape[-1], jnp.int32),
    )
    (m, z, s, best, best_labels), _ = jax.lax.scan(body, init, (chunks, valid))
    return s / z, m + jnp.log(z) + shift, best + shift, best_labels


def _outcome_tables(k):
    """``(k, O, k)`` bool movement vectors: candidate ``v``, outcome bits over ``j != v``, ``o_v = 1``."""
    o = 2 ** (k - 1)
    bits = (np.arange(o)[:, None] >> np.arange(k - 1)[None, :]) & 1  # (O, k-1), bit t -> t-th other
    moved = np.ones((k, o, k), bool)
    for v in range(k):
        others = [j for j in range(k) if j != v]
        moved[v][:, others] = bits.astype(bool)
    return moved


def _outcome_weights(counts, params):
    """Shifted log-likelihood changes ``(2E, 2, k, O)`` [full update, pushed edges only] and shifts."""
    k = counts.shape[0]
    i, j = edge_index(k)
    moved = jnp.asarray(_outcome_tables(k))
    vs = jnp.broadcast_to(jnp.arange(k)[:, None], moved.shape[:2])
    inc = jax.vmap(jax.vmap(lambda v, o: model.count_increments(v, o, k)[i, j]))(vs, moved)
    ll = model.log_likelihoods(inc.astype(counts.dtype), params.theta)  # (k, O, E, 2)
    at_v = (i[None, :] == np.arange(k)[:, None]) | (j[None, :] == np.arange(k)[:, None])  # (k, E)
    ll_push = jnp.where(jnp.asarray(at_v)[:, None, :, None], ll, 0.0)
    out = []
    for x in (ll, ll_push):
        top = jnp.max(x, axis=-1)  # (k, O, E)
        w = jnp.concatenate([x[..., 1] - top, x[..., 0] - top], axis=-1)  # (k, O, 2E)
        out.append((jnp.moveaxis(w, -1, 0), jnp.sum(top, axis=-1)))
    (w_full, c_full), (w_push, c_push) = out
    return jnp.stack([w_full, w_push], axis=1), c_full, c_push


def info_gain_core(chunks, valid, counts, params, alpha, prior):
    """Exact expected KL ``(k,)`` of every candidate push (traceable; see ``expected_info_gain``).

    Precision: every log weight is taken relative to a reference partition (the MAP),
    as ``([g, 1 - g] - [g_ref, 1 - g_ref]) @ W``; the difference has few non-zero entries
    for the partitions that matter, so their relative log weights and log-likelihood
    changes are small numbers computed without cancellation, and the KL
    ``E_p'[Delta] - log E_p[exp Delta]`` is a difference of small numbers.
    """
    k = counts.shape[0]
    i, j = edge_index(k)
    ref = posterior_summary(chunks, valid, counts, params, alpha, prior)[3].astype(chunks.dtype)
    a, b, _ = _edge_weights(counts, params, prior)
    weights = jnp.concatenate([a, b])
    dtype = weights.dtype
    g_ref = ref[i] == ref[j]
    ref_g2 = jnp.concatenate([g_ref, ~g_ref]).astype(dtype)  # (2E,)
    ref_prior = _partition_log_prior(ref[None], alpha, prior, dtype)[0]
    w_out, c_full, c_push = _outcome_weights(counts, params)
    e2, o = w_out.shape[0], w_out.shape[-1]
    w_out = w_out.reshape(e2, 2 * k * o)
    ref_delta = jnp.matmul(ref_g2, w_out, precision=_HIGHEST).reshape(2, k, o)

    def body(carry, xs):
        ms, zs, m, z, y, mp, zp = carry
        labels, ok = xs
        g = labels[:, i] == labels[:, j]
        diff = jnp.concatenate([g, ~g], axis=1).astype(dtype) - ref_g2  # (C, 2E) in {-1, 0, 1}
        s = jnp.matmul(diff, weights, precision=_HIGHEST)
        s = jnp.where(ok, s + _partition_log_prior(labels, alpha, prior, dtype) - ref_prior, -jnp.inf)
        msc = jnp.max(s)
        ms, (zs,) = _combine(ms, (zs,), msc, (jnp.sum(jnp.exp(s - msc)),))
        delta = jnp.matmul(diff, w_out, precision=_HIGHEST).reshape(-1, 2, k, o)
        x = s[:, None, None] + delta[:, 0]
        mc = jnp.max(x, axis=0)
        w = jnp.exp(x - mc)
        m, (z, y) = _combine(m, (z, y), mc, (jnp.sum(w, 0), jnp.sum(w * delta[:, 0], 0)))
        xp = s[:, None, None] + delta[:, 1]
        mpc = jnp.max(xp, axis=0)
        mp, (zp,) = _combine(mp, (zp,), mpc, (jnp.sum(jnp.exp(xp - mpc), 0),))
        return (ms, zs, m, z, y, mp, zp), None

    neg, zero = jnp.full((k, o), -jnp.inf, dtype), jnp.zeros((k, o), dtype)
    init = (jnp.asarray(-jnp.inf, dtype), jnp.zeros((), dtype), neg, zero, zero, neg, zero)
    (ms, zs, m, z, y, mp, zp), _ = jax.lax.scan(body, init, (chunks, valid))
    log_zs = ms + jnp.log(zs)
    log_p_outcome = mp + jnp.log(zp) - log_zs + ref_delta[1] + c_push  # (k, O), sums to 1 over O
    kl = jnp.maximum(y / z - (m + jnp.log(z)) + log_zs, 0.0)
    return jnp.sum(jnp.exp(log_p_outcome) * kl, axis=1)


# ----------------------------------------------------------------------------- public API


def _prepare(counts, params, prior, alpha):
    k = _checks.check_counts(counts)
    if k > MAX_K:
        set_partitions(k)  # raises, naming the memory
    if prior not in PRIORS:
        raise ValueError(f"prior must be one of {PRIORS}; got {prior!r}")
    params = model.as_params(params)
    a = _checks.concrete(alpha)
    if np.ndim(alpha) != 0 or (a is not None and not (np.isfinite(a) and a > 0)):
        raise ValueError(f"alpha (the CRP concentration) must be a positive finite scalar; got {alpha!r}")
    dtype = params.pi.dtype
    return k, jnp.asarray(counts, dtype), params, jnp.asarray(alpha, dtype)


@partial(jax.jit, static_argnames=("prior",))
def _summary_jit(chunks, valid, counts, params, alpha, prior):
    return posterior_summary(chunks, valid, counts, params, alpha, prior)


@partial(jax.jit, static_argnames=("prior",))
def _gain_jit(chunks, valid, counts, params, alpha, prior):
    return info_gain_core(chunks, valid, counts, params, alpha, prior)


def marginal_chunk(k: int) -> int:
    """Default partitions per chunk of the marginal pass (``(C, 2E)`` at about 4M entries)."""
    return default_chunk(k, k * (k - 1))


def gain_chunk(k: int) -> int:
    """Default partitions per chunk of the gain pass (``(C, 2 k 2^(k-1))`` at about 4M entries)."""
    return default_chunk(k, k * 2**k)


def _summary(counts, params, prior, alpha, chunk_size):
    k, counts, params, alpha = _prepare(counts, params, prior, alpha)
    chunks, valid = partition_chunks(k, int(chunk_size or marginal_chunk(k)))
    return k, _summary_jit(chunks, valid, counts, params, alpha, prior)


def _to_matrix(q_edges, k):
    i, j = edge_index(k)
    q = jnp.ones((k, k), q_edges.dtype).at[i, j].set(q_edges)
    return q.at[j, i].set(q_edges)


def edge_marginals(counts, params: Params, prior: str = "edge", *, alpha=1.0, chunk_size=None) -> jax.Array:
    """Exact ``p(g_ij = 1 | D)`` under the partition-constrained model (MODEL-NOTES section 6).

    Args:
      counts: ``(k, k, 4)`` counts ``(n, N, m, M)``, ``k <= MAX_K``.
      params: ``Params``; ``pi`` is used by the ``"edge"`` prior only.
      prior: ``"edge"`` (restricted edge prior), ``"uniform"`` or ``"crp"``.
      alpha: CRP concentration (``prior="crp"`` only).
      chunk_size: partitions per chunk (default ``marginal_chunk(k)``).

    Returns:
      ``(k, k)`` symmetric, diagonal 1.
    """
    k, (q, _, _, _) = _summary(counts, params, prior, alpha, chunk_size)
    return _to_matrix(q, k)


def map_partition(counts, params: Params, prior: str = "edge", *, alpha=1.0, chunk_size=None):
    """The most probable partition: ``(labels (k,) int32 RGS, log p(G_MAP | D) ())``."""
    _, (_, log_norm, best, labels) = _summary(counts, params, prior, alpha, chunk_size)
    return labels, best - log_norm


def canonical_labels(labels: jax.Array) -> jax.Array:
    """Relabels any ``(k,)`` object labels as the restricted growth string of their partition."""
    same = labels[:, None] == labels[None, :]
    first = jnp.argmax(same, axis=1)  # first segment of each segment's block
    is_first = first == jnp.arange(labels.shape[0])
    return (jnp.cumsum(is_first) - 1)[first].astype(jnp.int32)


def partition_log_prob(labels, counts, params: Params, prior: str = "edge", *, alpha=1.0, chunk_size=None):
    """Exact ``log p(G = labels | D)`` ``()`` of one partition given as ``(k,)`` object labels."""
    k, (_, log_norm, _, _) = _summary(counts, params, prior, alpha, chunk_size)
    if np.shape(labels) != (k,):
        raise ValueError(f"labels must have shape ({k},); got {np.shape(labels)}")
    counts, params = jnp.asarray(counts, params.pi.dtype), model.as_params(params)
    rgs = canonical_labels(jnp.asarray(labels))[None].astype(jnp.int8)
    a, b, shift = _edge_weights(counts, params, prior)
    alpha = jnp.asarray(alpha, params.pi.dtype)
    _, score = _chunk_scores(rgs, jnp.ones(1, bool), jnp.concatenate([a, b]), alpha, prior)
    return score[0] + shift - log_norm


def log_marginal_likelihood(counts, params: Params, prior: str = "edge", *, alpha=1.0, chunk_size=None):
    """``log p(D | params) = log sum_G p(G) p(D | G)`` ``()`` with the prior normalised.

    Binomial coefficients are left out, as in ``model.log_likelihoods``.
    """
    k, (_, log_norm, _, _) = _summary(counts, params, prior, alpha, chunk_size)
    if prior == "uniform":
        return log_norm - np.log(bell_number(k))
    if prior == "crp":
        return log_norm
    return log_norm - log_edge_prior_normaliser(jnp.asarray(params.pi, log_norm.dtype), k)


def log_edge_prior_normaliser(pi, k: int):
    """``log sum_G pi^s(G) (1 - pi)^(E - s(G))`` over partitions (``exact_enum.same_edge_histogram``)."""
    hist = same_edge_histogram(k)
    s = np.arange(hist.shape[0])
    log_hist = np.where(hist > 0, np.log(np.maximum(hist, 1.0)), -np.inf)
    log_pi, log_1mpi = model.log_prob(pi)
    return jax.nn.logsumexp(jnp.asarray(log_hist, log_pi.dtype) + s * log_pi + (s[-1] - s) * log_1mpi)


def expected_info_gain(
    counts, params: Params, prior: str = "edge", *, alpha=1.0, chunk_size=None
) -> jax.Array:
    """Exact expected information gain ``IG*_v`` of pushing each segment (MODEL-NOTES section 6).

    ``IG*_v = sum_o p(o | D, v) KL(p(G | D + (v, o)) || p(G | D))`` over all ``2^(k-1)``
    outcomes, ``p(o | D, v)`` by eq. 4, the update by MODEL-NOTES section 2, ``params`` fixed.

    Args:
      counts: ``(k, k, 4)``, ``k <= MAX_K``.
      params: ``Params``.
      prior, alpha: as in ``edge_marginals``.
      chunk_size: partitions per chunk (default ``gain_chunk(k)``).

    Returns:
      ``(k,)`` expected KL in nats.
    """
    k, counts, params, alpha = _prepare(counts, params, prior, alpha)
    chunks, valid = partition_chunks(k, int(chunk_size or gain_chunk(k)))
    return _gain_jit(chunks, valid, counts, params, alpha, prior)


def fit(counts, params: Params | None = None, **options) -> Params:
    """Exact EM (``exact_em.fit``): exact marginals, eq. 5 for theta, restricted-prior ``pi`` by optax."""
    from miil_jax import exact_em  # exact_em imports this module

    return exact_em.fit(counts, params, **options)
