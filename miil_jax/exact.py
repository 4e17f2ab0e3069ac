"""Exact inference over set partitions for small scenes (docs/model.md, section 6).

The edge-independent model (``model.edge_posterior``) lets every ``g_ij`` vary freely;
the true scene graph is a partition (transitivity holds). For ``k <= 12`` every
partition is enumerated (``exact_enum.set_partitions``) and the posterior is exact:

    log p(G | D) = log p(G) + sum_{i<j} log p(D_ij | g_ij(G)) - log Z.

Priors (``prior=``): ``"edge"`` the edge prior restricted to partitions,
``p(G) ∝ prod pi^g (1 - pi)^(1-g)`` (default); ``"uniform"``; ``"crp"`` the Ewens /
Chinese-restaurant prior ``p(G) = alpha^B prod_b (n_b - 1)! / alpha^(k rising)`` with
concentration ``alpha``.

This is the module users import: the checked entry points (inputs validated eagerly,
``ValueError`` naming the argument), built on one pass over all partitions
(``posterior_summary``), and re-exports of the traceable cores (``posterior_summary_traced``,
``expected_info_gain_traced``, ``edge_weights``: ``exact_core``, where the weight shift
and the gain computation are described), of the enumeration (``exact_enum``) and of
exact EM (``fit``: ``exact_em``). Import order: ``exact_enum <- exact_core <- exact_em <-
exact``.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from miil_jax import model
from miil_jax.exact_core import (
    PRIORS,
    PosteriorSummary,
    canonical_labels,
    chunk_scores,
    edge_weights,
    edges_to_matrix,
    expected_info_gain_traced,
    gain_chunk,
    log_edge_prior_normaliser,
    marginal_chunk,
    posterior_summary,
    posterior_summary_traced,
    prepare_inputs,
)
from miil_jax.exact_em import fit
from miil_jax.exact_enum import MAX_K, bell_number, partition_chunks, set_partitions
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
    "PosteriorSummary",
    "posterior_summary",
    "posterior_summary_traced",
    "expected_info_gain_traced",
    "edge_weights",
    "canonical_labels",
    "marginal_chunk",
    "gain_chunk",
    "log_edge_prior_normaliser",
]


def edge_marginals(counts, params: Params, prior: str = "edge", *, alpha=1.0, chunk_size=None) -> jax.Array:
    """Exact ``p(g_ij = 1 | D)`` under the partition-constrained model (docs/model.md, section 6).

    Args:
      counts: ``(k, k, 4)`` counts ``(n, N, m, M)``, ``k <= MAX_K``.
      params: ``Params``; ``pi`` is used by the ``"edge"`` prior only.
      prior: ``"edge"`` (restricted edge prior), ``"uniform"`` or ``"crp"``.
      alpha: CRP concentration (``prior="crp"`` only).
      chunk_size: partitions per chunk (default ``marginal_chunk(k)``).

    Returns:
      ``(k, k)`` symmetric, diagonal 1.
    """
    summary = posterior_summary(counts, params, prior, alpha=alpha, chunk_size=chunk_size)
    return edges_to_matrix(summary.q, summary.best_labels.shape[0])


def map_partition(counts, params: Params, prior: str = "edge", *, alpha=1.0, chunk_size=None):
    """The most probable partition: ``(labels (k,) int32 RGS, log p(G_MAP | D) ())``."""
    summary = posterior_summary(counts, params, prior, alpha=alpha, chunk_size=chunk_size)
    return summary.best_labels, summary.best_score - summary.log_norm


def partition_log_prob(labels, counts, params: Params, prior: str = "edge", *, alpha=1.0, chunk_size=None):
    """Exact ``log p(G = labels | D)`` ``()`` of one partition given as ``(k,)`` object labels."""
    summary = posterior_summary(counts, params, prior, alpha=alpha, chunk_size=chunk_size)
    k = summary.best_labels.shape[0]
    if np.shape(labels) != (k,):
        raise ValueError(f"labels must have shape ({k},); got {np.shape(labels)}")
    counts, params = jnp.asarray(counts, params.pi.dtype), model.as_params(params)
    rgs = canonical_labels(jnp.asarray(labels))[None].astype(jnp.int8)
    a, b, shift = edge_weights(counts, params, prior)
    alpha = jnp.asarray(alpha, params.pi.dtype)
    _, score = chunk_scores(rgs, jnp.ones(1, bool), jnp.concatenate([a, b]), alpha, prior)
    return score[0] + shift - summary.log_norm


def log_marginal_likelihood(counts, params: Params, prior: str = "edge", *, alpha=1.0, chunk_size=None):
    """``log p(D | params) = log sum_G p(G) p(D | G)`` ``()`` with the prior normalised.

    Binomial coefficients are left out, as in ``model.log_likelihoods``.
    """
    summary = posterior_summary(counts, params, prior, alpha=alpha, chunk_size=chunk_size)
    k, log_norm = summary.best_labels.shape[0], summary.log_norm
    if prior == "uniform":
        return log_norm - np.log(bell_number(k))
    if prior == "crp":
        return log_norm
    return log_norm - log_edge_prior_normaliser(jnp.asarray(params.pi, log_norm.dtype), k)


@partial(jax.jit, static_argnames=("prior",))
def _expected_info_gain_jit(chunks, valid, counts, params, alpha, prior):
    return expected_info_gain_traced(chunks, valid, counts, params, alpha, prior)


def expected_info_gain(
    counts, params: Params, prior: str = "edge", *, alpha=1.0, chunk_size=None
) -> jax.Array:
    """Exact expected information gain ``IG*_v`` of pushing each segment (docs/model.md, section 6).

    ``IG*_v = sum_o p(o | D, v) KL(p(G | D + (v, o)) || p(G | D))`` over all ``2^(k-1)``
    outcomes, ``p(o | D, v)`` by eq. 4, the update by docs/model.md, section 2, ``params`` fixed.

    Args:
      counts: ``(k, k, 4)``, ``k <= MAX_K``.
      params: ``Params``.
      prior, alpha: as in ``edge_marginals``.
      chunk_size: partitions per chunk (default ``gain_chunk(k)``).

    Returns:
      ``(k,)`` expected KL in nats.
    """
    k, counts, params, alpha = prepare_inputs(counts, params, prior, alpha)
    chunks, valid = partition_chunks(k, int(chunk_size or gain_chunk(k)))
    return _expected_info_gain_jit(chunks, valid, counts, params, alpha, prior)
