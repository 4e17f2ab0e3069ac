"""Tests for miil_jax.perception: CIELAB, tabletop segmentation, tracking, bad input."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import miil_jax.perception as perception
from miil_jax.perception import segment
from miil_jax.perception.synthetic import DEFAULT_BOXES, tabletop_scene

LOWER = np.array([0.2, -0.45, -0.05], np.float32)
UPPER = np.array([0.9, 0.45, 0.40], np.float32)
K = 20
NUM_POINTS = 20000
MAX_POINTS = 4096
OPTIONS = dict(lower=LOWER, upper=UPPER, voxel_size=0.01, max_points=MAX_POINTS)
MOVED_BOX = 0
SHIFT = 0.05  # metres, along y


# ---------------------------------------------------------------------------- CIELAB

# Published CIELAB values of the sRGB white, black and primaries (D65, 2 degrees), as
# given by Bruce Lindbloom's colour calculator (brucelindbloom.com) and easyrgb.com.
LAB_REFERENCE = [
    ((1.0, 1.0, 1.0), (100.0, 0.0, 0.0)),
    ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0)),
    ((1.0, 0.0, 0.0), (53.2408, 80.0925, 67.2032)),
    ((0.0, 1.0, 0.0), (87.7347, -86.1827, 83.1793)),
    ((0.0, 0.0, 1.0), (32.2970, 79.1875, -107.8602)),
]


def test_lab_reference_values():
    rgb = np.array([r for r, _ in LAB_REFERENCE], np.float32)
    lab = np.asarray(perception.rgb_to_lab(rgb))
    np.testing.assert_allclose(lab, np.array([v for _, v in LAB_REFERENCE]), atol=0.01)


def test_lab_reference_values_float64():
    old = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", True)
    try:
        lab = perception.rgb_to_lab(np.array([r for r, _ in LAB_REFERENCE], np.float64))
        assert lab.dtype == jnp.float64
        np.testing.assert_allclose(np.asarray(lab), np.array([v for _, v in LAB_REFERENCE]), atol=0.01)
    finally:
        jax.config.update("jax_enable_x64", old)


def test_lab_batch_shape_and_grey_axis():
    grey = np.linspace(0, 1, 12, dtype=np.float32)[:, None].repeat(3, 1).reshape(3, 4, 3)
    lab = np.asarray(perception.rgb_to_lab(grey))
    assert lab.shape == (3, 4, 3)
    np.testing.assert_allclose(lab[..., 1:], 0.0, atol=1e-3)  # greys have no chroma
    assert np.all(np.diff(lab[..., 0].ravel()) > 0)  # lightness increases


@pytest.mark.parametrize(
    "bad, match",
    [(np.zeros((4, 4)), "shape"), (np.full((2, 3), 255.0), r"\[0, 1\]"), (np.full((1, 3), np.nan), "NaN")],
)
def test_lab_bad_input(bad, match):
    with pytest.raises(ValueError, match=match):
        perception.rgb_to_lab(bad)


# ---------------------------------------------------------------------------- scenes


def _scene(seed, boxes=DEFAULT_BOXES):
    return tabletop_scene(np.random.default_rng(seed), NUM_POINTS, boxes)


def _voxel_box(observation, box):
    """Box of each voxel row (-1 table, -2 padding); asserts no voxel mixes boxes."""
    index = np.asarray(observation.index)
    owner = np.full(MAX_POINTS, -2)
    keep = index >= 0
    owner[index[keep]] = box[keep]
    return owner


@pytest.fixture(scope="module")
def before():
    points, colors, box = _scene(0)
    obs = perception.prepare_scene(points, colors, key=jax.random.key(1), **OPTIONS)
    c = obs.cloud
    seg = perception.oversegment(c.points, c.colors, K, jax.random.key(2), valid=c.valid)
    return dict(points=points, colors=colors, box=box, obs=obs, seg=seg, owner=_voxel_box(obs, box))


@pytest.fixture(scope="module")
def after(before):
    boxes = DEFAULT_BOXES.copy()
    boxes[MOVED_BOX, 1] += SHIFT
    points, colors, box = _scene(1, boxes)
    obs = perception.prepare_scene(points, colors, key=jax.random.key(3), **OPTIONS)
    c = obs.cloud
    seg = perception.track(c.points, c.colors, before["seg"], valid=c.valid)
    return dict(obs=obs, seg=seg, owner=_voxel_box(obs, box))


def _majority(seg, owner):
    """Per segment: (majority box, fraction of its points from that box), for valid segments."""
    labels = np.asarray(seg.labels)
    out = {}
    for k in range(np.shape(seg.centers)[0]):
        rows = owner[labels == k]
        if rows.size:
            values, counts = np.unique(rows, return_counts=True)
            out[k] = (int(values[np.argmax(counts)]), counts.max() / rows.size)
    return out


def test_table_plane_found_and_removed(before):
    plane = before["obs"].plane
    assert abs(float(plane.normal[2])) > 0.999
    assert abs(float(plane.height)) < 0.003
    owner = before["owner"]
    assert np.sum(owner == -1) == 0  # no voxel holds a table point
    # Box points survive, except those within the margin of the table.
    box_points = before["box"] >= 0
    kept = np.asarray(before["obs"].index) >= 0
    assert kept[box_points].mean() > 0.8
    assert not kept[~box_points].any()


def test_known_table_height_matches_fit(before):
    obs = perception.prepare_scene(before["points"], before["colors"], table_height=0.0, **OPTIONS)
    n_fit = int(before["obs"].cloud.valid.sum())
    n_known = int(obs.cloud.valid.sum())
    assert abs(n_fit - n_known) <= 0.02 * n_fit
    assert int(obs.num_voxels) == n_known <= MAX_POINTS


def test_segments_are_pure(before):
    seg = before["seg"]
    assert int(seg.counts.sum()) == int(before["obs"].cloud.valid.sum())
    majority = _majority(seg, before["owner"])
    assert len(majority) == K  # all segments used
    for k, (box, purity) in majority.items():
        assert box >= 0, f"segment {k} is on the table"
        assert purity >= 0.97, f"segment {k} mixes boxes: purity {purity:.3f}"
    # Every box gets at least one segment.
    assert {b for b, _ in majority.values()} == set(range(len(DEFAULT_BOXES)))
    assert np.all(np.isfinite(np.asarray(seg.normals)))
    np.testing.assert_allclose(np.linalg.norm(np.asarray(seg.normals), axis=-1), 1.0, atol=1e-5)


def test_shuffle_invariance(before, traced_at_most):
    c = before["obs"].cloud
    perm = np.random.default_rng(7).permutation(MAX_POINTS)
    seg = before["seg"]
    traced_at_most(segment, "oversegment_traced", 0)  # compiled by `before`: same shapes, no new trace
    shuffled = perception.oversegment(
        c.points[perm], c.colors[perm], K, jax.random.key(2), valid=c.valid[perm]
    )
    np.testing.assert_array_equal(np.asarray(shuffled.labels), np.asarray(seg.labels)[perm])
    np.testing.assert_allclose(np.asarray(shuffled.centers), np.asarray(seg.centers), atol=1e-5)
    np.testing.assert_array_equal(np.asarray(shuffled.counts), np.asarray(seg.counts))


def _small_cloud(rng, n):
    return rng.uniform(0, 0.3, (n, 3)).astype(np.float32), rng.uniform(0, 1, (n, 3)).astype(np.float32)


def test_oversegment_compiles_once(traced_at_most):
    """Two calls with the same shapes and static arguments trace the core once."""
    traced_at_most(segment, "oversegment_traced", 1)
    rng = np.random.default_rng(11)
    first = perception.oversegment(*_small_cloud(rng, 64), 4, jax.random.key(0))
    second = perception.oversegment(*_small_cloud(rng, 64), 4, jax.random.key(1), compactness=5.0)
    assert first.labels.shape == second.labels.shape == (64,)
    # The counter is live: a new shape traces again, and that fails.
    with pytest.raises(AssertionError, match="traced > 1 times"):
        perception.oversegment(*_small_cloud(rng, 65), 4, jax.random.key(0))


def test_downsampling_is_order_free(before):
    perm = np.random.default_rng(8).permutation(NUM_POINTS)
    a = perception.prepare_scene(before["points"], before["colors"], table_height=0.0, **OPTIONS)
    b = perception.prepare_scene(before["points"][perm], before["colors"][perm], table_height=0.0, **OPTIONS)
    np.testing.assert_array_equal(np.asarray(a.cloud.valid), np.asarray(b.cloud.valid))
    np.testing.assert_allclose(np.asarray(a.cloud.points), np.asarray(b.cloud.points), atol=1e-6)
    np.testing.assert_array_equal(np.asarray(a.index)[perm], np.asarray(b.index))


def test_camera_pose_transform_and_merge(before):
    """Two cameras seeing halves of the scene, given in their own frames, merge back."""
    rng = np.random.default_rng(9)
    poses = []
    views = []
    halves = np.array_split(np.arange(NUM_POINTS), 2)
    for half in halves:
        angle = rng.uniform(-np.pi, np.pi)
        rotation = np.array(
            [[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]]
        )
        translation = rng.uniform(-1, 1, 3)
        # camera frame = R^T (p - t)
        views.append((before["points"][half] - translation) @ rotation)
        poses.append(perception.pose_matrix((rotation, translation)))
    points = np.stack(views).astype(np.float32)
    colors = np.stack([before["colors"][h] for h in halves])
    obs = perception.prepare_scene(points, colors, poses=jnp.stack(poses), table_height=0.0, **OPTIONS)
    ref = perception.prepare_scene(before["points"], before["colors"], table_height=0.0, **OPTIONS)
    np.testing.assert_array_equal(np.asarray(obs.cloud.valid), np.asarray(ref.cloud.valid))
    np.testing.assert_allclose(np.asarray(obs.cloud.points), np.asarray(ref.cloud.points), atol=1e-5)


# ---------------------------------------------------------------------------- tracking


def test_tracking_reports_only_the_moved_box(before, after):
    prev, cur = before["seg"], after["seg"]
    majority_before = _majority(prev, before["owner"])
    majority_after = _majority(cur, after["owner"])
    # Identities kept: each segment covers the same box before and after.
    assert set(majority_after) == set(majority_before)
    for k in majority_before:
        assert majority_after[k][0] == majority_before[k][0], f"segment {k} changed box"
        assert majority_after[k][1] >= 0.97
    on_moved_box = np.array([majority_before[k][0] == MOVED_BOX for k in range(K)])
    assert on_moved_box.any()
    moved = np.asarray(perception.moved(prev, cur, perception.DEFAULT_MOVE_THRESHOLD))
    np.testing.assert_array_equal(moved, on_moved_box)
    motion = perception.movement(prev, cur)
    shift = np.asarray(motion.displacement)[on_moved_box]
    assert np.all(np.abs(shift - SHIFT) < 0.02)


def test_static_scene_does_not_move(before):
    points, colors, _ = _scene(2)  # same boxes, fresh noise
    obs = perception.prepare_scene(points, colors, key=jax.random.key(4), **OPTIONS)
    c = obs.cloud
    cur = perception.track(c.points, c.colors, before["seg"], valid=c.valid)
    motion = perception.movement(before["seg"], cur)
    assert not np.asarray(motion.moved).any()
    assert float(np.max(np.asarray(motion.displacement))) < perception.DEFAULT_MOVE_THRESHOLD / 2


def test_segment_that_loses_its_points_is_empty(before):
    c = before["obs"].cloud
    valid = np.asarray(c.valid) & (before["owner"] != MOVED_BOX)  # the box is taken away
    cur = perception.track(c.points, c.colors, before["seg"], valid=valid)
    on_box = np.array([_majority(before["seg"], before["owner"])[k][0] == MOVED_BOX for k in range(K)])
    np.testing.assert_array_equal(np.asarray(cur.valid), ~on_box)
    np.testing.assert_array_equal(np.asarray(cur.counts)[on_box], 0)
    assert not np.asarray(cur.reliable)[on_box].any()
    np.testing.assert_allclose(
        np.asarray(cur.centers)[on_box], np.asarray(before["seg"].centers)[on_box], atol=1e-6
    )  # kept where they were
    motion = perception.movement(before["seg"], cur)
    assert not np.asarray(motion.moved).any()
    np.testing.assert_array_equal(np.asarray(motion.reliable), ~on_box)
    # The other segments keep their identity (no relabelling into the freed indices).
    np.testing.assert_allclose(
        np.asarray(cur.centers)[~on_box], np.asarray(before["seg"].centers)[~on_box], atol=0.01
    )


def test_vmap_over_scenes_matches_single(before, after):
    clouds = jax.tree.map(lambda a, b: jnp.stack([a, b]), before["obs"].cloud, after["obs"].cloud)
    keys = jnp.stack([jax.random.key(2), jax.random.key(5)])

    @jax.jit
    @jax.vmap
    def pipeline(cloud, key):
        seg = perception.oversegment(cloud.points, cloud.colors, K, key, valid=cloud.valid)
        again = perception.track(cloud.points, cloud.colors, seg, valid=cloud.valid)
        return seg, perception.moved(seg, again, 0.02)

    seg, moved = pipeline(clouds, keys)
    np.testing.assert_array_equal(np.asarray(seg.labels[0]), np.asarray(before["seg"].labels))
    np.testing.assert_allclose(np.asarray(seg.centers[0]), np.asarray(before["seg"].centers), atol=1e-5)
    assert seg.labels.shape == (2, MAX_POINTS) and moved.shape == (2, K)
    assert not np.asarray(moved).any()  # re-clustering the same cloud moves nothing


# ---------------------------------------------------------------------------- push geometry


def _segmentation(centers, normals, reliable=None):
    centers = jnp.asarray(centers, jnp.float32)
    k = centers.shape[0]
    ones = jnp.ones((k,), bool)
    return perception.Segmentation(
        labels=jnp.zeros((1,), jnp.int32),
        centers=centers,
        counts=jnp.full((k,), 50, jnp.int32),
        lab=jnp.zeros((k, 3)),
        normals=jnp.asarray(normals, jnp.float32),
        active=ones,
        valid=ones,
        reliable=ones if reliable is None else jnp.asarray(reliable),
        spatial_weight=jnp.asarray(200.0),
    )


def test_push_geometry():
    seg = _segmentation(
        centers=[[0.5, 0.0, 0.05], [0.5, 0.1, 0.05], [0.85, 0.0, 0.05], [0.5, -0.2, 0.05], [0.5, 0.2, 0.05]],
        normals=[[-1, 0, 0], [0, 0, 1], [-1, 0, 0], [-0.6, 0, 0.8], [-1, 0, 0]],
        reliable=[True, True, True, True, False],
    )
    push = perception.push_geometry(seg, LOWER, UPPER, length=0.1, approach=0.05)
    d = np.asarray(push.direction)
    np.testing.assert_allclose(d[0], [1, 0, 0], atol=1e-6)  # into the face, against the normal
    np.testing.assert_allclose(np.asarray(push.start[0]), [0.45, 0, 0.05], atol=1e-6)
    np.testing.assert_allclose(np.asarray(push.end[0]), [0.6, 0, 0.05], atol=1e-6)
    np.testing.assert_allclose(d[1], np.array([0.5, 0.1, 0]) / np.hypot(0.5, 0.1), atol=1e-6)  # top face
    np.testing.assert_allclose(d[3], [1, 0, 0], atol=1e-6)  # tilted normal, projected
    np.testing.assert_allclose(d[:, 2], 0.0, atol=1e-6)  # all pushes in the table plane
    # Segment 2 would end at x = 0.95, outside the workspace; segment 4 is unreliable.
    np.testing.assert_array_equal(np.asarray(push.feasible), [True, True, False, True, False])
    strict = perception.push_geometry(seg, LOWER, UPPER, fallback=False)
    assert not bool(strict.feasible[1])


def test_push_geometry_on_scene(before):
    push = perception.push_geometry(before["seg"], LOWER, UPPER)
    d = np.asarray(push.direction)
    np.testing.assert_allclose(np.linalg.norm(d, axis=-1), 1.0, atol=1e-5)
    assert np.asarray(push.feasible).dtype == bool and push.feasible.shape == (K,)
    tight = perception.push_geometry(before["seg"], LOWER, LOWER + 0.3)  # boxes near the far edge
    assert not np.asarray(tight.feasible)[np.asarray(before["seg"].centers)[:, 0] > LOWER[0] + 0.3].any()


def test_normals_of_flat_patches():
    rng = np.random.default_rng(3)
    top = np.c_[rng.uniform(0, 0.05, (200, 2)), np.full(200, 0.05)]
    side = np.c_[np.full(200, 0.5), rng.uniform(0, 0.05, 200), rng.uniform(0.01, 0.06, 200)]
    points = np.concatenate([top, side + [0, 1.0, 0]]).astype(np.float32)  # far apart: two segments
    colors = np.full_like(points, 0.5)
    seg = perception.oversegment(points, colors, 2, jax.random.key(0), viewpoint=np.array([0.0, 1.0, 0.5]))
    normals = np.asarray(seg.normals)
    which_top = int(np.argmax(normals[:, 2]))
    np.testing.assert_allclose(normals[which_top], [0, 0, 1], atol=1e-3)
    np.testing.assert_allclose(normals[1 - which_top], [-1, 0, 0], atol=1e-3)  # faces the viewer at x = 0


# ---------------------------------------------------------------------------- bad input


def test_empty_cloud_raises():
    with pytest.raises(ValueError, match="empty"):
        perception.oversegment(np.zeros((0, 3)), np.zeros((0, 3)), 3, jax.random.key(0))


def test_nan_points_are_masked():
    rng = np.random.default_rng(0)
    points = rng.uniform(0, 0.3, (64, 3)).astype(np.float32)
    colors = rng.uniform(0, 1, (64, 3)).astype(np.float32)
    points[::4] = np.nan  # depth holes
    colors[1] = np.nan
    seg = perception.oversegment(points, colors, 5, jax.random.key(0))
    labels = np.asarray(seg.labels)
    assert np.all(labels[::4] == -1) and labels[1] == -1
    assert np.all(labels[2::4] >= 0)
    assert int(seg.counts.sum()) == 64 - 16 - 1
    for leaf in jax.tree.leaves(seg):
        assert np.all(np.isfinite(np.asarray(leaf, np.float64)))


def test_more_segments_than_points():
    points = np.array([[0, 0, 0], [0.1, 0, 0], [0.2, 0, 0], [0.2, 0, 0]], np.float32)  # 3 distinct
    colors = np.full((4, 3), 0.5, np.float32)
    seg = perception.oversegment(points, colors, 6, jax.random.key(0))
    assert int(seg.active.sum()) == 3 and int(seg.valid.sum()) == 3
    assert len(set(np.asarray(seg.labels).tolist())) == 3
    assert not np.asarray(seg.reliable).any()  # fewer than min_points each
    for leaf in jax.tree.leaves(seg):
        assert np.all(np.isfinite(np.asarray(leaf, np.float64)))


def test_all_points_invalid():
    points = np.zeros((10, 3), np.float32)
    seg = perception.oversegment(points, points, 4, jax.random.key(0), valid=np.zeros(10, bool))
    assert not np.asarray(seg.valid).any() and np.all(np.asarray(seg.labels) == -1)
    obs = perception.prepare_scene(points, points, valid=np.zeros(10, bool), key=jax.random.key(0), **OPTIONS)
    assert not np.asarray(obs.cloud.valid).any() and int(obs.num_voxels) == 0
    assert np.all(np.isfinite(np.asarray(obs.plane.normal)))


@pytest.mark.parametrize(
    "points, colors, valid, match",
    [
        (np.zeros((5, 3)), np.zeros((5, 4)), None, "colors must have the shape"),
        (np.zeros((5, 3)), np.zeros((4, 3)), None, "colors must have the shape"),
        (np.zeros((5, 2)), np.zeros((5, 2)), None, r"\(P, 3\)"),
        (np.zeros((2, 5, 3)), np.zeros((2, 5, 3)), None, "vmap"),
        (np.zeros((5, 3)), np.zeros((5, 3)), np.ones(4, bool), "valid must have shape"),
        (np.zeros((5, 3)), np.full((5, 3), 200.0), None, "255"),
    ],
)
def test_bad_shapes_and_values_raise(points, colors, valid, match):
    with pytest.raises(ValueError, match=match):
        perception.oversegment(points, colors, 2, jax.random.key(0), valid=valid)


def test_bad_arguments_raise(before):
    c = before["obs"].cloud
    with pytest.raises(ValueError, match="num_segments"):
        perception.oversegment(c.points, c.colors, 0, jax.random.key(0))
    with pytest.raises(ValueError, match="key"):
        perception.oversegment(c.points, c.colors, 3, 123)
    with pytest.raises(ValueError, match="previous"):
        perception.track(c.points, c.colors, {"centers": np.zeros((3, 3))})
    other = before["seg"]._replace(centers=before["seg"].centers[:3])
    with pytest.raises(ValueError, match="segments"):
        perception.moved(before["seg"], other, 0.02)
    with pytest.raises(ValueError, match="threshold"):
        perception.moved(before["seg"], before["seg"], -1.0)
    with pytest.raises(ValueError, match="workspace box is empty"):
        perception.prepare_scene(c.points, c.colors, lower=UPPER, upper=LOWER, table_height=0.0)
    with pytest.raises(ValueError, match="key is required"):
        perception.prepare_scene(c.points, c.colors, lower=LOWER, upper=UPPER)
    with pytest.raises(ValueError, match="poses"):
        perception.prepare_scene(
            c.points, c.colors, poses=np.eye(3), lower=LOWER, upper=UPPER, table_height=0.0
        )


def test_movement_checks_its_inputs():
    seg = _segmentation(centers=[[0.5, 0.0, 0.05], [0.5, 0.1, 0.05]], normals=[[0, 0, 1]] * 2)
    shifted = seg._replace(centers=seg.centers + jnp.array([[0.0, 0.03, 0.0]]))
    motion = perception.movement(seg, shifted)
    reference = perception.movement_traced(seg, shifted)
    for a, b in zip(motion, reference, strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    np.testing.assert_array_equal(np.asarray(motion.moved), [True, True])
    np.testing.assert_array_equal(np.asarray(perception.moved(seg, shifted)), np.asarray(motion.moved))
    with pytest.raises(ValueError, match="previous must be a miil_jax.perception.Segmentation"):
        perception.movement({"centers": np.zeros((2, 3))}, seg)
    with pytest.raises(ValueError, match="current must be a miil_jax.perception.Segmentation"):
        perception.movement(seg, (np.zeros((2, 3)),))
    with pytest.raises(ValueError, match=r"previous.centers must have shape \(K, 3\)"):
        perception.movement(seg._replace(centers=jnp.zeros((2, 2))), seg)
    with pytest.raises(ValueError, match="previous has 2 segments but current has 1"):
        perception.movement(seg, seg._replace(centers=seg.centers[:1]))
    for bad in (0.0, -0.02, np.nan, np.inf):
        with pytest.raises(ValueError, match="threshold must be a positive finite number"):
            perception.movement(seg, shifted, bad)
    with pytest.raises(ValueError, match="threshold must be a scalar"):
        perception.movement(seg, shifted, np.full(2, 0.02))


def test_voxel_overflow_warns(before):
    with pytest.warns(UserWarning, match="exceed max_points"):
        obs = perception.prepare_scene(
            before["points"], before["colors"], table_height=0.0, lower=LOWER, upper=UPPER, max_points=64
        )
    assert int(obs.cloud.valid.sum()) == 64


def test_large_push_moves_every_segment_of_the_box(before):
    """An 8 cm push, larger than a segment (K = 30 puts 4 on the box): with the propagated
    second pass every segment of the box follows it; plain warm-started k-means (checked
    when this test was written) leaves two of them empty."""
    k = 30
    c = before["obs"].cloud
    seg = perception.oversegment(c.points, c.colors, k, jax.random.key(2), valid=c.valid)
    boxes = DEFAULT_BOXES.copy()
    boxes[MOVED_BOX, 1] += 0.08
    points, colors, box = _scene(5, boxes)
    obs = perception.prepare_scene(points, colors, key=jax.random.key(6), **OPTIONS)
    cur = perception.track(obs.cloud.points, obs.cloud.colors, seg, valid=obs.cloud.valid)
    on_box = np.array([_majority(seg, before["owner"])[i][0] == MOVED_BOX for i in range(k)])
    assert on_box.sum() >= 3
    assert np.all(np.asarray(cur.counts)[on_box] > 0)
    np.testing.assert_array_equal(np.asarray(perception.moved(seg, cur)), on_box)
    majority_after = _majority(cur, _voxel_box(obs, box))
    assert all(majority_after[i][0] == MOVED_BOX for i in np.flatnonzero(on_box))


def _blob_and_sliver():
    """400 grey points of a 20 cm patch and, 20 cm beyond its edge, a 3-point sliver of the same
    colour: k-means++ (which seeds on far points) can give the sliver a segment of its own (with
    keys 0-5: on 4 of them; key 1 is one)."""
    rng = np.random.default_rng(3)
    blob = np.c_[rng.uniform(0.4, 0.6, (400, 2)), np.full(400, 0.05)]
    sliver = np.c_[np.full((3, 1), 0.8), rng.uniform(0.5, 0.51, (3, 1)), np.full((3, 1), 0.05)]
    points = np.concatenate([blob, sliver]).astype(np.float32)
    return points, np.full_like(points, 0.5)


def test_reseed_leaves_no_segment_too_small_to_be_seen_moving():
    """The fix of docs/perception.md, "Where missed movement came from": without re-seeding a
    segment holds only the sliver's 3 points (it can never be reliable); with it, every segment
    has at least min_points points and the sliver joins its nearest other segment."""
    points, colors = _blob_and_sliver()
    key = jax.random.key(1)
    plain = perception.oversegment(points, colors, 6, key, reseed=0)
    assert np.asarray(plain.counts).min() < perception.DEFAULT_MIN_POINTS  # the failure is real
    seg = perception.oversegment(points, colors, 6, key)
    counts = np.asarray(seg.counts)
    assert counts.min() >= perception.DEFAULT_MIN_POINTS and counts.sum() == len(points)
    assert np.asarray(seg.reliable).all()


def test_tracking_passes_and_regain_are_checked(before):
    c = before["obs"].cloud
    for name in ("passes", "regain"):
        for bad in (-1, 1.5, True):
            with pytest.raises(ValueError, match=name):
                perception.track(c.points, c.colors, before["seg"], valid=c.valid, **{name: bad})


def test_reseed_segments_splits_the_one_that_gained_where_it_reaches_furthest():
    """Two blobs merged into segment 0 (segment 1 emptied): re-seeding segment 1 into the segment
    of the highest score puts it at the merged segment's farthest point, and Lloyd steps then give
    each blob its own segment back. Segment 2 (not small) and a small one with no target stay."""
    rng = np.random.default_rng(0)
    a = rng.normal(0.0, 0.01, (20, 2))
    b = rng.normal(0.0, 0.01, (20, 2)) + [1.5, 0.0]
    c = rng.normal(0.0, 0.01, (20, 2)) + [0.0, 5.0]
    features = jnp.asarray(np.concatenate([a, b, c]), jnp.float32)
    valid = jnp.ones(60, bool)
    labels = jnp.asarray([0] * 40 + [2] * 20, jnp.int32)
    centers = jnp.asarray([features[:40].mean(0), [9.0, 9.0], features[40:].mean(0)], jnp.float32)
    centers = centers.at[0, 0].set(0.6)  # nearer blob a, so blob b holds the farthest point
    small = jnp.asarray([False, True, False])
    new = segment.reseed_segments(features, valid, centers, labels, small, jnp.asarray([40, 0, 0]))
    assert float(new[1, 0]) > 1.4  # in blob b
    np.testing.assert_array_equal(np.asarray(new)[[0, 2]], np.asarray(centers)[[0, 2]])
    centers, labels = segment.lloyd(features, valid, new, jnp.ones(3, bool), iterations=5)
    np.testing.assert_array_equal(np.asarray(labels), [0] * 20 + [1] * 20 + [2] * 20)
    # No target with a positive score: nothing moves.
    same = segment.reseed_segments(features, valid, centers, labels, small, jnp.zeros(3))
    np.testing.assert_array_equal(same, centers)


def test_regain_segments_reseeds_a_merged_segment_where_it_would_have_moved():
    """Segments 0 and 1 sat side by side; a push moved both by +1 and segment 0 took all their
    points (segment 1 emptied). Regaining puts segment 1 back among its own points (blob b, where
    it would be had it moved with segment 0), and Lloyd steps give each blob its segment back;
    segment 2, far away and unchanged, is never the neighbour. When the emptied segment's points
    are gone (occluded: only blob a seen), nothing is re-seeded: no point of the neighbour is nearer
    to where it would be than to the neighbour's own centre."""
    rng = np.random.default_rng(0)
    a = rng.normal(0.0, 0.05, (20, 2)) + [1.0, 0.0]
    b = rng.normal(0.0, 0.05, (20, 2)) + [2.5, 0.0]
    c = rng.normal(0.0, 0.05, (20, 2)) + [0.0, 5.0]
    previous = jnp.asarray([[0.0, 0.0], [1.5, 0.0], [0.0, 5.0]], jnp.float32)
    features = jnp.asarray(np.concatenate([a, b, c]), jnp.float32)
    valid = jnp.ones(60, bool)
    labels = jnp.asarray([0] * 40 + [2] * 20, jnp.int32)
    centers = jnp.asarray([features[:40].mean(0), previous[1], features[40:].mean(0)], jnp.float32)
    lost = jnp.asarray([False, True, False])
    gained = jnp.asarray([True, False, False])
    new = segment.regain_segments(features, valid, centers, labels, lost, gained, previous)
    assert float(new[1, 0]) > 2.0  # in blob b
    np.testing.assert_array_equal(np.asarray(new)[[0, 2]], np.asarray(centers)[[0, 2]])
    _, labels_after = segment.lloyd(features, valid, new, jnp.ones(3, bool), iterations=5)
    np.testing.assert_array_equal(np.asarray(labels_after), [0] * 20 + [1] * 20 + [2] * 20)
    # Occluded: only blob a (moved by +1) and blob c are seen; segment 0 kept blob a alone.
    seen = jnp.asarray(np.concatenate([a, c]), jnp.float32)
    labels_seen = jnp.asarray([0] * 20 + [2] * 20, jnp.int32)
    centers_seen = jnp.asarray([seen[:20].mean(0), previous[1], seen[20:].mean(0)], jnp.float32)
    same = segment.regain_segments(
        seen, jnp.ones(40, bool), centers_seen, labels_seen, lost, gained, previous
    )
    np.testing.assert_array_equal(same, centers_seen)


