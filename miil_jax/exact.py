"""Exact inference over set partitions for small scenes (docs/model.md, section 6).

The edge-independent model (``model.edge_posterior``) lets every ``g_ij`` vary freely;
the true scene graph is a partition (transitivity holds). For ``k <= 12`` every
partition is enumerated (``set_partitions``) and the posterior is exact:

    log p(G | D) = log p(G) + sum_{i<j} log p(D_ij | g_ij(G)) - log Z.

Priors (``prior=``): ``"edge"`` the edge prior restricted to partitions,
``p(G) ∝ prod pi^g (1 - pi)^(1-g)`` (default); ``"uniform"``; ``"crp"`` the Ewens /
Chinese-restaurant prior ``p(G) = alpha^B prod_b (n_b - 1)! / alpha^(k rising)`` with
concentration ``alpha``.

This is the one face of exact inference, the only module other modules import: the checked
entry points (inputs validated eagerly, ``ValueError`` naming the argument), built on one pass
over all partitions (``posterior_summary``), and re-exports from the private package
``miil_jax._exact``: the traceable cores (``posterior_summary_traced``,
``expected_info_gain_traced``, ``edge_weights``: ``_exact/core.py``, where the weight shift and
the gain computation are described), the enumeration (``set_partitions``, ``partition_chunks``,
``edge_index``, ...: ``_exact/enum.py``) and exact EM (``fit``, ``em_step``,
``fit_restricted_pi``: ``_exact/fit.py``). Import order: ``_exact.enum <- _exact.core <-
_exact.fit <- exact``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from miil_jax import _checks, model
from miil_jax._exact.core import (
    PRIORS,
    PosteriorSummary,
    canonical_labels,
    check_chunk_size,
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
from miil_jax._exact.enum import (
    MAX_K,
    bell_number,
    clear_caches,
    edge_index,
    log_same_edge_histogram,
    partition_chunks,
    same_edge_histogram,
    set_partitions,
)
from miil_jax._exact.fit import em_step, fit, fit_restricted_pi
from miil_jax.model import Params

__all__ = [
    "GAIN_WORK_BUDGET",
    "MAX_K",
    "PRIORS",
    "gain_work",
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
    "edges_to_matrix",
    "em_step",
    "fit_restricted_pi",
    "edge_index",
    "partition_chunks",
    "same_edge_histogram",
    "log_same_edge_histogram",
    "clear_caches",
]


GAIN_WORK_BUDGET = 2**30
"""Largest ``gain_work(k)`` that ``expected_info_gain`` runs on a CPU unless told otherwise.

