"""Input validation at the API boundary.

Every public function of the engine calls these before it traces anything. Shape
checks always run (shapes are static, even under ``jit`` and ``vmap``). Value checks
(NaN, negative or non-integer counts, probabilities outside [0, 1]) run only when
the argument is a concrete array; inside a caller's ``jit`` the values are tracers
and cannot be inspected, so drivers validate their inputs once, before tracing.
"""

from __future__ import annotations

import jax
import numpy as np


def concrete(x) -> np.ndarray | None:
    """Returns ``x`` as a NumPy array, or None when it is a tracer."""
    if isinstance(x, jax.core.Tracer):
        return None
    try:
        return np.asarray(x)
    except (jax.errors.ConcretizationTypeError, jax.errors.TracerArrayConversionError):
        return None


def check_counts(counts, name: str = "counts") -> int:
    """Validates a ``(K, K, 4)`` count array laid out ``(n, N, m, M)``; returns K."""
    shape = np.shape(counts)
    if len(shape) != 3 or shape[2] != 4 or shape[0] != shape[1]:
        raise ValueError(f"{name} must have shape (K, K, 4) laid out (n, N, m, M); got shape {shape}")
    k = shape[0]
    if k < 2:
        raise ValueError(f"{name} needs K >= 2 segments (at least one edge); got K = {k}")
    c = concrete(counts)
    if c is None:
        return k
    if not np.issubdtype(c.dtype, np.number) or np.issubdtype(c.dtype, np.complexfloating):
        raise ValueError(f"{name} must be a real numeric array; got dtype {c.dtype}")
    c = c.astype(np.float64)
    if not np.all(np.isfinite(c)):
        raise ValueError(f"{name} contains NaN or infinite values")
    off = ~np.eye(k, dtype=bool)
    v = c[off]
    if np.any(v < 0):
        raise ValueError(f"{name} must be non-negative; found {v.min():g}")
    if np.any(v != np.round(v)):
        raise ValueError(f"{name} must hold whole numbers; found a non-integer count")
    if np.any(c[..., 0][off] > c[..., 1][off]):
        raise ValueError(f"{name}: n > N on some edge (n counts a subset of the N pushes)")
    if np.any(c[..., 2][off] > c[..., 3][off]):
        raise ValueError(f"{name}: m > M on some edge (m counts a subset of the M actions)")
    if not np.array_equal(c[off], np.swapaxes(c, 0, 1)[off]):
        raise ValueError(f"{name} must be symmetric: counts[i, j] == counts[j, i] for every edge")
    return k


def check_probability(x, name: str, shape: tuple[int, ...]) -> None:
    """Validates an array of probabilities in the closed interval [0, 1]."""
    if np.shape(x) != shape:
        raise ValueError(f"{name} must have shape {shape}; got {np.shape(x)}")
    v = concrete(x)
    if v is None:
        return
    v = v.astype(np.float64)
    if not np.all(np.isfinite(v)):
        raise ValueError(f"{name} contains NaN or infinite values")
    if np.any((v < 0) | (v > 1)):
        raise ValueError(f"{name} must lie in [0, 1]; got {v.tolist()}")


def check_params(params) -> None:
    """Validates a ``Params`` pytree: ``theta`` ``(2, 2)`` and ``pi`` scalar, in [0, 1]."""
    if not (hasattr(params, "theta") and hasattr(params, "pi")):
        raise ValueError(f"params must be miil_jax.model.Params(theta, pi); got {type(params).__name__}")
    check_probability(params.theta, "params.theta", (2, 2))
    check_probability(params.pi, "params.pi", ())


def check_segment(index, k: int, name: str = "pushed") -> None:
    """Validates a segment index in ``[0, K)``."""
    if np.ndim(index) != 0:
        raise ValueError(f"{name} must be a scalar segment index; got shape {np.shape(index)}")
    v = concrete(index)
    if v is None:
        return
    if not np.issubdtype(v.dtype, np.integer):
        if not (np.isfinite(v) and float(v) == round(float(v))):
            raise ValueError(f"{name} must be an integer segment index; got {v}")
    if not 0 <= int(v) < k:
        raise ValueError(f"{name} = {int(v)} is out of range for K = {k} segments")


def check_mask(mask, k: int, name: str) -> None:
    """Validates a ``(K,)`` boolean (or 0/1) vector."""
    if np.shape(mask) != (k,):
        raise ValueError(f"{name} must have shape ({k},); got {np.shape(mask)}")
    v = concrete(mask)
    if v is None or v.dtype == bool:
        return
    if not np.all(np.isin(v, (0, 1))):
        raise ValueError(f"{name} must be boolean (or 0/1); got values outside {{0, 1}}")