def test_more_passes_follow_a_long_push_at_least_as_well(before):
    """A 12 cm push (three segments' size): each propagated pass closes part of the lag the one
    before left, so the default's passes leave no segment of the box behind that one pass kept."""
    c = before["obs"].cloud
    seg = perception.oversegment(c.points, c.colors, 30, jax.random.key(2), valid=c.valid)
    boxes = DEFAULT_BOXES.copy()
    boxes[MOVED_BOX, 1] += 0.12
    points, colors, _ = _scene(5, boxes)
    obs = perception.prepare_scene(points, colors, key=jax.random.key(6), **OPTIONS)
    on_box = np.array([_majority(seg, before["owner"])[i][0] == MOVED_BOX for i in range(30)])

    def seen(passes):
        cur = perception.track(obs.cloud.points, obs.cloud.colors, seg, valid=obs.cloud.valid, passes=passes)
        return np.asarray(perception.moved(seg, cur))[on_box].sum()

    assert seen(perception.DEFAULT_TRACK_PASSES) >= seen(1)
    assert seen(perception.DEFAULT_TRACK_PASSES) == on_box.sum()


def _tiny_cloud(n=8):
    rng = np.random.default_rng(1)
    return rng.uniform(0, 0.2, (n, 3)).astype(np.float32), rng.uniform(0, 1, (n, 3)).astype(np.float32)


