"""sRGB to CIELAB conversion (D65 white, 2 degree observer), for the clustering features.

Section III-A of the paper clusters points on colour in CIELAB space, where Euclidean
distance approximates perceived colour difference. The conversion below is the standard
one: undo the sRGB transfer curve (IEC 61966-2-1), map linear RGB to CIE XYZ with the sRGB
primaries, and map XYZ to L*a*b* relative to the D65 white point (CIE 15).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from miil_jax import _checks

__all__ = ["D65_WHITE", "rgb_to_lab", "rgb_to_lab_traced", "srgb_to_linear"]

# Linear sRGB to XYZ, D65 (IEC 61966-2-1; the rows sum to the D65 white below).
_RGB_TO_XYZ = np.array(
    [
        [0.4124564, 0.3575761, 0.1804375],
        [0.2126729, 0.7151522, 0.0721750],
        [0.0193339, 0.1191920, 0.9503041],
    ]
)
D65_WHITE = np.array([0.95047, 1.0, 1.08883])  # XYZ of the reference white, Y = 1
_DELTA = 6.0 / 29.0


def srgb_to_linear(rgb):
    """Undoes the sRGB transfer curve.

    Args:
      rgb: ``(..., 3)`` gamma-encoded sRGB in [0, 1].

    Returns:
      ``(..., 3)`` linear RGB in [0, 1].
    """
    rgb = jnp.clip(rgb, 0.0, 1.0)
    return jnp.where(rgb <= 0.04045, rgb / 12.92, ((rgb + 0.055) / 1.055) ** 2.4)


def _lab_f(t):
    # Cube root above (6/29)^3, the linear segment below; max() keeps the cube root's
    # argument positive on the branch that is not taken.
    return jnp.where(t > _DELTA**3, jnp.cbrt(jnp.maximum(t, _DELTA**3)), t / (3 * _DELTA**2) + 4.0 / 29.0)


def rgb_to_lab_traced(rgb):
    """Traceable core of :func:`rgb_to_lab` (no input checks); values are clipped to [0, 1]."""
    rgb = jnp.asarray(rgb)
    if not jnp.issubdtype(rgb.dtype, jnp.floating):
        rgb = rgb.astype(jnp.float32)
    linear = srgb_to_linear(rgb)
    xyz = linear @ jnp.asarray(_RGB_TO_XYZ, rgb.dtype).T
    white = jnp.asarray(D65_WHITE, rgb.dtype).reshape((1,) * (xyz.ndim - 1) + (3,))
    f = _lab_f(xyz / white)
    lightness = 116.0 * f[..., 1] - 16.0
    a = 500.0 * (f[..., 0] - f[..., 1])
    b = 200.0 * (f[..., 1] - f[..., 2])
    return jnp.stack([lightness, a, b], axis=-1)


def rgb_to_lab(rgb):
    """Converts sRGB colours to CIELAB (D65).

    ``L*`` lies in [0, 100]; white is ``(100, 0, 0)``, black ``(0, 0, 0)``, pure sRGB red
    about ``(53.24, 80.09, 67.20)``.

    Args:
      rgb: ``(..., 3)`` gamma-encoded sRGB, each channel in [0, 1].

    Returns:
      ``(..., 3)`` ``(L*, a*, b*)``, same floating dtype as ``rgb`` (float32 for integer input).

    Raises:
      ValueError: the last axis is not 3, or (for concrete input) a value is NaN or outside [0, 1].
    """
    shape = np.shape(rgb)
    if len(shape) == 0 or shape[-1] != 3:
        raise ValueError(f"rgb must have shape (..., 3); got shape {shape}")
    v = _checks.concrete(rgb)
    if v is not None and v.size:
        if not np.issubdtype(v.dtype, np.number):
            raise ValueError(f"rgb must be numeric; got dtype {v.dtype}")
        v = v.astype(np.float64)
        if not np.all(np.isfinite(v)):
            raise ValueError("rgb contains NaN or infinite values")
        if np.any((v < -1e-6) | (v > 1 + 1e-6)):
            raise ValueError(
                f"rgb must lie in [0, 1] (got values in [{v.min():g}, {v.max():g}]); "
                "divide 8-bit colours by 255"
            )
    # Op by op, not through a jit of the core: fusing changes the last bits of the result.
    return rgb_to_lab_traced(rgb)
