"""The physics study's JAX stages, timed by part against the forms they replaced on 2026-12-24
(docs/physics.md, "Time"): choosing a push (aiming every segment's push from the cloud, then the
arm's reachability check, IK of every candidate's waypoints) and the look after it (the voxel grid
of the merged views). Tracking's Lloyd steps: benchmarks/bench_lloyd.py.

    python benchmarks/bench_study_parts.py [--scenes 32] [--repeats 3] [--seed 0]

The scenes are the study's own (native MuJoCo, side pushes, drawn from `--seed`, settled and seen).
Each part runs today's form and the one before in the same run, jitted and vmapped over the scenes
as the study's stages are; prints the median ms per scene after compilation, the ratio, and how far
the two agree (aims and voxel grids: every field equal; IK: reached flags equal, and the largest
joint difference of the pushes both reach).
"""

from __future__ import annotations

import argparse
import contextlib
import time

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from miil_jax import episode
from miil_jax.perception import aim, cloud
from robots import kinematics
from sims.physics import camera, loop, native
from sims.physics.env import EnvConfig


def _occupancy_scatter(distance, mask, cell, cells):
    """`aim._occupancy` before: a scatter of every point into (K, cells)."""
    index = jnp.floor(distance / cell).astype(jnp.int32)
    inside = mask & (index < cells)
    return jax.vmap(lambda i, m: jnp.zeros(cells, bool).at[jnp.where(m, i, cells)].set(True, mode="drop"))(
        index, inside
    )


def _site_jacobian_jacfwd(chain, q, site="rod_tip"):
    """`kinematics.site_jacobian` before: `jax.jacfwd` of the forward kinematics."""

    def task(q):
        fk = kinematics.forward_kinematics(chain, q)
        return jnp.concatenate([fk[site], fk["tool_axis"]])

    y, jac = task(q), jax.jacfwd(task)(q)
    return y[:3], y[3:], jac[:3], jac[3:]


def _voxel_slots_paired(key, max_points: int):
    """`cloud._voxel_slots` before: keys sorted with their indices, rows scattered back."""
    big, num = jnp.iinfo(jnp.int32).max, key.shape[0]
    sorted_key, order = lax.sort((key, lax.iota(jnp.int32, num)), num_keys=1)
    new = jnp.concatenate([jnp.ones((1,), bool), sorted_key[1:] != sorted_key[:-1]])
    slot_sorted = jnp.where(sorted_key == big, max_points, jnp.cumsum(new.astype(jnp.int32)) - 1)
    slot = jnp.zeros((num,), jnp.int32).at[order].set(slot_sorted)
    return slot, jnp.sum(new & (sorted_key != big)).astype(jnp.int32)


@contextlib.contextmanager
def _swapped(module, name, value):
    """`module.name` set to `value` inside the block: the form a helper replaced, timed inside the
    real stage around it (the helpers are private; only this benchmark swaps them, by name)."""
    saved = getattr(module, name)
    setattr(module, name, value)
    try:
        yield
    finally:
        setattr(module, name, saved)


def _time(make, args, repeats):
    """(output, median seconds) of a fresh jit of `make()` (traced with whatever is swapped in)."""
    fn = make()
    out = jax.block_until_ready(fn(*args))
    spent = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        spent.append(time.perf_counter() - t)
    return out, float(np.median(spent))


def _equal(a, b) -> bool:
    pairs = zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True)
    return all(bool(jnp.array_equal(x, y, equal_nan=True)) for x, y in pairs)


