"""Benchmark: perception's movement against the simulator's, by cause, on the study's own pushes.

Runs the physics study's loop (native MuJoCo, side pushes, both policies on the same scenes) for
``--trials`` paired trials on each of ``--seeds``, and compares every segment's observed movement
(tracked centre moved more than the threshold, reliable before and after) with the simulator's
(the point of the segment's part that carried its centre at the first look moved more than the
threshold; `sims.physics.loop`). Rates over the segments other than the pushed one:

* ``missed``: moved according to the simulator, not seen moving; split by cause:
  ``lost_before`` (fewer than ``min_points`` points before the push; ``never_reliable``: since the
  first look), ``lost_after`` (reliable before, not after), ``near_threshold`` (reliable, the true
  displacement under 1.5 x the threshold), ``left_behind`` (reliable, moved further, the tracked
  centre did not follow);
* ``pushed_missed``: the pushed segment itself moved and was not seen moving (same causes);
* ``false``: seen moving, still according to the simulator (``jitter``: true displacement under
  half the threshold; ``near_threshold``: the rest);
* ``co_motion``: over pushes whose pushed segment moved (simulator), the share of the other
  evaluated segments of its object seen moving, and moving according to the simulator.

``--variant`` runs named perception settings one after the other on the same scenes (``today``: the
defaults; ``before``: the settings before docs/perception.md's "Where missed movement came from";
and the one-change-at-a-time steps between them), so each fix is measured alone. Also the time per
look (ray casting, and the JAX stage after the push: tracking, movement and the EM refit), median
over the actions after the first (which compiles). ``--render-timing`` instead times MuJoCo's own
OpenGL depth renderer (``mujoco.Renderer``, EGL or OSMesa through ``MUJOCO_GL``) against ray
casting (``mj_multiRay``) per view at several resolutions.

    python benchmarks/perception_truth.py --out results/perception-truth.json
    python benchmarks/perception_truth.py --variant before today --seeds 11 12 13
    MUJOCO_GL=egl python benchmarks/perception_truth.py --render-timing 64x48 160x120 640x480
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from miil_jax.perception import SIDE_AIM
from sims.physics import camera, loop, native
from sims.physics.env import EnvConfig
from studies.results import outputs

# Perception settings by name: camera (width, height; None: the default) and EpisodeConfig fields
# (unnamed ones: the defaults). "before" is the study's perception until 2026-12-24; each step adds
# one change towards "today", the defaults.
_OLD = dict(camera=(64, 48), voxel_size=0.008, max_points=2048, reseed=0, track_passes=1, track_regain=0)
VARIANTS = {
    "before": _OLD,
    "reseed": {**_OLD, "reseed": 4},
    "passes": {**_OLD, "reseed": 4, "track_passes": 3},
    "camera": {**_OLD, "reseed": 4, "track_passes": 3, "camera": (160, 120)},
    "voxels": {**_OLD, "reseed": 4, "track_passes": 3, "camera": (160, 120), "voxel_size": 0.005,
               "max_points": 4096},  # fmt: skip
    "regain": {**_OLD, "reseed": 4, "track_passes": 3, "camera": (160, 120), "voxel_size": 0.005,
               "max_points": 4096, "track_regain": 1},  # fmt: skip; the default since 2026-12-24
    "track5": dict(camera=None, track_iterations=5),  # track's own default; measured, not adopted
    "today": dict(camera=None),
}


def loop_config(variant: str) -> loop.LoopConfig:
    """The study's loop configuration (side pushes) with `variant`'s perception settings."""
    spec = VARIANTS[variant]
    ep = loop.LoopConfig().episode._replace(aim=SIDE_AIM)
    ep = ep._replace(**{k: v for k, v in spec.items() if k != "camera" and v is not None})
    cam = camera.CameraConfig() if spec["camera"] is None else camera.CameraConfig(*spec["camera"])
    return loop.LoopConfig(episode=ep, camera=cam)


def run_seed(nl: native.NativeLoop, seed: int, trials: int, actions: int) -> dict:
    """Both policies on `trials` scenes of `seed`: the records and the counts before/after."""
    keys = jax.random.split(jax.random.key(seed), trials)
    keys = jnp.concatenate([keys, keys])
    informed = jnp.arange(2 * trials) < trials
    carry = nl.init(keys)
    first = np.asarray(carry.episode.segmentation.counts)
    records, before, after, looks = [], [], [], []
    for _ in range(actions):
        before.append(np.asarray(carry.episode.segmentation.counts))
        spent = dict(nl.seconds)
        carry, record = nl.act(carry, informed)
        looks.append({k: nl.seconds[k] - spent[k] for k in ("cast", "learn")})
        after.append(np.asarray(carry.episode.segmentation.counts))
        records.append(jax.tree.map(np.asarray, record))
    stacked = jax.tree.map(lambda *x: np.stack(x, 1), *records)._asdict()
    return dict(
        **stacked, before=np.stack(before, 1), after=np.stack(after, 1), first=first,
        objects=np.asarray(carry.g), evaluated=np.asarray(carry.evaluated), looks=looks[1:],
    )  # fmt: skip


def _rate(mask, total):
    return float(mask.sum() / total.sum()) if total.any() else None


def rates(r: dict, min_points: int, threshold: float) -> dict:
    """The module docstring's rates from `run_seed`'s arrays (several seeds concatenated)."""
    moved, truth, pushed = r["moved"], r["moved_truth"], r["pushed"]
    B, A, K = moved.shape
    is_pushed = np.zeros_like(moved)
    np.put_along_axis(is_pushed, pushed[:, :, None], True, 2)
    lost_before = r["before"] < min_points
    never = np.broadcast_to((r["first"] < min_points)[:, None, :], moved.shape)
    lost_after = ~lost_before & (r["after"] < min_points)
    reliable = ~lost_before & ~lost_after
    near = reliable & (r["displacement_truth"] < 1.5 * threshold)
    causes = dict(
        lost_before=lost_before, never_reliable=lost_before & never, lost_after=lost_after,
        near_threshold=near, left_behind=reliable & ~near,
    )  # fmt: skip

    def missed(where):
        went = where & truth
        miss = went & ~moved
        return {"rate": _rate(miss, went), "moved": int(went.sum()),
                **{k: _rate(miss & c, went) for k, c in causes.items()}}  # fmt: skip

    still = ~is_pushed & ~truth
    false = still & moved
    jitter = r["displacement_truth"] < 0.5 * threshold
    ev = r["evaluated"]
    success = np.take_along_axis(truth, pushed[:, :, None], 2)[..., 0]
    same = (r["objects"][:, None, :] == np.take_along_axis(r["objects"], pushed, 1)[:, :, None]) & ~is_pushed
    same &= ev[:, None, :] & np.take_along_axis(ev, pushed, 1)[:, :, None] & success[:, :, None]
    return {
        "pushes": int(B * A),
        "missed": missed(~is_pushed),
        "missed_evaluated": missed(~is_pushed & ev[:, None, :]),
        "pushed_missed": missed(is_pushed),
        "false": {"rate": _rate(false, still), "jitter": _rate(false & jitter, still),
                  "near_threshold": _rate(false & ~jitter, still)},  # fmt: skip
        "co_motion_same_object": {"seen": _rate(same & moved, same), "simulator": _rate(same & truth, same)},
        "unreliable_at_first_look": float((r["first"] < min_points).mean()),
        "points_per_segment_first_look": {
            "median": float(np.median(r["first"])),
            "p10": float(np.percentile(r["first"], 10)),
        },
    }


def run_variant(variant: str, seeds, trials: int, actions: int, workers: int) -> dict:
    cfg = loop_config(variant)
    ep = cfg.episode
    nl = native.NativeLoop(native.NativeEnv(EnvConfig(), workers=workers), cfg)
    t0 = time.perf_counter()
    try:
        runs = [run_seed(nl, s, trials, actions) for s in seeds]
    finally:
        nl.close()
    wall = time.perf_counter() - t0
    merged = {k: np.concatenate([r[k] for r in runs]) for k in runs[0] if k != "looks"}
    looks = [x for r in runs for x in r["looks"]]
    per_seed = {str(s): rates(r, ep.min_points, ep.move_threshold) for s, r in zip(seeds, runs, strict=True)}
    scenes = 2 * trials
    return {
        "settings": {
            "camera": [cfg.camera.width, cfg.camera.height], "voxel_size": ep.voxel_size,
            "max_points": ep.max_points, "reseed": ep.reseed, "track_passes": ep.track_passes,
            "track_regain": ep.track_regain,
            "segments": ep.segments, "min_points": ep.min_points, "move_threshold": ep.move_threshold,
        },  # fmt: skip
        "all_seeds": rates(merged, ep.min_points, ep.move_threshold),
        "per_seed": per_seed,
        "per_look_s": {
            "scenes": scenes,
            "cast": float(np.median([x["cast"] for x in looks])),
            "after_push_jax": float(np.median([x["learn"] for x in looks])),
        },
        "wall_s": wall,
    }


def _render_depth_and_segmentation(renderer, data, cam, option):
    """The two passes a renderer needs for the camera model: depth, and the geom of every pixel."""
    renderer.update_scene(data, cam, option)
    renderer.enable_depth_rendering()
    renderer.render()
    renderer.disable_depth_rendering()
    renderer.enable_segmentation_rendering()
    renderer.render()
    renderer.disable_segmentation_rendering()


def render_timing(sizes, repeats: int) -> dict:
    """Per view: `mj_multiRay` ray casting vs `mujoco.Renderer` (depth and segmentation passes)."""
    import mujoco

    from sims.physics import scene

    cfg = loop.LoopConfig()
    env = native.NativeEnv(EnvConfig(), workers=1)
    params = jax.device_get(scene.randomize(jax.random.key(0), env.mj_model, env.info))
    world = native.Scenes(env.config, [jax.tree.map(np.asarray, params)])
    model, data = world.models[0], world.datas[0]
    poses = np.asarray(env.camera_poses(cfg.views, cfg.look_at), float)[:1]
    out = {"gl": os.environ.get("MUJOCO_GL"), "sizes": {}}
    for w, h in sizes:
        rays = camera.pixel_rays(camera.CameraConfig(width=w, height=h))
        world.cast(poses, rays)
        t0 = time.perf_counter()
        for _ in range(repeats):
            world.cast(poses, rays)
        row = {"ray_cast_ms": 1e3 * (time.perf_counter() - t0) / repeats}
        try:
            model.vis.global_.fovy = camera.CameraConfig().fovy
            renderer = mujoco.Renderer(model, h, w)
        except Exception as e:  # no OpenGL context (MUJOCO_GL unset or its library missing)
            row["renderer"] = f"unavailable: {type(e).__name__}: {e}"
            out["sizes"][f"{w}x{h}"] = row
            continue
        cam = mujoco.MjvCamera()
        cam.type = mujoco.mjtCamera.mjCAMERA_FREE
        view, at = np.asarray(cfg.views[0]), np.asarray(cfg.look_at)
        offset = view - at
        cam.lookat[:] = at
        cam.distance = float(np.linalg.norm(offset))
        cam.azimuth = float(np.degrees(np.arctan2(offset[1], offset[0])))
        cam.elevation = float(-np.degrees(np.arcsin(offset[2] / cam.distance)))
        option = mujoco.MjvOption()
        option.geomgroup[:] = camera.VISIBLE_GROUPS
        _render_depth_and_segmentation(renderer, data, cam, option)
        t0 = time.perf_counter()
        for _ in range(repeats):
            _render_depth_and_segmentation(renderer, data, cam, option)
        row["renderer_depth_and_segmentation_ms"] = 1e3 * (time.perf_counter() - t0) / repeats
        renderer.close()
        out["sizes"][f"{w}x{h}"] = row
    return out


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[11, 12, 13], help="scene seeds")
    parser.add_argument("--trials", type=int, default=10, help="paired trials per seed (2 x scenes)")
    parser.add_argument("--actions", type=int, default=10, help="pushes per trial")
    parser.add_argument(
        "--variant", nargs="+", default=["today"], choices=sorted(VARIANTS), help="perception settings"
    )
    parser.add_argument("--workers", type=int, default=None, help="native engine processes")
    parser.add_argument(
        "--render-timing", nargs="+", metavar="WxH", help="time the renderer against ray casting instead"
    )
    parser.add_argument("--repeats", type=int, default=10, help="--render-timing: timed repeats")
    parser.add_argument("--out", help="write the JSON here too (atomically)")
    args = parser.parse_args(argv)
    if min(args.trials, args.actions) < 1:
        parser.error("--trials and --actions must be at least 1")
    host = {"machine": platform.machine(), "cpus": os.cpu_count(), "devices": [str(d) for d in jax.devices()]}
    if args.render_timing:
        try:
            sizes = [tuple(int(v) for v in s.lower().split("x")) for s in args.render_timing]
        except ValueError:
            parser.error("--render-timing takes sizes like 160x120")
        result = {"host": host, **render_timing(sizes, args.repeats)}
    else:
        result = {"host": host, "seeds": args.seeds, "trials": args.trials, "actions": args.actions}
        result["variants"] = {}
        for v in args.variant:
            print(f"variant {v} ...", file=sys.stderr, flush=True)
            result["variants"][v] = run_variant(v, args.seeds, args.trials, args.actions, args.workers)
            row = result["variants"][v]["all_seeds"]
            print(f"  missed {row['missed']['rate']:.3f}, pushed missed {row['pushed_missed']['rate']:.3f}, "
                  f"false {row['false']['rate']:.3f}", file=sys.stderr, flush=True)  # fmt: skip
    text = json.dumps(result, indent=1)
    print(text)
    if args.out:
        outputs.write_text(args.out, text + "\n")


if __name__ == "__main__":
    main()
