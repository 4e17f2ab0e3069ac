"""The scene-graph model: parameters, counts, binomial likelihood, edge posterior.

See docs/model.md, sections 1-3. ``K`` segments; edge ``(i, j)`` has ``g_ij = 1`` when both
belong to one object. Counts are stored dense and symmetric, ``(K, K, 4)``, laid out
``(n, N, m, M)``; the diagonal is ignored (kept at zero).

Because the binomial likelihood is log-linear in the counts, the log-odds of every
edge is one affine map of its four counts (``log_odds``): the posterior of all edges
costs ``O(K^2)`` and a hypothetical count update is a constant shift of the log-odds,
which is what makes the exact expected information gain cheap (``infogain``).

Probabilities of exactly 0 or 1 are allowed. Their logarithms are floored at
``log(tiny)`` of the dtype, so that ``0 * log 0 = 0`` holds and an observation that is
impossible under both hypotheses gives a finite posterior instead of NaN.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from miil_jax import _checks

__all__ = [
    "BIG_M_IDX",
    "BIG_N_IDX",
    "M_IDX",
    "N_IDX",
    "Params",
    "as_params",
    "average_edge_error",
    "count_increments",
    "default_params",
    "edge_posterior",
    "edge_posterior_traced",
    "empty_counts",
    "log_likelihoods",
    "log_odds",
    "log_odds_weights",
    "log_prob",
    "same_object",
    "update_counts",
    "update_counts_traced",
    "upper_triangle",
]

N_IDX, BIG_N_IDX, M_IDX, BIG_M_IDX = 0, 1, 2, 3  # layout of the last count axis


class Params(NamedTuple):
    """Model parameters (docs/model.md, section 1).

    Attributes:
      theta: ``(2, 2)`` ``theta[h, c]``: probability that ``i`` moves given that ``j``
        moved, for ``h = g_ij`` (1 same object, 0 different) and ``c = 0`` when ``j``
        was the pushed segment, ``c = 1`` when neither was pushed.
      pi: ``()`` prior probability ``P(g_ij = 1)``.
    """

    theta: jax.Array  # (2, 2) indexed [h, c]
    pi: jax.Array  # ()


def default_params(dtype=jnp.float32) -> Params:
    """Uninformative starting point: ``theta = [[0.25, 0.25], [0.75, 0.75]]``, ``pi = 0.5``.

    ``theta[1] > theta[0]`` fixes the label convention (docs/model.md, section 1);
    ``pi = 0.5`` makes every edge maximally uncertain before any action.
    """
    return Params(jnp.asarray([[0.25, 0.25], [0.75, 0.75]], dtype), jnp.asarray(0.5, dtype))


def as_params(params: Params, name: str = "params") -> Params:
    """Validates ``params`` (a ``ValueError`` names ``name``) and returns them as float arrays."""
    _checks.check_params(params, name)
    dtype = jnp.result_type(float)
    return Params(jnp.asarray(params.theta, dtype), jnp.asarray(params.pi, dtype))


def empty_counts(K: int, dtype=jnp.float32) -> jax.Array:
    """Zero counts for ``K`` segments: ``(K, K, 4)`` laid out ``(n, N, m, M)``."""
    K = _checks.check_int(K, "K", 2)
    return jnp.zeros((K, K, 4), dtype)


def count_increments(pushed, moved, K: int) -> jax.Array:
    """Per-edge increments ``(K, K, 4)`` bool of one action (docs/model.md, section 2).

    What ``update_counts_traced`` adds to the counts, on its own for callers that need the
    increments of many hypothetical outcomes (``exact``): ``pushed`` an int32 scalar,
    ``moved`` ``(K,)`` bool. No input checks.
    """
    moved = moved.astype(bool)
    is_pushed = jnp.arange(K) == pushed
    off_diagonal = ~jnp.eye(K, dtype=bool)
    pushed_moved = moved[pushed]
    # Edges (v, j): N += 1 and n += o_j, only when the pushed segment moved.
    touches_pushed = (is_pushed[:, None] | is_pushed[None, :]) & off_diagonal & pushed_moved
    other_moved = jnp.where(is_pushed[:, None], moved[None, :], moved[:, None])
    d_big_n = touches_pushed
    d_n = touches_pushed & other_moved
    # Edges (i, j) with v not in {i, j}: M += 1 if either moved, m += 1 if both did.
    neither = ~is_pushed[:, None] & ~is_pushed[None, :] & off_diagonal
    d_big_m = neither & (moved[:, None] | moved[None, :])
    d_m = neither & moved[:, None] & moved[None, :]
    return jnp.stack([d_n, d_big_n, d_m, d_big_m], axis=-1)


def update_counts_traced(counts: jax.Array, pushed, moved: jax.Array) -> jax.Array:
    """``update_counts`` without input checks, for use inside a caller's ``jit``/``vmap``."""
    return counts + count_increments(pushed, moved, counts.shape[0]).astype(counts.dtype)


