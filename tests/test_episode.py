"""The perception-level step of Algorithm 1 (``miil_jax.episode``) on a synthetic table.

Two views of five boxes; between them the first box is shifted 5 cm. Every test reuses one
compiled step (module-scoped fixtures): ``begin`` and ``after_push`` are jitted once each.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from miil_jax import episode, model, planner
from miil_jax.perception import movement_traced, oversegment_traced, push_geometry, track_traced
from miil_jax.perception.synthetic import DEFAULT_BOXES, tabletop_scene

CFG = episode.EpisodeConfig(
    segments=16, voxel_size=0.01, max_points=1024, spacing=0.05,
    workspace_lower=(0.2, -0.45, -0.05), workspace_upper=(0.9, 0.45, 0.4),
)  # fmt: skip
SHIFT = 0.05  # metres, box 0 along +y
LENGTH, APPROACH = 0.06, 0.05


def _views(boxes, seed):
    """Two identical camera-frame views (identity and a translated camera) of the same table."""
    points, colors, _ = tabletop_scene(np.random.default_rng(seed), 3000, boxes)
    offset = np.array([0.0, 0.0, 0.5], np.float32)
    poses = np.stack([np.eye(4), np.eye(4)]).astype(np.float32)
    poses[1, :3, 3] = offset
    pts = np.stack([points, points - offset])  # the second camera sees the same points
    return episode.Views(
        jnp.asarray(pts),
        jnp.asarray(np.stack([colors, colors])),
        jnp.ones(pts.shape[:2], bool),
        jnp.asarray(poses),
    )


@pytest.fixture(scope="module")
def run():
    moved_boxes = DEFAULT_BOXES.copy()
    moved_boxes[0, 1] += SHIFT
    before, after = _views(DEFAULT_BOXES, 0), _views(moved_boxes, 1)
    begin = jax.jit(lambda v, k: (lambda o: (o, episode.begin(CFG, o, k)))(episode.prepare(CFG, v, k)))
    after_push = jax.jit(
        lambda ep, v, pushed, k: episode.after_push(CFG, ep, pushed, episode.prepare(CFG, v, k))
    )
    obs0, ep0 = begin(before, jax.random.key(0))
    push = episode.candidates(CFG, ep0, length=LENGTH, approach=APPROACH)
    pushed = int(episode.select(CFG, ep0, jax.random.key(1), push.feasible, True))
    ep1, seen = after_push(ep0, after, pushed, jax.random.key(2))
    return dict(before=before, after=after, obs0=obs0, ep0=ep0, push=push, pushed=pushed, ep1=ep1, seen=seen)


def _box_of_segments(seg, boxes):
    """Box (by nearest centre in x, y) of every valid segment; -1 for the table or none."""
    centers = np.asarray(seg.centers)
    xy = boxes[:, :2]
    d = np.linalg.norm(centers[:, None, :2] - xy[None], axis=-1)
    inside = d.min(1) < 0.08
    return np.where(np.asarray(seg.valid) & inside & (centers[:, 2] > 0.015), d.argmin(1), -1)


def test_begin_is_prepare_then_oversegment_then_planner_init(run):
    obs0 = run["obs0"]
    assert obs0.cloud.points.shape == (CFG.max_points, 3)
    np.testing.assert_allclose(obs0.viewpoint, [0.0, 0.0, 0.25], atol=1e-6)  # mean camera position
    seg = jax.jit(
        lambda o, k: oversegment_traced(
            o.cloud, k, CFG.compactness / CFG.spacing, CFG.min_points, jnp.asarray(episode.UP), o.viewpoint,
            num_segments=CFG.segments, iterations=CFG.kmeans_iterations,
        )
    )(obs0, jax.random.key(0))  # fmt: skip
    np.testing.assert_array_equal(run["ep0"].segmentation.labels, seg.labels)
    fresh = planner.init(CFG.segments)
    np.testing.assert_array_equal(run["ep0"].planner.counts, fresh.counts)
    assert int(run["ep0"].planner.num_actions) == 0
    # The table is gone: every kept point is above the margin.
    pts = np.asarray(obs0.cloud.points)[np.asarray(obs0.cloud.valid)]
    assert pts.shape[0] > 100 and (pts[:, 2] > CFG.table_margin - 0.005).all()


def test_candidates_are_push_geometry_of_the_segments(run):
    push, ep0 = run["push"], run["ep0"]
    ref = push_geometry(
        ep0.segmentation, CFG.workspace_lower, CFG.workspace_upper, length=LENGTH, approach=APPROACH
    )
    for a, b in zip(push, ref, strict=True):
        np.testing.assert_array_equal(a, b)
    assert push.feasible.any()


def test_select_is_the_planners_choice_for_either_policy(run):
    ep0, feasible = run["ep0"], run["push"].feasible
    for seed in range(3):
        key = jax.random.key(10 + seed)
        informed = episode.select(CFG, ep0, key, feasible, True)
        random = episode.select(CFG, ep0, key, feasible, False)
        assert int(informed) == int(planner.select_traced(ep0.planner, key, feasible, "informed"))
        assert int(random) == int(planner.select_traced(ep0.planner, key, feasible, "random"))
        assert bool(feasible[int(informed)]) and bool(feasible[int(random)])


def test_after_push_sees_the_shifted_box_move_and_counts_it(run):
    ep0, ep1, seen = run["ep0"], run["ep1"], run["seen"]
    boxes = _box_of_segments(ep0.segmentation, DEFAULT_BOXES)
    moved = np.asarray(seen.moved)
    on_box0 = (boxes == 0) & np.asarray(seen.reliable)
    others = (boxes > 0) & np.asarray(seen.reliable)
    assert on_box0.sum() >= 1 and others.sum() >= 4
    assert moved[on_box0].all(), "segments of the shifted box must move"
    assert not moved[others].any(), "segments of the other boxes must stay"
    # The planner learnt exactly this outcome.
    expected = model.update_counts_traced(ep0.planner.counts, run["pushed"], seen.moved)
    np.testing.assert_array_equal(ep1.planner.counts, expected)
    assert int(ep1.planner.num_actions) == 1


def test_after_push_is_track_then_learn(run):
    ep0, after = run["ep0"], run["after"]
    obs = jax.jit(lambda v, k: episode.prepare(CFG, v, k))(after, jax.random.key(2))
    seg, seen = jax.jit(lambda e, o: episode.track(CFG, e, o))(ep0, obs)
    tracked = track_traced(
        obs.cloud, ep0.segmentation, CFG.min_points, jnp.asarray(episode.UP), obs.viewpoint,
        iterations=CFG.track_iterations,
    )  # fmt: skip
    np.testing.assert_allclose(seg.centers, tracked.centers, atol=1e-6)
    np.testing.assert_array_equal(
        seen.moved, movement_traced(ep0.segmentation, tracked, CFG.move_threshold).moved
    )
    np.testing.assert_array_equal(seen.moved, run["seen"].moved)
    learnt = episode.learn(CFG, ep0, run["pushed"], seen.moved, seg)
    np.testing.assert_array_equal(learnt.planner.counts, run["ep1"].planner.counts)


def test_a_batch_of_episodes_is_a_vmap(run):
    """Two scenes at once: the vmapped step equals the step of each."""
    views = jax.tree.map(lambda a, b: jnp.stack([a, b]), run["before"], run["after"])
    keys = jax.random.split(jax.random.key(0), 2)
    batched = jax.jit(jax.vmap(lambda v, k: episode.begin(CFG, episode.prepare(CFG, v, k), k)))(views, keys)
    single = jax.jit(lambda v, k: episode.begin(CFG, episode.prepare(CFG, v, k), k))(run["after"], keys[1])
    np.testing.assert_array_equal(batched.segmentation.labels[1], single.segmentation.labels)


def test_sparse_look_names_what_cannot_be_trusted(run):
    """A look is trusted when every segment has min_points points and no voxel was dropped; a
    cloud capped below its occupied voxels, and segments left with a point or two, are both said."""
    assert episode.sparse_look(CFG, run["obs0"], run["ep0"].segmentation) is None
    few = run["ep0"].segmentation.counts.at[:2].set(1)
    message = episode.sparse_look(CFG, run["obs0"], run["ep0"].segmentation._replace(counts=few))
    assert message.startswith("2 of 16 segments have fewer than 5 points")
    capped = run["obs0"]._replace(num_voxels=jnp.asarray(CFG.max_points + 7))
    message = episode.sparse_look(CFG, capped, run["ep0"].segmentation)
    assert message == f"{CFG.max_points + 7} occupied voxels, 7 beyond max_points dropped"
