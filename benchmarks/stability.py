"""Stability benchmark: does the simulated world ever blow up?

`--scenes` scenes of the physics study (keys from `--seed`), each run for `--pushes` actions of the
study's loop with the random policy (observe, aimed push, settle, observe), on the native engine
(CPU MuJoCo) or MJX. A scene is unstable when any velocity exceeds the environment's `max_speed`,
is not finite, or (native) MuJoCo warned of a bad acceleration; the native engine never resets a
diverged state silently (`sims.physics.native`).

Rows (`--rows`, native engine):
  compiled   today's native engine: each scene compiled from its randomised MJCF, 50 solver
             iterations;
  patched    the randomised sizes and masses written into the nominal compiled model, as the live
             simulator did before (derived fields such as bounding boxes stay nominal);
  mjcf-solver  compiled scenes, but the MJCF's 6 solver iterations (MJX's choice).

    PYTHONPATH=. python benchmarks/stability.py --scenes 200 --pushes 5 \
        --out benchmarks/results/stability-cpu.json
    PYTHONPATH=. python benchmarks/stability.py --engine mjx --scenes 4 --pushes 2
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from miil_jax import episode
from miil_jax.perception import Aim
from sims.physics import batch, env, loop, native, scene

ROWS = ("compiled", "patched", "mjcf-solver")


def patched_scene(cfg, params):
    """The pre-fix live simulator's model: randomised fields written into the nominal model."""
    model, info = scene.make_scene(cfg.objects)
    for name in ("geom_rgba", "geom_friction", "body_mass", "body_inertia", "geom_size", "geom_pos",
                 "geom_rbound", "body_pos", "body_ipos"):  # fmt: skip
        getattr(model, name)[:] = np.asarray(getattr(params, name))
    env.configure_model(model, info, cfg)
    model.opt.iterations = native.SOLVER["iterations"]
    model.opt.ls_iterations = native.SOLVER["ls_iterations"]
    model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_AUTORESET)
    return model


def mjcf_solver_scene(cfg, params, compile_scene=native.compile_scene):
    model = compile_scene(cfg, params)
    model.opt.iterations, model.opt.ls_iterations = 6, 8
    return model


def run(args, row: str) -> dict:
    cfg_env = env.default_config(objects=args.objects)
    if args.engine == "mjx":
        env_obj = env.PushEnv(cfg_env)
    else:
        # A row's model change is made in this process, so it runs its scenes here (1 worker).
        env_obj = native.NativeEnv(cfg_env, workers=args.workers if row == "compiled" else 1)
    original = native.compile_scene
    if row == "patched":
        native.compile_scene = patched_scene
    elif row == "mjcf-solver":
        native.compile_scene = mjcf_solver_scene
    try:
        cfg = loop.LoopConfig(episode=episode.EpisodeConfig(segments=args.segments, aim=Aim()))
        keys = jax.random.split(jax.random.key(args.seed), args.scenes)
        informed = jnp.zeros(args.scenes, bool)  # random pushes: every kind of push gets tried
        timings = {}
        start = time.perf_counter()
        result = batch.run_batches(
            env_obj, cfg, keys, informed, args.pushes, batch=args.batch, progress=not args.no_progress,
            timings=timings,
        )  # fmt: skip
        wall = time.perf_counter() - start
    finally:
        native.compile_scene = original
    unstable = np.asarray(result["unstable"])
    return {
        "row": row,
        "engine": args.engine,
        "scenes": args.scenes,
        "pushes_per_scene": args.pushes,
        "pushes": int(args.scenes * args.pushes),
        "unstable_scenes": int(unstable.sum()),
        "unstable_fraction": float(unstable.mean()),
        "unstable_indices": np.where(unstable)[0].tolist(),
        "force_stops": float(np.asarray(result["stopped"]).mean()),
        "wall_s": wall,
        "action_s": timings["action_s"],
    }


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--engine", choices=("mujoco", "mjx"), default="mujoco")
    parser.add_argument("--rows", default="compiled", help=f"comma-separated rows of {ROWS} (native engine)")
    parser.add_argument("--scenes", type=int, default=200)
    parser.add_argument("--pushes", type=int, default=5)
    parser.add_argument("--objects", type=int, default=4)
    parser.add_argument("--segments", type=int, default=30)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workers", type=int, default=None, help="native processes (default: one per core)")
    parser.add_argument("--batch", type=int, default=0, help="scenes per chunk (0: all)")
    parser.add_argument("--no-progress", action="store_true")
    parser.add_argument("--out", type=Path, default=None, help="JSON file for the rows")
    args = parser.parse_args(argv)
    rows = [r.strip() for r in args.rows.split(",") if r.strip()]
    for r in rows:
        if r not in ROWS:
            parser.error(f"unknown row {r!r}; rows: {', '.join(ROWS)}")
    if args.engine == "mjx":
        rows = ["mjx"]
    out = []
    for r in rows:
        res = run(args, "compiled" if r == "mjx" else r)
        res["row"] = r
        out.append(res)
        print(json.dumps({k: v for k, v in res.items() if k != "action_s"}))
        if args.out is not None:
            args.out.parent.mkdir(parents=True, exist_ok=True)
            args.out.write_text(json.dumps({"rows": out}, indent=1) + "\n")


if __name__ == "__main__":
    main()
