"""Traceable cores of exact inference over set partitions (docs/model.md, section 6).

The modules import in one direction only: ``_exact.enum`` (the partitions, NumPy) <-
``_exact.core`` (this module: the traceable passes, input preparation and the checked
``posterior_summary`` every other entry point builds on) <- ``_exact.fit`` (exact EM) <-
``exact`` (the public face, the only one other modules import). Names ending in ``_traced`` take prepared
arrays, do no value checks and run inside a caller's ``jit``/``vmap``/``lax.map``.

Per partition the shifted log joint is a product of its ``(E,)`` 0/1 edge vector with
per-edge weights; for a chunk of ``C`` partitions, ``[g, 1 - g] (C, 2E) @ [a; b] (2E,)``.
The weights are shifted per edge so that ``a, b <= 0`` (``a = l1 - max(l0, l1)``): every
term of the sum is non-positive, so float32 loses nothing to cancellation and the
partitions that matter (score near 0) are computed to full relative precision.

Exact gain of pushing ``v`` (``expected_info_gain_traced``): for each of the
``O = 2^(k-1)`` outcomes ``o``, the count update of docs/model.md, section 2 changes the
log-likelihood of every partition by ``Delta_Go`` (pushed edges, ``theta[., 0]``, and
unpushed edges whose ``M``/``m`` grow, ``theta[., 1]``), again a product
``(C, 2E) @ (2E, 2 k O)`` for all candidates at once. ``p(o | D, v) = sum_G p(G | D)
p(o | G, v)`` (eq. 4, pushed edges only) and ``KL(p(G | D, o) || p(G | D)) = E_{p'}[Delta]
- log E_p[exp Delta]``. Sums over partitions are streaming log-sum-exps over chunks
(``lax.scan``), so memory is one chunk.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from miil_jax import _checks, model
from miil_jax._exact.enum import (
    MAX_K,
    bell_number,
    default_chunk,
    edge_index,
    log_same_edge_histogram,
    partition_chunks,
    set_partitions,
)

__all__ = [
    "PRIORS",
    "PosteriorSummary",
    "prepare_inputs",
    "check_chunk_size",
    "marginal_chunk",
    "gain_chunk",
    "edge_weights",
    "chunk_scores",
    "posterior_summary_traced",
    "posterior_summary",
    "expected_info_gain_traced",
    "edges_to_matrix",
    "canonical_labels",
    "log_edge_prior_normaliser",
]

PRIORS = ("edge", "uniform", "crp")
_HIGHEST = jax.lax.Precision.HIGHEST


class PosteriorSummary(NamedTuple):
    """One pass over all partitions (``posterior_summary``).

    Fields:
      q: ``(E,)`` edge marginals ``p(g_ij = 1 | D)``, edges in ``_exact.enum.edge_index`` order.
      log_norm: ``()`` ``log sum_G exp(score_G)`` of the unnormalised log joint (edge prior
        without its normaliser, CRP prior normalised, uniform prior as 1 per partition).
      best_score: ``()`` the largest ``score_G`` (``best_score - log_norm`` is ``log p(G_MAP | D)``).
      best_labels: ``(k,)`` int32 restricted growth string of the MAP partition.
    """

    q: jax.Array
    log_norm: jax.Array
    best_score: jax.Array
    best_labels: jax.Array


# ----------------------------------------------------------------------------- input preparation


def prepare_inputs(counts, params, prior, alpha):
    """Validates eagerly; returns ``(k, counts, params, alpha)`` as arrays of ``params``' float dtype.

    Raises ``ValueError`` naming the argument: ``counts`` (``_checks.check_counts``; ``k``
    above ``MAX_K`` names the memory needed), ``prior`` (not in ``PRIORS``), ``params``
    (``model.as_params``), ``alpha`` (not a positive finite scalar).
    """
    k = _checks.check_counts(counts)
    if k > MAX_K:
        set_partitions(k)  # raises, naming the memory
    if not isinstance(prior, str) or prior not in PRIORS:
        raise ValueError(f"prior must be one of {PRIORS}; got {prior!r}")
    params = model.as_params(params)
    shape = _checks.shape_of(alpha, "alpha")
    a = _checks.concrete(alpha) if _checks.is_real(_checks.dtype_of(alpha, "alpha")) else np.asarray(np.nan)
    if shape != () or (a is not None and not (np.isfinite(float(a)) and float(a) > 0)):
        raise ValueError(f"alpha (the CRP concentration) must be a positive finite scalar; got {alpha!r}")
    dtype = params.pi.dtype
    return k, jnp.asarray(counts, dtype), params, jnp.asarray(alpha, dtype)


def check_chunk_size(chunk_size, k: int, default: int) -> int:
    """Partitions per chunk: ``default`` when None, else an integer >= 1, capped at ``Bell(k)``.

    Raises ``ValueError`` naming ``chunk_size`` for anything else (0, negative, a float, a bool).
    """
    if chunk_size is None:
        return int(default)
    return min(_checks.check_int(chunk_size, "chunk_size", 1), bell_number(k))


def marginal_chunk(k: int) -> int:
    """Default partitions per chunk of the marginal pass (``(C, 2E)`` at about 4M entries)."""
    return default_chunk(k, k * (k - 1))


def gain_chunk(k: int) -> int:
    """Default partitions per chunk of the gain pass (``(C, 2 k 2^(k-1))`` at about 4M entries)."""
    return default_chunk(k, k * 2**k)


# ----------------------------------------------------------------------------- per-partition scores


def edge_weights(counts, params, prior):
    """Shifted per-edge log weights ``a (E,)`` (g = 1), ``b (E,)`` (g = 0), both <= 0, and their shift."""
    k = counts.shape[0]
    i, j = edge_index(k)
    ll = model.log_likelihoods(counts[i, j], params.theta)  # (E, 2) [h]
    if prior == "edge":
        log_pi, log_1mpi = model.log_prob(params.pi)
        ll = ll + jnp.stack([log_1mpi, log_pi])[None, :]
    top = jnp.max(ll, axis=1)
    return ll[:, 1] - top, ll[:, 0] - top, jnp.sum(top)


def _block_sizes(labels):
    """``(C, k)`` sizes of blocks ``0..k-1`` of restricted growth strings ``(C, k)``."""
    k = labels.shape[-1]
    blocks = jnp.arange(k, dtype=labels.dtype)[(None,) * labels.ndim]  # (1, ..., 1, k)
    return jnp.sum(labels[..., :, None] == blocks, axis=-2)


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


def chunk_scores(labels, valid, weights, alpha, prior):
    """Edge matrix ``[g, 1 - g]`` ``(C, 2E)`` and shifted log joint ``(C,)`` (-inf where not ``valid``).

    ``labels`` ``(C, k)`` restricted growth strings, ``weights`` ``[a; b]`` ``(2E,)``
    (``edge_weights``); add the shift of ``edge_weights`` for the unnormalised log joint.
    """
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


# ----------------------------------------------------------------------------- posterior pass


def posterior_summary_traced(chunks, valid, counts, params, alpha, prior) -> PosteriorSummary:
    """One pass over all partitions: edge marginals, log normaliser and the MAP partition.

    Args:
      chunks: ``(n, C, k)`` int8 labels (``_exact.enum.partition_chunks``); valid ``(n, C)``.
      counts, params, alpha: prepared arrays (``prepare_inputs``); prior is a static string.

    Returns:
      ``PosteriorSummary(q (E,), log_norm (), best_score (), best_labels (k,))``.
    """
    a, b, shift = edge_weights(counts, params, prior)
    weights = jnp.concatenate([a, b])
    e = a.shape[0]

    def body(carry, xs):
        m, z, s, best, best_labels = carry
        labels, ok = xs
        g2, score = chunk_scores(labels=labels, valid=ok, weights=weights, alpha=alpha, prior=prior)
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
    return PosteriorSummary(s / z, m + jnp.log(z) + shift, best + shift, best_labels)


_posterior_summary_jit = _checks.jitted(posterior_summary_traced, static_argnames=("prior",))


def posterior_summary(counts, params, prior: str = "edge", *, alpha=1.0, chunk_size=None) -> PosteriorSummary:
    """The exact posterior pass, checked (docs/model.md, section 6): see ``PosteriorSummary``.

    Args:
      counts: ``(k, k, 4)`` counts ``(n, N, m, M)``, ``k <= MAX_K``.
      params: ``Params``; ``pi`` is used by the ``"edge"`` prior only.
      prior: ``"edge"`` (restricted edge prior), ``"uniform"`` or ``"crp"``.
      alpha: CRP concentration (``prior="crp"`` only).
      chunk_size: partitions per chunk, an integer >= 1 (default ``marginal_chunk(k)``; values
        above ``Bell(k)`` mean one chunk).

    Raises:
      ValueError: naming ``counts``, ``prior``, ``params``, ``alpha`` (``prepare_inputs``) or
        ``chunk_size``.
    """
    k, counts, params, alpha = prepare_inputs(counts, params, prior, alpha)
    chunks, valid = partition_chunks(k, check_chunk_size(chunk_size, k, marginal_chunk(k)))
    return _posterior_summary_jit(
        chunks=chunks, valid=valid, counts=counts, params=params, alpha=alpha, prior=prior
    )


# ----------------------------------------------------------------------------- gain pass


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


def expected_info_gain_traced(chunks, valid, counts, params, alpha, prior):
    """Exact expected KL ``(k,)`` of every candidate push (arguments as ``posterior_summary_traced``).

    The checked twin is ``exact.expected_info_gain``.

    Precision: every log weight is taken relative to a reference partition (the MAP),
    as ``([g, 1 - g] - [g_ref, 1 - g_ref]) @ W``; the difference has few non-zero entries
    for the partitions that matter, so their relative log weights and log-likelihood
    changes are small numbers computed without cancellation, and the KL
    ``E_p'[Delta] - log E_p[exp Delta]`` is a difference of small numbers.
    """
    k = counts.shape[0]
    i, j = edge_index(k)
    ref = posterior_summary_traced(
        chunks=chunks, valid=valid, counts=counts, params=params, alpha=alpha, prior=prior
    ).best_labels
    ref = ref.astype(chunks.dtype)
    a, b, _ = edge_weights(counts, params, prior)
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
        diff = jnp.concatenate([g, ~g], axis=1).astype(dtype) - ref_g2[None, :]  # (C, 2E) in {-1, 0, 1}
        s = jnp.matmul(diff, weights, precision=_HIGHEST)
        s = jnp.where(ok, s + _partition_log_prior(labels, alpha, prior, dtype) - ref_prior, -jnp.inf)
        msc = jnp.max(s)
        ms, (zs,) = _combine(ms, (zs,), msc, (jnp.sum(jnp.exp(s - msc)),))
        delta = jnp.matmul(diff, w_out, precision=_HIGHEST).reshape(-1, 2, k, o)
        x = s[:, None, None] + delta[:, 0]
        mc = jnp.max(x, axis=0)
        w = jnp.exp(x - mc[None])
        m, (z, y) = _combine(m, (z, y), mc, (jnp.sum(w, 0), jnp.sum(w * delta[:, 0], 0)))
        xp = s[:, None, None] + delta[:, 1]
        mpc = jnp.max(xp, axis=0)
        mp, (zp,) = _combine(mp, (zp,), mpc, (jnp.sum(jnp.exp(xp - mpc[None]), 0),))
        return (ms, zs, m, z, y, mp, zp), None

    neg, zero = jnp.full((k, o), -jnp.inf, dtype), jnp.zeros((k, o), dtype)
    init = (jnp.asarray(-jnp.inf, dtype), jnp.zeros((), dtype), neg, zero, zero, neg, zero)
    (ms, zs, m, z, y, mp, zp), _ = jax.lax.scan(body, init, (chunks, valid))
    log_zs = ms + jnp.log(zs)
    log_p_outcome = mp + jnp.log(zp) - log_zs + ref_delta[1] + c_push  # (k, O), sums to 1 over O
    kl = jnp.maximum(y / z - (m + jnp.log(z)) + log_zs, 0.0)
    return jnp.sum(jnp.exp(log_p_outcome) * kl, axis=1)


# ----------------------------------------------------------------------------- small helpers


def edges_to_matrix(q_edges, k):
    """``(E,)`` edges in ``_exact.enum.edge_index`` order as a ``(k, k)`` symmetric matrix, diagonal 1."""
    i, j = edge_index(k)
    q = jnp.ones((k, k), q_edges.dtype).at[i, j].set(q_edges)
    return q.at[j, i].set(q_edges)


def canonical_labels(labels: jax.Array) -> jax.Array:
    """Relabels any ``(k,)`` object labels as the restricted growth string of their partition."""
    same = labels[:, None] == labels[None, :]
    first = jnp.argmax(same, axis=1)  # first segment of each segment's block
    is_first = first == jnp.arange(labels.shape[0])
    return (jnp.cumsum(is_first) - 1)[first].astype(jnp.int32)


def log_edge_prior_normaliser(pi, k: int):
    """``log sum_G pi^s(G) (1 - pi)^(E - s(G))`` over partitions (``_exact.enum.same_edge_histogram``)."""
    log_hist = log_same_edge_histogram(k)
    s = np.arange(log_hist.shape[0])
    log_pi, log_1mpi = model.log_prob(pi)
    return jax.nn.logsumexp(jnp.asarray(log_hist, log_pi.dtype) + s * log_pi + (s[-1] - s) * log_1mpi)
