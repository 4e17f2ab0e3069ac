"""Input validation at the API boundary, and the jitted wrapper a checked entry point calls.

Every public function of the engine calls these before it traces anything. Shape
checks always run (shapes are static, even under ``jit`` and ``vmap``). Value checks
(NaN, negative or non-integer counts, probabilities outside [0, 1]) run only when
the argument is a concrete array; inside a caller's ``jit`` the values are tracers
and cannot be inspected, so drivers validate their inputs once, before tracing.

``jitted(f_traced, static_argnames=...)`` makes the private ``_f_jit`` that a checked ``f``
calls once its inputs are checked (docs/architecture.md, "The naming rule").
"""

from __future__ import annotations

import functools
import sys
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np


def concrete(x) -> np.ndarray | None:
    """Returns ``x`` as a NumPy array, or None when it is a tracer."""
    if isinstance(x, jax.core.Tracer):
        return None
    try:
        return np.asarray(x)
    except (jax.errors.ConcretizationTypeError, jax.errors.TracerArrayConversionError):
        return None


def shape_of(x, name: str) -> tuple[int, ...]:
    """``np.shape(x)``, or a ``ValueError`` naming ``name`` when ``x`` is ragged or not array-like."""
    try:
        return tuple(np.shape(x))
    except (ValueError, TypeError):
        raise ValueError(f"{name} must be an array; got a ragged or non-array {type(x).__name__}") from None


def dtype_of(x, name: str):
    """The dtype of ``x`` (a tracer's too), or a ``ValueError`` naming ``name`` when it has none."""
    dtype = getattr(x, "dtype", None)
    if dtype is None:
        try:
            dtype = np.asarray(x).dtype
        except (ValueError, TypeError):
            raise ValueError(
                f"{name} must be an array; got a ragged or non-array {type(x).__name__}"
            ) from None
    return dtype


def is_real(dtype, *, allow_bool: bool = False) -> bool:
    """True for integer and floating dtypes (bfloat16 included), and for bool when ``allow_bool``."""
    try:
        if jax.dtypes.issubdtype(dtype, jax.dtypes.prng_key):
            return False
        if np.dtype(dtype) == np.bool_:
            return allow_bool
        return bool(jnp.issubdtype(dtype, jnp.integer) or jnp.issubdtype(dtype, jnp.floating))
    except TypeError:
        return False


def check_real(x, name: str, *, allow_bool: bool = False) -> None:
    """Raises ``ValueError`` naming ``name`` unless ``x`` is a real (integer or float) array."""
    dtype = dtype_of(x, name)
    if not is_real(dtype, allow_bool=allow_bool):
        kinds = "bool, integer or float" if allow_bool else "integer or float"
        raise ValueError(f"{name} must be a real ({kinds}) array; got dtype {dtype}")


def exact_integer_limit(dtype) -> int:
    """``2**(nmant + 1)``: every whole number up to it is exact in the float ``dtype`` (2**24 in float32)."""
    return 2 ** (int(jnp.finfo(dtype).nmant) + 1)


def check_count_dtype(dtype, name: str = "counts") -> None:
    """Refuses float dtypes narrower than float32 for counts that grow (float16, bfloat16, ...)."""
    if jnp.issubdtype(dtype, jnp.floating) and jnp.finfo(dtype).nmant < jnp.finfo(jnp.float32).nmant:
        raise ValueError(
            f"{name} has dtype {np.dtype(dtype).name}, which holds whole numbers exactly only up to "
            f"{exact_integer_limit(dtype)}: counts would silently stop growing; use float32 or float64 counts"
        )


def check_counts(counts, name: str = "counts", dtype=None) -> int:
    """Validates a ``(K, K, 4)`` count array laid out ``(n, N, m, M)``; returns K.

    ``dtype`` is the float dtype the counts are computed in (default ``jnp.result_type(float)``:
    float32, float64 under ``jax_enable_x64``). Every off-diagonal count must stay below its
    exact-integer limit ``2**(nmant + 1)`` (2**24 in float32), so that one more action still adds
    exactly and no sum over the edges overflows.
    """
    shape = shape_of(counts, name)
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
    given = c.dtype if jnp.issubdtype(c.dtype, jnp.floating) else None  # what the counts arrived in
    c = c.astype(np.float64)
    if not np.all(np.isfinite(c)):
        raise ValueError(f"{name} contains NaN or infinite values")
    off = ~np.eye(k, dtype=bool)
    v = c[off]
    if np.any(v < 0):
        raise ValueError(f"{name} must be non-negative; found {v.min():g}")
    if np.any(v != np.round(v)):
        raise ValueError(f"{name} must hold whole numbers; found a non-integer count")
    dtype = jnp.result_type(float) if dtype is None else dtype
    if given is not None and exact_integer_limit(given) < exact_integer_limit(dtype):
        # Counts that arrive in a narrower float (float16: whole numbers exact up to 2048) may
        # already have been rounded before they got here; their own limit counts too.
        narrow = exact_integer_limit(given)
        if np.any(v >= narrow):
            raise ValueError(
                f"{name} reach {v.max():.0f} as {np.dtype(given).name}, which holds every whole number "
                f"only below {narrow} (2**{narrow.bit_length() - 1}): they may already be rounded; "
                "pass them as integers, float32 or float64"
            )
    limit = exact_integer_limit(dtype)
    if np.any(v >= limit):
        raise ValueError(
            f"{name} reach {v.max():.0f}: counts must stay below {limit} (2**{limit.bit_length() - 1}), "
            f"where {np.dtype(dtype).name} stops holding every whole number (one more action would be "
            "lost to rounding); use float64 counts (jax_enable_x64)"
        )
    if np.any(c[..., 0][off] > c[..., 1][off]):
        raise ValueError(f"{name}: n > N on some edge (n counts a subset of the N pushes)")
    if np.any(c[..., 2][off] > c[..., 3][off]):
        raise ValueError(f"{name}: m > M on some edge (m counts a subset of the M actions)")
    if not np.array_equal(c[off], np.swapaxes(c, 0, 1)[off]):
        raise ValueError(f"{name} must be symmetric: counts[i, j] == counts[j, i] for every edge")
    return k


