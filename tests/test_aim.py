"""Aiming pushes from the cloud (`perception.aim_pushes`): a careful robot's checks, one by one.

Hand-built scenes: boxes sampled densely on every face (numpy, no noise) and segments placed
by hand on chosen faces, so each check is tested alone against geometry we can work out. One
jitted call serves every test (same shapes).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from miil_jax import episode
from miil_jax.perception import REJECTIONS, Aim, Cloud, Segmentation, aim_pushes, push_geometry

LOWER, UPPER = (0.3, -0.45, -0.05), (0.95, 0.45, 0.4)
LENGTH, APPROACH = 0.05, 0.03
POINTS = 4000


def _box_points(centre_xy, size, spacing=0.004):
    """Points on the five visible faces of an axis-aligned box standing on the table (z = 0)."""
    (x, y), (sx, sy, sz) = centre_xy, size
    out = []
    for a in np.arange(-sx / 2, sx / 2 + 1e-9, spacing):
        for b in np.arange(-sy / 2, sy / 2 + 1e-9, spacing):
            out.append((x + a, y + b, sz))  # top
    for a in np.arange(-sy / 2, sy / 2 + 1e-9, spacing):
        for c in np.arange(0.0, sz + 1e-9, spacing):
            out += [(x - sx / 2, y + a, c), (x + sx / 2, y + a, c)]
    for a in np.arange(-sx / 2, sx / 2 + 1e-9, spacing):
        for c in np.arange(0.0, sz + 1e-9, spacing):
            out += [(x + a, y - sy / 2, c), (x + a, y + sy / 2, c)]
    return np.array(out)


def _cloud(*boxes) -> Cloud:
    pts = np.concatenate([_box_points(*b) for b in boxes])
    pts = pts[pts[:, 2] > 0.002]  # the table is removed
    assert len(pts) <= POINTS
    padded = np.zeros((POINTS, 3), np.float32)
    padded[: len(pts)] = pts
    valid = np.arange(POINTS) < len(pts)
    return Cloud(jnp.asarray(padded), jnp.zeros((POINTS, 3), jnp.float32), jnp.asarray(valid))


def _segments(centres, normals, reliable=None) -> Segmentation:
    k = len(centres)
    normals = np.asarray(normals, np.float32)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    rel = np.ones(k, bool) if reliable is None else np.asarray(reliable)
    return Segmentation(
        labels=jnp.zeros(POINTS, jnp.int32),
        centers=jnp.asarray(centres, jnp.float32),
        counts=jnp.full(k, 50, jnp.int32),
        lab=jnp.zeros((k, 3), jnp.float32),
        normals=jnp.asarray(normals),
        active=jnp.ones(k, bool),
        valid=jnp.ones(k, bool),
        reliable=jnp.asarray(rel),
        spatial_weight=jnp.asarray(250.0, jnp.float32),
    )


@jax.jit
def _aim(seg, cloud):
    push = push_geometry(seg, LOWER, UPPER, length=LENGTH, approach=APPROACH)
    return push, aim_pushes(push, seg, cloud, length=LENGTH, approach=APPROACH)


BOX = ((0.6, 0.0), (0.06, 0.08, 0.08))  # 6 cm deep along x, 8 cm tall; its -x face is at x = 0.57


def _reasons(aimed):
    return [REJECTIONS[int(r)] for r in aimed.reason]


def test_side_face_is_pushed_along_its_normal_at_a_third_to_half_its_height():
    seg = _segments([(0.57, 0.0, 0.06)], [(-1.0, 0.0, 0.0)])
    push, aimed = _aim(seg, _cloud(BOX))
    assert _reasons(aimed) == ["ok"] and bool(aimed.feasible[0])
    np.testing.assert_allclose(aimed.direction[0], [1.0, 0.0, 0.0], atol=1e-6)
    z = float(aimed.contact[0, 2])
    assert 0.08 / 3 - 1e-6 <= z <= 0.08 / 2 + 1e-6  # the centre at 6 cm is lowered to 4 cm
    np.testing.assert_allclose(aimed.contact[0, :2], push.contact[0, :2])  # only the height changes
    np.testing.assert_allclose(aimed.start[0], aimed.contact[0] - APPROACH * aimed.direction[0], atol=1e-6)
    np.testing.assert_allclose(aimed.end[0], aimed.contact[0] + LENGTH * aimed.direction[0], atol=1e-6)


def test_low_centre_is_raised_to_a_third_of_the_height():
    seg = _segments([(0.57, 0.0, 0.01)], [(-1.0, 0.0, 0.0)])
    _, aimed = _aim(seg, _cloud(BOX))
    np.testing.assert_allclose(float(aimed.contact[0, 2]), 0.08 / 3, atol=1e-6)


@pytest.mark.parametrize(
    "normal, reason",
    [
        ((-1.0, 0.0, 1.0), "friction cone"),  # 45 degrees: outside atan(0.4) = 22 degrees
        ((-1.0, 0.0, 0.3), "ok"),  # 17 degrees: inside
        ((0.0, 0.0, 1.0), "friction cone"),  # a top face, pushed by the fallback direction
    ],
)
def test_friction_cone(normal, reason):
    seg = _segments([(0.57, 0.0, 0.04)], [normal])
    _, aimed = _aim(seg, _cloud(BOX))
    assert _reasons(aimed) == [reason]


def test_a_wider_cone_accepts_what_a_narrow_one_rejects():
    seg = _segments([(0.57, 0.0, 0.04)], [(-1.0, 0.0, 1.0)])
    push = push_geometry(seg, LOWER, UPPER, length=LENGTH, approach=APPROACH)
    aimed = aim_pushes(push, seg, _cloud(BOX), length=LENGTH, approach=APPROACH, aim=Aim(friction=1.2))
    assert _reasons(aimed) == ["ok"]


@pytest.mark.parametrize("gap, reason", [(0.03, "neighbour"), (0.12, "ok")])
def test_a_neighbour_closer_than_the_push_rejects_it(gap, reason):
    far_face = 0.63
    neighbour = ((far_face + gap + 0.03, 0.0), (0.06, 0.08, 0.05))
    seg = _segments([(0.57, 0.0, 0.04)], [(-1.0, 0.0, 0.0)])
    _, aimed = _aim(seg, _cloud(BOX, neighbour))
    assert _reasons(aimed) == [reason]


@pytest.mark.parametrize("x, reason", [(0.54, "start blocked"), (0.49, "ok")])
def test_something_under_the_start_blocks_it(x, reason):
    blocker = ((x, 0.0), (0.02, 0.02, 0.03))  # the start is at x = 0.57 - APPROACH = 0.54
    seg = _segments([(0.57, 0.0, 0.04)], [(-1.0, 0.0, 0.0)])
    _, aimed = _aim(seg, _cloud(BOX, blocker))
    assert _reasons(aimed) == [reason]


def test_earlier_rejections_are_kept_and_reasons_index_the_first_failed_check():
    seg = _segments(
        [(0.57, 0.0, 0.04), (0.57, 0.0, 0.04), (0.93, 0.0, 0.04)],
        [(-1.0, 0.0, 0.0), (-1.0, 0.0, 1.0), (-1.0, 0.0, 0.0)],
        reliable=[False, True, True],
    )
    push, aimed = _aim(seg, _cloud(BOX))
    assert [REJECTIONS[int(r)] for r in push.reason] == ["unreliable", "ok", "workspace"]
    assert _reasons(aimed) == ["unreliable", "friction cone", "workspace"]
    np.testing.assert_array_equal(aimed.feasible, np.asarray(aimed.reason) == 0)


def test_episode_candidates_aim_only_with_a_cloud():
    cfg = episode.EpisodeConfig(segments=2, aim=Aim())
    seg = _segments([(0.57, 0.0, 0.04), (0.57, 0.0, 0.04)], [(-1.0, 0.0, 0.0), (0.0, 0.0, 1.0)])
    ep = episode.Episode(seg, None)
    with pytest.raises(ValueError, match="cloud"):
        episode.candidates(cfg, ep, length=LENGTH, approach=APPROACH)
    aimed = episode.candidates(cfg, ep, length=LENGTH, approach=APPROACH, cloud=_cloud(BOX))
    assert _reasons(aimed) == ["ok", "friction cone"]
    plain = episode.candidates(cfg._replace(aim=None), ep, length=LENGTH, approach=APPROACH)
    assert [REJECTIONS[int(r)] for r in plain.reason] == ["ok", "ok"]  # the top face falls back