About 1.1e9 (partition, candidate, outcome) triples: k <= 10 (5.9e8 at k = 10, 8.4 s on a
2-core CPU; docs/exact.md). At that rate k = 11 (7.6e9) would take about 2 minutes and k = 12
(1.0e11) about 25 (estimates); a GPU does k = 10 in 22 ms (H100).
"""

_CPU_TRIPLES_PER_S = 7e7  # measured: k = 10 gain, 5.9e8 triples in 8.4 s (2-core x86_64, float32)


def gain_work(k: int) -> int:
    """``Bell(k) * k * 2**(k - 1)``: the (partition, candidate, outcome) triples of the exact gain.

    Each triple costs a few ``exp`` and one step of a ``2E``-long dot product, so the time of
    ``expected_info_gain`` grows in proportion (docs/exact.md, "Speed").
    """
    k = _checks.check_int(k, "k", 1)
    return bell_number(k) * k * 2 ** (k - 1)


def _check_work(k: int, max_work) -> None:
    if isinstance(max_work, str) and max_work == "auto":
        if jax.default_backend() != "cpu":
            return
        max_work = GAIN_WORK_BUDGET
    elif max_work is None:
        return
    else:
        max_work = _checks.check_int(max_work, "max_work", 1)
    work = gain_work(k)
    if work > max_work:
        raise ValueError(
            f"max_work: the exact gain at k = {k} visits Bell({k}) x {k} candidates x 2^{k - 1} outcomes = "
            f"{work:.2e} (partition, candidate, outcome) triples, above max_work = {max_work:.2e} (about "
            f"{work / _CPU_TRIPLES_PER_S:,.0f} s on a 2-core CPU); pass max_work=None to run it anyway, "
            "or use a GPU (where max_work='auto' sets no limit)"
        )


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
    labels = _object_labels(labels, k)
    counts, params = jnp.asarray(counts, params.pi.dtype), model.as_params(params)
    rgs = canonical_labels(labels)[None].astype(jnp.int8)
    a, b, shift = edge_weights(counts, params, prior)
    alpha = jnp.asarray(alpha, params.pi.dtype)
    _, score = chunk_scores(
        labels=rgs, valid=jnp.ones(1, bool), weights=jnp.concatenate([a, b]), alpha=alpha, prior=prior
    )
    return score[0] + shift - summary.log_norm


def _object_labels(labels, k: int) -> jax.Array:
    """``(k,)`` object labels as ``0 .. B-1`` int32 in order of value (the same partition).

    Labels are integers (or bools, or floats holding whole numbers); they are compared in NumPy, so
    labels past int32 (``2**40``) or float32 (``2**24 + 1``) stay distinct. Raises ``ValueError``
    naming ``labels`` for another shape, a non-whole or non-finite float, or a non-numeric array.
    """
    if _checks.shape_of(labels, "labels") != (k,):
        raise ValueError(f"labels must have shape ({k},); got {np.shape(labels)}")
    dtype = _checks.dtype_of(labels, "labels")
    whole = np.dtype(dtype) == np.bool_ or jnp.issubdtype(dtype, jnp.integer)
    if not (whole or jnp.issubdtype(dtype, jnp.floating)):
        raise ValueError(f"labels must be integer object labels; got dtype {np.dtype(dtype).name}")
    values = _checks.concrete(labels)
    if values is None:  # traced: integers compare exactly as they are
        if not whole:
            raise ValueError("labels must be integer object labels; got a traced float array")
        return jnp.asarray(labels, jnp.int32)
    if not whole:
        v = values.astype(np.float64)
        if not np.all(np.isfinite(v)) or np.any(v != np.round(v)):
            raise ValueError(
                f"labels must be whole numbers (object labels); got {values.tolist()}: a label such as 0.5 "
                "would be neither object 0 nor object 1"
            )
    _, index = np.unique(values, return_inverse=True)
    return jnp.asarray(index.reshape(k), jnp.int32)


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


_expected_info_gain_jit = _checks.jitted(expected_info_gain_traced, static_argnames=("prior",))


def expected_info_gain(
    counts, params: Params, prior: str = "edge", *, alpha=1.0, chunk_size=None, max_work="auto"
) -> jax.Array:
    """Exact expected information gain ``IG*_v`` of pushing each segment (docs/model.md, section 6).

    ``IG*_v = sum_o p(o | D, v) KL(p(G | D + (v, o)) || p(G | D))`` over all ``2^(k-1)``
    outcomes, ``p(o | D, v)`` by eq. 4, the update by docs/model.md, section 2, ``params`` fixed.

    The cost is ``gain_work(k) = Bell(k) k 2^(k-1)`` (partition, candidate, outcome) triples,
    estimated before anything runs: 5.9e8 at k = 10 (8.4 s on a 2-core CPU), 7.6e9 at k = 11,
    1.0e11 at k = 12 (about 25 minutes on that CPU at the k = 10 rate, an estimate).

    Args:
      counts: ``(k, k, 4)``, ``k <= MAX_K``.
      params: ``Params``.
      prior, alpha: as in ``edge_marginals``.
      chunk_size: partitions per chunk, an integer >= 1 (default ``gain_chunk(k)``).
      max_work: refuse (``ValueError``) when ``gain_work(k)`` exceeds it. ``"auto"`` (default)
        is ``GAIN_WORK_BUDGET`` (2**30, k <= 10) on the CPU backend and no limit on a GPU or
        TPU; an integer is a limit on any backend; None is no limit.

    Returns:
      ``(k,)`` expected KL in nats.
    """
    k, counts, params, alpha = prepare_inputs(counts, params, prior, alpha)
    _check_work(k, max_work)
    chunks, valid = partition_chunks(k, check_chunk_size(chunk_size, k, gain_chunk(k)))
    return _expected_info_gain_jit(
        chunks=chunks, valid=valid, counts=counts, params=params, alpha=alpha, prior=prior
    )