def check_probability(x, name: str, shape: tuple[int, ...]) -> None:
    """Validates an array of probabilities in the closed interval [0, 1]."""
    if shape_of(x, name) != shape:
        raise ValueError(f"{name} must have shape {shape}; got {np.shape(x)}")
    check_real(x, name, allow_bool=True)
    v = concrete(x)
    if v is None:
        return
    v = v.astype(np.float64)
    if not np.all(np.isfinite(v)):
        raise ValueError(f"{name} contains NaN or infinite values")
    if np.any((v < 0) | (v > 1)):
        raise ValueError(f"{name} must lie in [0, 1]; got {v.tolist()}")


def check_params(params, name: str = "params") -> None:
    """Validates a ``Params`` pytree: ``theta`` ``(2, 2)`` and ``pi`` scalar, in [0, 1]."""
    if not (hasattr(params, "theta") and hasattr(params, "pi")):
        raise ValueError(f"{name} must be miil_jax.model.Params(theta, pi); got {type(params).__name__}")
    check_probability(params.theta, f"{name}.theta", (2, 2))
    check_probability(params.pi, f"{name}.pi", ())


def check_segment(index, k: int, name: str = "pushed") -> None:
    """Validates a segment index in ``[0, K)`` (an integer, or a float with a whole value; not a bool)."""
    if shape_of(index, name) != ():
        raise ValueError(f"{name} must be a scalar segment index; got shape {np.shape(index)}")
    dtype = dtype_of(index, name)
    if dtype == np.bool_:
        raise ValueError(
            f"{name} must be an integer segment index, not a bool ({index!r} would be read as 0/1)"
        )
    if not is_real(dtype):
        raise ValueError(f"{name} must be an integer segment index; got dtype {dtype}")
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
    if shape_of(mask, name) != (k,):
        raise ValueError(f"{name} must have shape ({k},); got {np.shape(mask)}")
    check_real(mask, name, allow_bool=True)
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
    shape = shape_of(points, "points")
    if len(shape) != want or shape[-1] != 3 or tuple(shape[: len(leading)]) != leading:
        lead = "".join(f"{n}, " for n in leading)
        hint = " (batch scenes with jax.vmap)" if len(shape) == want + 1 else ""
        raise ValueError(f"points must have shape ({lead}P, 3){hint}; got shape {shape}")
    if shape[-2] == 0:
        raise ValueError("points is an empty cloud (P = 0); pass at least one point (mask with valid)")
    if shape_of(colors, "colors") != shape:
        raise ValueError(f"colors must have the shape of points {shape}; got shape {np.shape(colors)}")
    if valid is not None:
        if shape_of(valid, "valid") != shape[:-1]:
            raise ValueError(f"valid must have shape {shape[:-1]}; got shape {np.shape(valid)}")
        if dtype_of(valid, "valid") != np.bool_:
            raise ValueError(f"valid must be a bool mask; got dtype {dtype_of(valid, 'valid')}")
    for name, x in (("points", points), ("colors", colors)):
        dtype = dtype_of(x, name)
        if not is_real(dtype):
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


def check_extent(points, valid, weight, name: str = "points") -> None:
    """Refuses a concrete cloud whose spread makes its squared distances overflow: the k-means
    distance ``weight^2 |dx|^2`` summed over the points must stay below the largest float of the
    dtype the cloud is computed in (``jnp.result_type(float)``), else every distance is infinite
    and the clustering silently degenerates (one segment)."""
    p, w = concrete(points), concrete(weight)
    if p is None or w is None:
        return
    p = p.astype(np.float64)
    ok = np.all(np.isfinite(p), -1)
    if valid is not None and concrete(valid) is not None:
        ok &= np.asarray(valid, bool)
    if not np.any(ok):
        return
    spread = float(np.max(p[ok].max(0) - p[ok].min(0)))
    largest = float(jnp.finfo(jnp.result_type(float)).max)
    far = not np.all(np.abs(p[ok]) < np.sqrt(largest))  # a coordinate's own square overflows
    if far or (float(w) * spread) ** 2 * 3 * int(ok.sum()) >= largest:
        raise ValueError(
            f"{name} spread over {spread:.3g} m: its squared distances (times the colour/space weight "
            f"{float(w):.3g} squared) overflow {jnp.result_type(float).name}; give positions in metres"
        )