def _study_scenes(seed: int, scenes: int):
    """The study's loop configuration, environment, first carry of `scenes` trials of `seed`, and
    the camera images of a second look at them (the look after a push, without the push)."""
    cfg = loop.LoopConfig(episode=episode.EpisodeConfig(aim=aim.SIDE_AIM))
    env = native.NativeEnv(EnvConfig(), workers=1)
    nl = native.NativeLoop(env, cfg)
    keys = jax.random.split(jax.random.key(seed), scenes)
    try:
        carry = nl.init(keys)
        world = native.World(env.config, jax.tree.map(np.asarray, carry.state.params), 1)
        try:
            world.restore(carry.state.physics, np.asarray(carry.state.unstable))
            dist, geom = world.cast(np.asarray(nl.poses, float), nl.rays)
        finally:
            world.close()
    finally:
        nl.close()

    def render(d, g, params, key):
        return camera.views_from_hits(
            dist=d,
            geom=g,
            geom_rgba=params.geom_rgba,
            key=key,
            geom_object=env.info.geom_object,
            config=cfg.camera,
        )

    images = jax.vmap(render)(jnp.asarray(dist), jnp.asarray(geom), carry.state.params, keys)
    return cfg, env, nl.poses, carry, images, keys


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenes", type=int, default=32, help="scenes of the study, batched")
    parser.add_argument("--repeats", type=int, default=3, help="timed repeats after compilation")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    if args.scenes < 1 or args.repeats < 1:
        parser.error("--scenes and --repeats must be at least 1")
    cfg, env, poses, carry, images, keys = _study_scenes(args.seed, args.scenes)
    ep, seen = carry.episode, carry.cloud
    length, approach = env.config.push_distance, env.config.pre_distance

    def aim_one(e, c):
        return episode.candidates(cfg.episode, e, length=length, approach=approach, cloud=c)

    def aims():
        return jax.jit(jax.vmap(aim_one))

    def plans():
        return jax.jit(jax.vmap(jax.vmap(lambda c, d: env.plan(c, d))))

    def looks():
        return jax.jit(jax.vmap(lambda im, k: loop.look(cfg, im, poses, k)))

    rows = []
    with _swapped(aim, "_occupancy", _occupancy_scatter):
        push_before, t_before = _time(aims, (ep, seen), args.repeats)
    push, t_today = _time(aims, (ep, seen), args.repeats)
    rows.append(
        ("aim", "scatter", "bit words", t_before, t_today, f"every field equal: {_equal(push, push_before)}")
    )

    with _swapped(kinematics, "site_jacobian", _site_jacobian_jacfwd):
        path_before, t_before = _time(plans, (push.contact, push.direction), args.repeats)
    path, t_today = _time(plans, (push.contact, push.direction), args.repeats)
    reached, before = np.asarray(path.reached), np.asarray(path_before.reached)
    dq = np.max(np.abs(np.asarray(path.waypoints - path_before.waypoints)), axis=(-2, -1))
    agree = (f"reached equal: {bool(np.all(reached == before))}, largest joint difference where both reach "
             f"{float(np.max(np.where(reached & before, dq, 0.0))):.1e} rad")  # fmt: skip
    rows.append(("reachability", "jacfwd", "one pass", t_before, t_today, agree))

    with _swapped(cloud, "_voxel_slots", _voxel_slots_paired):
        obs_before, t_before = _time(looks, (images, keys), args.repeats)
    obs, t_today = _time(looks, (images, keys), args.repeats)
    rows.append(
        (
            "look",
            "paired sort",
            "keys alone",
            t_before,
            t_today,
            f"every field equal: {_equal(obs, obs_before)}",
        )
    )

    n = args.scenes
    rays = images.valid.shape[-1] * images.valid.shape[-2]
    print(f"{n} scenes of seed {args.seed}, {push.feasible.shape[-1]} segments, {rays} rays each; "
          f"ms per scene (median of {args.repeats}), the form before and today's:")  # fmt: skip
    for part, old, new, t_old, t_new, agree in rows:
        print(f"{part:13s} {old:>12s} {1e3 * t_old / n:7.2f}   {new:>10s} {1e3 * t_new / n:7.2f}   "
              f"ratio {t_new / t_old:.2f}   {agree}")  # fmt: skip


if __name__ == "__main__":
    main()
