"""Benchmark of the physics study: time per action and where it goes.

Runs a batch of `--trials` x 2 scenes (both policies) for `--actions` actions through the full loop
(`sims.physics.loop`), then times each stage alone on the same batch, each jitted and vmapped:
physics (`PushEnv.step`: IK, push, settle), camera (ray casting every viewpoint), perception
(merge, table removal, voxel grid, tracking) and planning (selection with the information gain,
count update and EM). Writes a JSON file with the timings and simulated steps per second.

    PYTHONPATH=. python benchmarks/bench_physics.py --trials 1 --actions 3 \\
        --out results/bench_physics_cpu.json
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from miil_jax import planner
from miil_jax.perception import motion, segment
from sims.physics import camera, env, loop


def _time(fn, *args, repeats=3):
    out = jax.block_until_ready(fn(*args))  # compile
    start = time.perf_counter()
    for _ in range(repeats):
        out = jax.block_until_ready(fn(*args))
    return (time.perf_counter() - start) / repeats, out


def main(argv=None):
    parser = argparse.ArgumentParser(
        description=__doc__.splitlines()[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    parser.add_argument("--trials", type=int, default=1, help="trials per policy (batch = 2 x trials)")
    parser.add_argument("--actions", type=int, default=3, help="actions of the full-loop run")
    parser.add_argument("--objects", type=int, default=4)
    parser.add_argument("--segments", type=int, default=30)
    parser.add_argument("--width", type=int, default=64)
    parser.add_argument("--height", type=int, default=48)
    parser.add_argument("--movement", choices=("perception", "truth"), default="perception")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="results/bench_physics.json")
    args = parser.parse_args(argv)

    env_obj = env.PushEnv(env.default_config(objects=args.objects))
    cfg = loop.LoopConfig(
        segments=args.segments,
        movement=args.movement,
        camera=camera.CameraConfig(width=args.width, height=args.height),
    )
    init, act, _ = loop.make_loop(env_obj, cfg)
    batch = 2 * args.trials
    keys = jax.random.split(jax.random.key(args.seed), batch)
    informed = jnp.arange(batch) < args.trials
    t0 = time.perf_counter()
    init_b, act_b = jax.jit(jax.vmap(init)), jax.jit(jax.vmap(act))
    carry = jax.block_until_ready(init_b(keys))
    t_init = time.perf_counter() - t0
    t0 = time.perf_counter()
    carry, _ = jax.block_until_ready(act_b(carry, informed))
    t_first = time.perf_counter() - t0
    per_action = []
    for _ in range(max(args.actions - 1, 0)):
        t0 = time.perf_counter()
        carry, _ = jax.block_until_ready(act_b(carry, informed))
        per_action.append(time.perf_counter() - t0)

    # Stages alone on the same batch.
    seg = carry.segmentation
    push = jax.vmap(lambda s: motion.push_geometry(s, cfg.workspace_lower, cfg.workspace_upper))(seg)
    actions = jnp.concatenate([push.contact[:, 0], push.direction[:, 0]], -1)
    t_physics, _ = _time(jax.jit(jax.vmap(env_obj.step)), carry.state, actions)
    view_q, _ = camera.viewpoint_joints(env_obj.chain, env_obj.index, cfg.views, cfg.look_at)
    poses = jax.vmap(lambda q: camera.camera_pose(env_obj.chain, q))(jnp.asarray(view_q))

    def render(state, key):
        model = loop._scene_model(env_obj, state)
        return camera.render_views(model, state.data, poses, key, env_obj.info.geom_object, cfg.camera)

    t_camera, images = _time(
        jax.jit(jax.vmap(render)), carry.state, jax.random.split(jax.random.key(1), batch)
    )

    def perceive(images, seg):
        obs = loop.observe_cloud(
            images.points, images.colors, images.valid, poses, jnp.asarray(cfg.workspace_lower),
            jnp.asarray(cfg.workspace_upper), cfg.voxel_size, 0.0, 0.01, jax.random.key(0),
            max_points=cfg.max_points, num_hypotheses=1, sample_size=1, known_table=True,
        )  # fmt: skip
        up = jnp.array([0.0, 0.0, 1.0])
        return segment.track_cloud(obs.cloud, seg, cfg.min_points, up, None, iterations=cfg.kmeans_iterations)

    t_perception, _ = _time(jax.jit(jax.vmap(perceive)), images, seg)

    def plan(state, key, moved):
        v = planner.select_traced(state, key, None, "informed")
        return planner.observe_traced(state, v, moved)

    moved = jnp.zeros((batch, args.segments), bool).at[:, :3].set(True)
    t_planning, _ = _time(
        jax.jit(jax.vmap(plan)), carry.planner, jax.random.split(jax.random.key(2), batch), moved
    )

    steps = sum(env_obj.config.phase_steps())
    action_s = float(np.median(per_action)) if per_action else t_first
    result = {
        "device": str(jax.devices()[0]),
        "devices": len(jax.devices()),
        "batch_scenes": batch,
        "image": [args.width, args.height],
        "views": len(cfg.views),
        "segments": args.segments,
        "movement": args.movement,
        "init_s_with_compile": t_init,
        "first_action_s_with_compile": t_first,
        "action_s_median": action_s,
        "action_s_per_scene": action_s / batch,
        "physics_steps_per_action": steps,
        "simulated_steps_per_s": batch * steps / action_s,
        "stage_s": {
            "physics": t_physics,
            "camera": t_camera,
            "perception": t_perception,
            "planning": t_planning,
        },
        "projected_study_s (15 actions, without compile)": 15 * action_s,
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2))
    print(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    main()