def check_key(key) -> None:
    """Validates a single ``jax.random`` key (typed, or a legacy ``(2,)`` uint32 array)."""
    if key is None:
        raise ValueError("key is required (a jax.random key) for seeding")
    try:
        dtype = getattr(key, "dtype", None)
        np.shape(key)
    except (ValueError, TypeError):
        raise ValueError(f"key must be a jax.random key; got {type(key).__name__}") from None
    if dtype is not None and jax.dtypes.issubdtype(dtype, jax.dtypes.prng_key):
        if np.shape(key) != ():
            raise ValueError(f"key must be a single PRNG key; got shape {np.shape(key)}")
        return
    if np.shape(key) != (2,) or dtype != np.uint32:
        raise ValueError(
            f"key must be a jax.random key (jax.random.key(seed) or a legacy (2,) uint32 PRNGKey); "
            f"got {type(key).__name__} with shape {np.shape(key)} and dtype {dtype}"
        )


def check_vector(x, name: str) -> None:
    """Validates a ``(3,)`` vector, finite when concrete."""
    if shape_of(x, name) != (3,):
        raise ValueError(f"{name} must have shape (3,); got {np.shape(x)}")
    check_real(x, name)
    v = concrete(x)
    if v is not None and not np.all(np.isfinite(v.astype(np.float64))):
        raise ValueError(f"{name} contains NaN or infinite values")


def check_positive(x, name: str) -> None:
    """Validates a scalar, positive and finite when concrete."""
    if shape_of(x, name) != ():
        raise ValueError(f"{name} must be a scalar; got shape {np.shape(x)}")
    check_real(x, name)
    v = concrete(x)
    if v is not None and not (np.isfinite(float(v)) and float(v) > 0):
        raise ValueError(f"{name} must be a positive finite number; got {float(v)}")


def check_scalar(x, name: str, *, minimum=None) -> None:
    """Validates a real scalar, finite (and ``>= minimum`` when given) when concrete."""
    if shape_of(x, name) != ():
        raise ValueError(f"{name} must be a scalar; got shape {np.shape(x)}")
    check_real(x, name)
    v = concrete(x)
    if v is None:
        return
    v = float(v)
    if not np.isfinite(v) or (minimum is not None and v < minimum):
        bound = "" if minimum is None else f" >= {minimum}"
        raise ValueError(f"{name} must be a finite number{bound}; got {v}")


def check_int(x, name: str, minimum: int = 0, *, traced: bool = False):
    """Validates an integer (Python, NumPy or 0-d integer array; not a bool, not a float) ``>= minimum``.

    Returns it as a Python ``int``. With ``traced=True`` an integer tracer is accepted unchecked
    and returned as it is (for arguments that are traced, not static).
    """
    dtype = getattr(x, "dtype", None)
    is_int = (isinstance(x, int) and not isinstance(x, bool)) or (
        dtype is not None and np.ndim(x) == 0 and dtype != np.bool_ and is_real(dtype)
        and jnp.issubdtype(dtype, jnp.integer)
    )  # fmt: skip
    if not is_int:
        raise ValueError(f"{name} must be an integer >= {minimum}; got {x!r} ({type(x).__name__})")
    v = concrete(x)
    if v is None:
        if traced:
            return x
        raise ValueError(f"{name} must be a concrete integer (it sets a static size); got a tracer")
    if int(v) < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}; got {int(v)}")
    return int(v)


def jitted(traced: Callable, *, static_argnames: Sequence[str] = ()) -> Callable:
    """``jax.jit`` of a traceable core ``f_traced``: the ``_f_jit`` that the checked ``f`` calls.

    The jitted function has ``traced``'s signature (``static_argnames`` are resolved against it,
    passed by position or by keyword) and is named ``_f_jit``. When it traces, it calls the
    function that ``traced``'s module binds to ``traced``'s name at that moment, as a hand-written
    ``def _f_jit(...): return f_traced(...)`` would: a test that replaces ``module.f_traced`` (with
    ``chex.assert_max_traces``, tests/conftest.py) counts every compilation of ``f``.
    """
    module, name = traced.__module__, traced.__name__

    @functools.wraps(traced)
    def call(*args, **kwargs):
        return getattr(sys.modules[module], name)(*args, **kwargs)

    call.__name__ = call.__qualname__ = f"_{name.removesuffix('_traced')}_jit"
    return jax.jit(call, static_argnames=tuple(static_argnames))
