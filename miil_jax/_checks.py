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


def check_cloud(points, colors, valid, leading: tuple[int, ...] = ()) -> int:
    """Validates a ``(*leading, P, 3)`` cloud with its colours and optional mask; returns P.

    Shape checks always, value checks (sRGB in [0, 1] on the valid rows) when concrete.
    """
    want = len(leading) + 2
    shape = np.shape(points)
    if len(shape) != want or shape[-1] != 3 or tuple(shape[: len(leading)]) != leading:
        lead = "".join(f"{n}, " for n in leading)
        hint = " (batch scenes with jax.vmap)" if len(shape) == want + 1 else ""
        raise ValueError(f"points must have shape ({lead}P, 3){hint}; got shape {shape}")
    if shape[-2] == 0:
        raise ValueError("points is an empty cloud (P = 0); pass at least one point (mask with valid)")
    if np.shape(colors) != shape:
        raise ValueError(f"colors must have the shape of points {shape}; got shape {np.shape(colors)}")
    if valid is not None and np.shape(valid) != shape[:-1]:
        raise ValueError(f"valid must have shape {shape[:-1]}; got shape {np.shape(valid)}")
    for name, x in (("points", points), ("colors", colors)):
        dtype = getattr(x, "dtype", None)
        if dtype is not None and not (np.issubdtype(dtype, np.floating) or np.issubdtype(dtype, np.integer)):
            raise ValueError(f"{name} must be a real numeric array; got dtype {dtype}")
    c = concrete(colors)
    if c is not None:
        c = c.astype(np.float64)
        ok = np.all(np.isfinite(c), -1)
        if valid is not None and concrete(valid) is not None:
            ok &= np.asarray(valid, bool)
        if np.any((c[ok] < -1e-6) | (c[ok] > 1 + 1e-6)):
            raise ValueError(
                f"colors must be sRGB in [0, 1] (got [{c[ok].min():g}, {c[ok].max():g}]); "
                "divide 8-bit colours by 255"
            )
    return shape[-2]


def check_key(key) -> None:
    """Validates a single ``jax.random`` key (typed, or a legacy ``(2,)`` uint32 array)."""
    if key is None:
        raise ValueError("key is required (a jax.random key) for seeding")
    dtype = getattr(key, "dtype", None)
    if dtype is not None and jax.dtypes.issubdtype(dtype, jax.dtypes.prng_key):
        if np.shape(key) != ():
            raise ValueError(f"key must be a single PRNG key; got shape {np.shape(key)}")
        return
    if np.shape(key) != (2,) or dtype != np.uint32:
        raise ValueError(f"key must be a jax.random key; got {type(key).__name__} with shape {np.shape(key)}")


def check_vector(x, name: str) -> None:
    """Validates a ``(3,)`` vector, finite when concrete."""
    if np.shape(x) != (3,):
        raise ValueError(f"{name} must have shape (3,); got {np.shape(x)}")
    v = concrete(x)
    if v is not None and not np.all(np.isfinite(v.astype(np.float64))):
        raise ValueError(f"{name} contains NaN or infinite values")


def check_positive(x, name: str) -> None:
    """Validates a scalar, positive and finite when concrete."""
    v = concrete(x)
    if np.ndim(x) != 0:
        raise ValueError(f"{name} must be a scalar; got shape {np.shape(x)}")
    if v is not None and not (np.isfinite(float(v)) and float(v) > 0):
        raise ValueError(f"{name} must be a positive finite number; got {float(v)}")
