"""Benchmark of the physics study: time per action and where it goes.

Runs a batch of `--trials` x 2 scenes (both policies) for `--actions` actions through the full loop
(`sims.physics.loop`), then times each stage alone on the same batch, each jitted and vmapped:
physics (`PushEnv.step`: IK, push, settle), camera (ray casting every viewpoint), perception
(merge, table removal, voxel grid, tracking, movement) and planning (push geometry, IK feasibility of
every segment's push, selection with the information gain, count update and EM). Writes a JSON file
with the timings and simulated steps per second.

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

from miil_jax import episode, planner
from sims.physics import batch, camera, env, loop


def _time(fn, *args, repeats):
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
    parser.add_argument("--actions", type=int, default=3, help="actions of the full-loop run (>= 2)")
    parser.add_argument("--objects", type=int, default=4, help="objects per scene")
    parser.add_argument("--segments", type=int, default=30, help="segments per scene (K)")
    parser.add_argument("--width", type=int, default=64, help="camera image width (pixels)")
    parser.add_argument("--height", type=int, default=48, help="camera image height (pixels)")
    parser.add_argument("--movement", choices=("perception", "truth"), default="perception")
    parser.add_argument("--batch", type=int, default=0, help="scenes per chunk (0: the whole batch)")
    parser.add_argument("--seed", type=int, default=0, help="scene seed")
    parser.add_argument("--repeats", type=int, default=3, help="timed calls of each stage")
    parser.add_argument("--out", default="results/bench_physics.json", help="JSON output file")
    args = parser.parse_args(argv)
    if args.trials < 1 or args.actions < 2 or args.repeats < 1:
        raise ValueError("--trials >= 1, --actions >= 2 and --repeats >= 1 are required")

    t_start = time.perf_counter()
    env_obj = env.PushEnv(env.default_config(objects=args.objects))
    cfg = loop.LoopConfig(
        episode=episode.EpisodeConfig(segments=args.segments),
        movement=args.movement,
        camera=camera.CameraConfig(width=args.width, height=args.height),
    )
    scenes = 2 * args.trials
    keys = jax.random.split(jax.random.key(args.seed), scenes)
    informed = jnp.arange(scenes) < args.trials
    # The full loop exactly as the study runs it (sharded over all local devices, in chunks).
    timings = {}
    full = batch.run_batches(
        env_obj, cfg, keys, informed, args.actions, batch=args.batch, progress=False, timings=timings,
        keep_carry=True,
    )  # fmt: skip
    size = timings["chunk_scenes"]
    per_action = timings["action_s"][1 : args.actions]  # first chunk, after the compiling call

    # Each stage alone on one chunk (the first chunk's state after the loop), jitted and vmapped.
    carry = full["carry"]
    ep = carry.episode
    push = jax.vmap(lambda e, c: loop.candidate_pushes(env_obj, cfg, e, c))(ep, carry.cloud)
    actions = jnp.concatenate([push.contact[:, 0], push.direction[:, 0]], -1)
    t_physics, _ = _time(jax.jit(jax.vmap(env_obj.step)), carry.state, actions, repeats=args.repeats)
    poses = env_obj.camera_poses(cfg.views, cfg.look_at)

    def render(state, key):
        return env_obj.render(state, poses, key, cfg.camera)

    render_keys = jax.random.split(jax.random.key(1), size)
    t_camera, images = _time(jax.jit(jax.vmap(render)), carry.state, render_keys, repeats=args.repeats)

    def perceive(images, ep):
        views = episode.Views(images.points, images.colors, images.valid, poses)
        obs = episode.prepare(cfg.episode, views, jax.random.key(0))
        return episode.track(cfg.episode, ep, obs)[1].moved

    t_perception, moved = _time(jax.jit(jax.vmap(perceive)), images, ep, repeats=args.repeats)

    def plan(ep, cloud, key, moved):
        feasible = loop.candidate_pushes(env_obj, cfg, ep, cloud).feasible
        v = planner.select_traced(ep.planner, key, feasible, "informed")
        return planner.update_traced(ep.planner, v, moved)

    plan_keys = jax.random.split(jax.random.key(2), size)
    t_planning, _ = _time(jax.jit(jax.vmap(plan)), ep, carry.cloud, plan_keys, moved, repeats=args.repeats)

    steps = sum(env_obj.config.phase_steps())
    action_s = float(np.median(per_action))
    stages = {"physics": t_physics, "camera": t_camera, "perception": t_perception, "planning": t_planning}
    chunks = -(-scenes // size)
    result = {
        "device": str(jax.devices()[0]),
        "devices": len(jax.devices()),
        "batch_scenes": scenes,
        "chunk_scenes": size,
        "image": [args.width, args.height],
        "views": len(cfg.views),
        "objects": args.objects,
        "segments": args.segments,
        "movement": args.movement,
        "init_s_with_compile": timings["init_s"][0],
        "first_action_s_with_compile": timings["action_s"][0],
        "action_s_median": action_s,
        "action_s_per_scene": action_s / size,
        "physics_steps_per_action": steps,
        "simulated_steps_per_s": size * steps / action_s,
        "stage_s": stages,
        "stage_fraction": {k: v / sum(stages.values()) for k, v in stages.items()},
        "projected_study_s (15 actions, without compile)": 15 * action_s * chunks,
        "wall_s": time.perf_counter() - t_start,
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2))
    print(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    main()