_update_counts_jit = _checks.jitted(update_counts_traced)


def update_counts(counts: jax.Array, pushed, moved: jax.Array) -> jax.Array:
    """Adds one action's outcome to the counts (Algorithm 1 line 7; docs/model.md, section 2).

    Args:
      counts: ``(K, K, 4)`` counts ``(n, N, m, M)``; float32 or float64 (integer counts are
        converted to ``jnp.result_type(float)``). Narrower floats (float16, bfloat16) are
        refused: they hold whole numbers exactly only up to 2048 and 256.
      pushed: integer index of the pushed segment ``v`` (not a bool).
      moved: ``(K,)`` bool, the observed movement ``o``.

    Returns:
      ``(K, K, 4)`` updated counts, in the dtype of ``counts``.

    Raises:
      ValueError: naming ``counts``, ``pushed`` or ``moved``; in particular when a count
        (concrete) has reached the exact-integer limit of its dtype, ``2**(nmant + 1)``
        (2**24 = 16,777,216 in float32), beyond which adding one is lost to rounding.
    """
    dtype = _checks.dtype_of(counts, "counts")
    if _checks.is_real(dtype):
        # Integer counts are converted directly (no int32 wrap-around), float64 to float32 without x64.
        floating = jnp.issubdtype(dtype, jnp.floating)
        dtype = jax.dtypes.canonicalize_dtype(dtype if floating else jnp.result_type(float))
    _checks.check_count_dtype(dtype)
    K = _checks.check_counts(counts, dtype=dtype if _checks.is_real(dtype) else None)
    _checks.check_segment(pushed, K)
    _checks.check_mask(moved, K, "moved")
    counts = jnp.asarray(counts, dtype)
    return _update_counts_jit(counts, jnp.asarray(pushed, jnp.int32), jnp.asarray(moved))


def log_prob(p):
    """``(log p, log(1 - p))`` with both floored at ``log(tiny)`` of the dtype."""
    p = jnp.asarray(p)
    tiny = jnp.finfo(p.dtype).tiny
    return jnp.log(jnp.maximum(p, tiny)), jnp.log(jnp.maximum(1 - p, tiny))


def log_likelihoods(counts: jax.Array, theta: jax.Array) -> jax.Array:
    """``log p(D_ij | g_ij = h)`` for ``h = 0, 1`` without the binomial coefficients.

    Args:
      counts: ``(..., 4)`` counts ``(n, N, m, M)``.
      theta: ``(2, 2)``.

    Returns:
      ``(..., 2)`` log-likelihoods indexed by ``h``.
    """
    log_t, log_1mt = log_prob(theta)  # (2, 2) each
    n, big_n, m, big_m = (counts[..., i, None] for i in range(4))
    per_h = (1,) * (counts.ndim - 1) + (2,)  # broadcast over the leading axes explicitly
    lt, l1mt = log_t.T.reshape((2, *per_h)), log_1mt.T.reshape((2, *per_h))  # [c] -> (..., 2) by h
    return n * lt[0] + (big_n - n) * l1mt[0] + m * lt[1] + (big_m - m) * l1mt[1]


def log_odds_weights(params: Params) -> tuple[jax.Array, jax.Array]:
    """Weights ``w`` ``(4,)`` and bias ``b`` with ``logit q_ij = counts_ij @ w + b``.

    ``w = (dn, dN, dm, dM)`` are the changes of the log-odds when one count grows by
    one, e.g. ``dn + dN`` for "pushed, and the other moved too".
    """
    log_t, log_1mt = log_prob(params.theta)
    log_pi, log_1mpi = log_prob(params.pi)
    d_log_t = log_t[1] - log_t[0]  # (2,) per context c
    d_log_1mt = log_1mt[1] - log_1mt[0]
    w = jnp.stack([d_log_t[0] - d_log_1mt[0], d_log_1mt[0], d_log_t[1] - d_log_1mt[1], d_log_1mt[1]])
    return w, log_pi - log_1mpi