@pytest.mark.parametrize("min_points", [-1, 0, np.nan, 2.5, True, None])
def test_min_points_must_be_a_positive_integer(min_points):
    """-1 or NaN made every segment reliable or none, silently."""
    points, colors = _tiny_cloud()
    with pytest.raises(ValueError, match="min_points must be an integer >= 1"):
        perception.oversegment(points, colors, 2, jax.random.key(0), min_points=min_points)
    seg = perception.oversegment(points, colors, 2, jax.random.key(0), iterations=2)
    with pytest.raises(ValueError, match="min_points must be an integer >= 1"):
        perception.track(points, colors, seg, min_points=min_points)


@pytest.mark.parametrize("valid", [np.ones(8, np.float32), np.ones(8, np.int32), np.full(8, 0.5)])
def test_valid_must_be_a_bool_mask(valid):
    """A float mask was cast to bool (0.5 -> True) without a word."""
    points, colors = _tiny_cloud()
    with pytest.raises(ValueError, match="valid must be a bool mask"):
        perception.oversegment(points, colors, 2, jax.random.key(0), valid=valid)
    with pytest.raises(ValueError, match="valid must be a bool mask"):
        perception.prepare_scene(points, colors, valid, lower=LOWER, upper=UPPER, table_height=0.0)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"num_segments": True}, "num_segments"),
        ({"iterations": 2.0}, "iterations"),
        ({"reseed": -1}, "reseed"),
        ({"compactness": "x"}, "compactness"),
        ({"up": ["a", "b", "c"]}, "up"),
    ],
)
def test_oversegment_names_wrong_types(kwargs, message):
    points, colors = _tiny_cloud()
    args = {"num_segments": 2, **kwargs}
    with pytest.raises(ValueError, match=message):
        perception.oversegment(points, colors, args.pop("num_segments"), jax.random.key(0), **args)


def test_a_cloud_whose_distances_overflow_is_refused_not_one_segment():
    """Eight well-separated clusters give eight segments; the same cloud scaled by 1e30 overflowed
    float32 in the squared distances and silently gave one segment (issue 21): now refused, naming
    points. A scale whose distances stay finite still finds the eight."""
    rng = np.random.default_rng(3)
    centres = np.array([[x, y, z] for x in (0, 0.3) for y in (0, 0.3) for z in (0, 0.3)])
    points = np.concatenate([rng.normal(c, 0.005, (20, 3)) for c in centres]).astype(np.float32)
    colors = rng.uniform(0, 1, points.shape).astype(np.float32)
    for scale in (1.0, 1e6):
        seg = perception.oversegment(points * scale, colors, 8, jax.random.key(0), spacing=0.02 * scale)
        assert int(np.sum(np.asarray(seg.counts) > 0)) == 8, scale
    with pytest.raises(ValueError, match="points spread over .* overflow float32"):
        perception.oversegment(points * 1e30, colors, 8, jax.random.key(0))
