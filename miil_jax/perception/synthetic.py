"""Synthetic tabletop clouds (coloured boxes on a table) for tests and benchmarks.

NumPy only, nothing here is traced. A box is ``(x, y, sx, sy, sz, r, g, b)`` resting on
the table ``z = table_height``; its top and four sides are sampled uniformly by area (a
real camera sees only some faces; the perception code does not assume either way).
"""

from __future__ import annotations

import numpy as np

__all__ = ["DEFAULT_BOXES", "TABLE_COLOR", "tabletop_scene"]

DEFAULT_BOXES = np.array(
    [
        # x, y, size x, size y, size z, r, g, b
        [0.45, -0.20, 0.08, 0.08, 0.06, 0.85, 0.10, 0.10],
        [0.45, 0.00, 0.10, 0.06, 0.08, 0.10, 0.70, 0.15],
        [0.45, 0.20, 0.06, 0.10, 0.05, 0.10, 0.20, 0.85],
        [0.65, -0.10, 0.08, 0.08, 0.10, 0.90, 0.80, 0.10],
        [0.65, 0.12, 0.10, 0.08, 0.06, 0.60, 0.15, 0.70],
    ]
)
TABLE_COLOR = np.array([0.55, 0.45, 0.35])


def tabletop_scene(
    rng: np.random.Generator,
    num_points: int,
    boxes=DEFAULT_BOXES,
    *,
    table_height: float = 0.0,
    table_lower=(0.2, -0.45),
    table_upper=(0.9, 0.45),
    table_fraction: float = 0.5,
    position_noise: float = 0.002,
    color_noise: float = 0.02,
):
    """Samples a noisy cloud of boxes on a table.

    Args:
      rng: NumPy random generator.
      num_points: ``P``.
      boxes: ``(B, 8)`` rows ``(x, y, sx, sy, sz, r, g, b)``.
      table_height: ``z`` of the table top, metres.
      table_lower, table_upper: ``(2,)`` extent of the table in ``x, y``.
      table_fraction: share of the points on the table.
      position_noise, color_noise: standard deviations of Gaussian noise.

    Returns:
      ``(points (P, 3) float32, colors (P, 3) float32, box (P,) int32)``, ``box`` -1 on the table.
    """
    boxes = np.asarray(boxes, float)
    num_table = int(round(num_points * table_fraction))
    num_box = num_points - num_table
    lo, hi = np.asarray(table_lower), np.asarray(table_upper)
    table = rng.uniform(lo, hi, size=(num_table, 2))
    table = np.concatenate([table, np.full((num_table, 1), table_height)], 1)
    faces = []  # (box, centre, axis u, axis v, area)
    for b, (x, y, sx, sy, sz) in enumerate(boxes[:, :5]):
        c = np.array([x, y, table_height + sz / 2])
        ex, ey, ez = np.array([sx / 2, 0, 0]), np.array([0, sy / 2, 0]), np.array([0, 0, sz / 2])
        faces.append((b, c + ez, ex, ey, sx * sy))
        for sign in (1, -1):
            faces.append((b, c + sign * ex, ey, ez, sy * sz))
            faces.append((b, c + sign * ey, ex, ez, sx * sz))
    area = np.array([f[4] for f in faces])
    which = rng.choice(len(faces), size=num_box, p=area / area.sum())
    uv = rng.uniform(-1, 1, size=(num_box, 2))
    centre = np.array([f[1] for f in faces])[which]
    u = np.array([f[2] for f in faces])[which]
    v = np.array([f[3] for f in faces])[which]
    on_box = centre + uv[:, :1] * u + uv[:, 1:] * v
    box = np.array([f[0] for f in faces])[which]
    points = np.concatenate([table, on_box]) + rng.normal(0, position_noise, size=(num_points, 3))
    colors = np.concatenate([np.broadcast_to(TABLE_COLOR, (num_table, 3)), boxes[box, 5:]])
    colors = np.clip(colors + rng.normal(0, color_noise, size=colors.shape), 0, 1)
    labels = np.concatenate([np.full(num_table, -1), box])
    return points.astype(np.float32), colors.astype(np.float32), labels.astype(np.int32)