def log_odds(counts: jax.Array, params: Params) -> jax.Array:
    """Posterior log-odds ``logit q_ij`` ``(K, K)`` of every edge (eq. 3, edge-independent)."""
    w, b = log_odds_weights(params)
    return counts @ w + b


def edge_posterior_traced(counts: jax.Array, params: Params) -> jax.Array:
    """``edge_posterior`` without input checks, for use inside a caller's ``jit``/``vmap``."""
    q = jax.nn.sigmoid(log_odds(counts, params))
    return jnp.where(jnp.eye(counts.shape[0], dtype=bool), 1.0, q).astype(q.dtype)


_edge_posterior_jit = _checks.jitted(edge_posterior_traced)


def edge_posterior(counts: jax.Array, params: Params) -> jax.Array:
    """Edge-independent posterior ``q_ij = p(g_ij = 1 | D_ij, params)`` (docs/model.md, section 3).

    ``q_ij ∝ pi Bin(n|N, theta_10) Bin(m|M, theta_11)`` against
    ``(1 - pi) Bin(n|N, theta_00) Bin(m|M, theta_01)``, computed as a sigmoid of log-odds.

    Args:
      counts: ``(K, K, 4)`` counts ``(n, N, m, M)``.
      params: ``Params``.

    Returns:
      ``(K, K)`` symmetric, diagonal 1.
    """
    _checks.check_counts(counts)
    return _edge_posterior_jit(jnp.asarray(counts, jnp.result_type(float)), as_params(params))


def average_edge_error(q: jax.Array, same_object: jax.Array, valid=None) -> jax.Array:
    """Mean over edges ``i < j`` of ``|g_ij - q_ij|`` (docs/model.md, section 7).

    Traceable. Shapes are checked always, values (``q`` in [0, 1], ``same_object`` and
    ``valid`` boolean or 0/1) when concrete; a ``ValueError`` names the argument.

    Args:
      q: ``(K, K)`` edge posterior.
      same_object: ``(K, K)`` bool ground truth ``g``.
      valid: optional ``(K,)`` bool; edges touching an invalid segment are left out
        (the paper excludes empty or mixed segments). ``0`` when no edge is left.
    """
    shape = _checks.shape_of(q, "q")
    if len(shape) != 2 or shape[0] != shape[1] or shape[0] < 1:
        raise ValueError(f"q must have shape (K, K); got {shape}")
    _checks.check_probability(q, "q", shape)
    if _checks.shape_of(same_object, "same_object") != shape:
        raise ValueError(f"same_object must have the shape of q {shape}; got {np.shape(same_object)}")
    _checks.check_real(same_object, "same_object", allow_bool=True)
    g = _checks.concrete(same_object)
    if g is not None and g.dtype != bool and not np.all(np.isin(g, (0, 1))):
        raise ValueError("same_object must be boolean (or 0/1); got values outside {0, 1}")
    if valid is not None:
        _checks.check_mask(valid, shape[0], "valid")
        valid = jnp.asarray(valid, bool)
    q = jnp.asarray(q)
    if not jnp.issubdtype(q.dtype, jnp.floating):
        q = q.astype(jnp.result_type(float))
    same_object = jnp.asarray(same_object)
    upper = upper_triangle(q.shape[0])
    if valid is not None:
        upper = upper & valid[:, None] & valid[None, :]
    err = jnp.abs(same_object.astype(q.dtype) - q)
    return jnp.sum(jnp.where(upper, err, 0.0)) / jnp.maximum(jnp.sum(upper), 1)


def upper_triangle(K: int) -> jax.Array:
    """``(K, K)`` bool mask of the edges ``i < j`` (each edge once)."""
    return jnp.triu(jnp.ones((K, K), bool), k=1)


def same_object(labels: jax.Array) -> jax.Array:
    """``(K, K)`` bool ``g`` from ``(K,)`` object labels (traceable; shape checked, finite when concrete)."""
    if len(_checks.shape_of(labels, "labels")) != 1:
        raise ValueError(f"labels must have shape (K,); got {np.shape(labels)}")
    _checks.check_real(labels, "labels", allow_bool=True)
    v = _checks.concrete(labels)
    if v is not None and not np.all(np.isfinite(v.astype(np.float64))):
        raise ValueError("labels contains NaN or infinite values")
    labels = jnp.asarray(labels)
    return labels[:, None] == labels[None, :]
