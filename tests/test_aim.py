"""Aiming pushes from the cloud (`perception.aim_pushes`): a careful robot's checks, one by one.

Hand-built scenes: boxes sampled densely on every face (numpy, no noise) and segments placed
by hand on chosen faces, so each check is tested alone against geometry we can work out. One
jitted call serves every test (same shapes).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from miil_jax import episode
from miil_jax.perception import REJECTIONS, Aim, Cloud, Push, Segmentation, aim_pushes, push_geometry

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


# --- More than one way to push a segment (Aim.headings > 1, issue 22) -------------------------------
# The box's faces: x = 0.57 and 0.63, y = -0.04 and 0.04, top at z = 0.08. The paper's direction of
# its top face is +x (away from the robot base at the origin). A side push's face is the segment
# whose centre is nearest its contact.

MULTI = Aim(headings=9)
TOP = ((0.6, 0.0, 0.08), (0.0, 0.0, 1.0))
FACES = (  # the four side faces' segments, at mid-height
    ((0.57, 0.0, 0.04), (-1.0, 0.0, 0.0)),
    ((0.63, 0.0, 0.04), (1.0, 0.0, 0.0)),
    ((0.6, -0.04, 0.04), (0.0, -1.0, 0.0)),
    ((0.6, 0.04, 0.04), (0.0, 1.0, 0.0)),
)


def _padded(segments) -> Segmentation:
    """`_segments` of (centre, normal) pairs, padded to 5 segments (one compilation) with
    unreliable ones far from every box."""
    pad = [((0.35, 0.4, 0.3), (0.0, 0.0, 1.0))] * (5 - len(segments))
    segments = [*segments, *pad]
    reliable = np.arange(5) < 5 - len(pad)
    return _segments([c for c, _ in segments], [n for _, n in segments], reliable)


def _aim_with(aim, seg, cloud, lower=LOWER, upper=UPPER):
    return _aim_jit(seg, cloud, aim, lower, upper)


@functools.partial(jax.jit, static_argnames=("aim", "lower", "upper"))
def _aim_jit(seg, cloud, aim, lower, upper):  # one compilation per aim, box and K
    push = push_geometry(seg, lower, upper, length=LENGTH, approach=APPROACH)
    return aim_pushes(push, seg, cloud, length=LENGTH, approach=APPROACH, aim=aim, lower=lower, upper=upper)


def _stacked(lower_box, upper_box, z0):
    """Points of `lower_box` and of `upper_box` standing on it at height `z0` (a rigid stack)."""
    low = _box_points(*lower_box)
    up = _box_points(*upper_box) + np.array([0.0, 0.0, z0])
    pts = np.concatenate([low, up])
    pts = pts[pts[:, 2] > 0.002]
    padded = np.zeros((POINTS, 3), np.float32)
    padded[: len(pts)] = pts
    valid = np.arange(POINTS) < len(pts)
    return Cloud(jnp.asarray(padded), jnp.zeros((POINTS, 3), jnp.float32), jnp.asarray(valid))


def test_a_top_face_the_old_aim_rejects_gets_a_side_push_at_a_third_to_half_its_height():
    cloud = _cloud(BOX)
    seg = _padded((TOP, *FACES))
    assert _reasons(_aim_with(Aim(), seg, cloud))[0] == "friction cone"  # the paper's push of a top face
    aimed = _aim_with(MULTI, seg, cloud)
    assert _reasons(aimed)[0] == "ok"
    # Heading 0 (+x, through the column under the centre) meets the -x face; the -y and +y faces
    # and the +x face are as square to their headings, and the earlier candidate wins the tie.
    np.testing.assert_allclose(aimed.direction[0], [1.0, 0.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(aimed.contact[0], [0.57, 0.0, 0.04], atol=1e-6)  # 0.08 clipped to half
    np.testing.assert_allclose(aimed.start[0], aimed.contact[0] - APPROACH * aimed.direction[0], atol=1e-6)
    np.testing.assert_allclose(aimed.end[0], aimed.contact[0] + LENGTH * aimed.direction[0], atol=1e-6)


def test_the_top_of_a_stack_is_pushed_through_the_part_under_it():
    lower_box, upper_box = ((0.6, 0.0), (0.1, 0.1, 0.04)), ((0.6, 0.0), (0.04, 0.04, 0.04))
    cloud = _stacked(lower_box, upper_box, 0.04)
    seg = _padded([((0.6, 0.0, 0.08), (0.0, 0.0, 1.0)), ((0.55, 0.0, 0.02), (-1.0, 0.0, 0.0))])
    aimed = _aim_with(MULTI, seg, cloud)
    assert _reasons(aimed)[0] == "ok"
    np.testing.assert_allclose(aimed.direction[0], [1.0, 0.0, 0.0], atol=1e-6)
    # On the lower part's face (x = 0.55), at half its 4 cm (the upper part is 3 cm further in,
    # beyond `column_radius`), not at half of the stack's 8 cm, which is above the lower part.
    np.testing.assert_allclose(aimed.contact[0], [0.55, 0.0, 0.02], atol=1e-6)


@pytest.mark.parametrize("blocked_by", ["something under the start", "the workspace"])
def test_a_segment_whose_side_is_blocked_is_pushed_from_another_side(blocked_by):
    if blocked_by == "the workspace":  # heading 0 would start at x = 0.54
        cloud, lower = _cloud(BOX), (0.55, -0.45, -0.05)
    else:
        cloud, lower = _cloud(BOX, ((0.54, 0.0), (0.02, 0.02, 0.03))), LOWER
    seg = _padded((TOP, *FACES))
    aimed = _aim_with(MULTI, seg, cloud, lower=lower)
    assert _reasons(aimed)[0] == "ok"
    # +-45 degrees meet the -x face (and turn against it: the blocked push again); +90 is next.
    np.testing.assert_allclose(aimed.direction[0], [0.0, 1.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(aimed.contact[0], [0.6, -0.04, 0.04], atol=1e-6)


def test_a_segment_with_no_feasible_candidate_keeps_the_reason_of_the_one_that_failed_latest():
    starts = ((0.54, 0.0), (0.66, 0.0), (0.6, -0.07), (0.6, 0.07))
    blockers = [(xy, (0.02, 0.02, 0.03)) for xy in starts]
    cloud = _cloud(BOX, *blockers)
    seg = _padded((TOP, *FACES))
    aimed = _aim_with(MULTI, seg, cloud)
    # The paper's push fails the cone; every side push is square to its face, and starts on a
    # blocker: the first of them is kept.
    assert _reasons(aimed)[0] == "start blocked" and not bool(aimed.feasible[0])
    np.testing.assert_allclose(aimed.direction[0], [1.0, 0.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(aimed.contact[0], [0.57, 0.0, 0.04], atol=1e-6)


def test_an_object_that_shows_no_side_face_keeps_the_friction_cone_and_the_papers_push():
    cloud = _cloud(BOX)
    seg = _padded((TOP,))  # the only segment is the top face: no face to push against
    paper, aimed = _aim_with(Aim(), seg, cloud), _aim_with(MULTI, seg, cloud)
    assert _reasons(aimed) == ["friction cone"] + ["unreliable"] * 4
    for a, b in zip(paper, aimed, strict=True):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("vertical_faces, reason", [(False, "friction cone"), (True, "ok")])
def test_vertical_faces_take_a_face_across_an_edge_by_its_direction(vertical_faces, reason):
    cloud = _cloud(BOX)
    across = ((0.575, 0.0, 0.07), (-1.0, 0.0, 1.0))  # 45 degrees: half on the top, half on the -x face
    seg = _padded((TOP, across))
    aimed = _aim_with(MULTI._replace(vertical_faces=vertical_faces), seg, cloud)
    assert _reasons(aimed)[0] == reason
    if reason == "ok":
        np.testing.assert_allclose(aimed.direction[0], [1.0, 0.0, 0.0], atol=1e-6)


def test_snap_turns_a_side_push_against_the_face_it_meets():
    cloud = _cloud(BOX)
    turned = ((0.57, 0.0, 0.04), (-np.cos(0.3), -np.sin(0.3), 0.0))  # a face seen 17 degrees off
    seg = _padded((TOP, turned))
    snapped = _aim_with(MULTI, seg, cloud)
    assert _reasons(snapped)[0] == "ok"
    np.testing.assert_allclose(snapped.direction[0], [np.cos(0.3), np.sin(0.3), 0.0], atol=1e-6)
    grid = _aim_with(MULTI._replace(snap=False), seg, cloud)  # heading 0 is 17 degrees off: in the cone
    assert _reasons(grid)[0] == "ok"
    np.testing.assert_allclose(grid.direction[0], [1.0, 0.0, 0.0], atol=1e-6)


def test_a_feasible_papers_push_is_kept_exactly_and_headings_1_is_the_aim_before():
    cloud = _cloud(BOX)
    seg = _padded(((FACES[0][0], (-1.0, 0.0, 0.3)), *FACES[1:], TOP))  # 17 degree tilt: feasible
    before = _aim_with(Aim(), seg, cloud)
    assert _reasons(before)[:4] == ["ok"] * 4 and _reasons(before)[4] == "friction cone"
    multi = _aim_with(MULTI, seg, cloud)
    # Side pushes square to a face exist for all of them (angle 0 < 17), but a feasible paper's
    # push is kept as it was.
    for a, b in zip(before, multi, strict=True):
        np.testing.assert_array_equal(np.asarray(a)[:4], np.asarray(b)[:4])
    assert Aim().headings == 1  # the default is the aim before, whatever the side pushes' settings
    other = _aim_with(Aim(snap=False, vertical_faces=True, face_radius=0.1, tie=30.0), seg, cloud)
    for a, b in zip(before, other, strict=True):
        np.testing.assert_array_equal(a, b)


def test_side_pushes_shapes_dtypes_and_vmap():
    clouds = [_cloud(BOX), _cloud(BOX, ((0.54, 0.0), (0.02, 0.02, 0.03)))]
    segs = [_padded((TOP, *FACES))] * 2
    one = [_aim_with(MULTI, s, c) for s, c in zip(segs, clouds, strict=True)]
    for field, dtype, shape in zip(
        Push._fields, ["float32"] * 4 + ["bool", "int32"], [(5, 3)] * 4 + [(5,), (5,)], strict=True
    ):
        assert getattr(one[0], field).dtype == dtype and getattr(one[0], field).shape == shape, field
    stack = lambda *xs: jnp.stack(xs)  # noqa: E731
    seg, cloud = jax.tree.map(stack, *segs), jax.tree.map(stack, *clouds)

    def both(s, c):
        push = push_geometry(s, LOWER, UPPER, length=LENGTH, approach=APPROACH)
        return aim_pushes(push, s, c, length=LENGTH, approach=APPROACH, aim=MULTI, lower=LOWER, upper=UPPER)

    batched = jax.jit(jax.vmap(both))(seg, cloud)
    assert [REJECTIONS[int(r)] for r in batched.reason[:, 0]] == ["ok", "ok"]
    for i in range(2):
        for a, b in zip(one[i], batched, strict=True):
            np.testing.assert_allclose(a, np.asarray(b)[i], atol=1e-6)


def test_side_pushes_need_the_workspace_and_a_positive_int_of_headings():
    cloud = _cloud(BOX)
    seg = _padded((TOP,))
    push = push_geometry(seg, LOWER, UPPER, length=LENGTH, approach=APPROACH)
    with pytest.raises(ValueError, match="workspace"):
        aim_pushes(push, seg, cloud, length=LENGTH, approach=APPROACH, aim=MULTI)
    for bad in (0, 2.0, True):
        with pytest.raises(ValueError, match="headings"):
            aim_pushes(push, seg, cloud, length=LENGTH, approach=APPROACH, aim=Aim(headings=bad))


def test_episode_candidates_pass_the_workspace_to_side_pushes():
    cloud = _cloud(BOX)
    seg = _padded((TOP, *FACES))
    cfg = episode.EpisodeConfig(segments=5, aim=MULTI)
    aimed = jax.jit(lambda s, c: episode.candidates(cfg, episode.Episode(s, None), length=LENGTH,
                                                    approach=APPROACH, cloud=c))(seg, cloud)  # fmt: skip
    assert _reasons(aimed)[0] == "ok"
    np.testing.assert_allclose(aimed.contact[0], [0.57, 0.0, 0.04], atol=1e-6)
