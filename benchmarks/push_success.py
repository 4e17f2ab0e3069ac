"""Push-outcome benchmark: how often does a simulated push move what it pushes, and why not?

A fixed set of scenes (the study's: `--scenes` keys from `--seed`, observed and over-segmented
exactly as a trial's first step) and, in each, `--pushes` of the study's candidate pushes, drawn
at random among the feasible ones with one fixed key. Every push starts from the scene's first
state. Each configuration (a row: environment settings and push aiming) runs the same scenes;
each row is its parent row plus one change (from `baseline`, today's set-up), and each reports,
from the simulator's truth:

* success: the pushed segment's part moved >= 2 cm (the study's `moved_truth` of that segment);
* force stop: the force limit stopped the push;
* slid off: the rod touched the pushed segment's object, no force stop, and the part did not move;
* missed: the rod never touched that object (and the part did not move);
* toppled: some object's up axis turned by more than 45 degrees;
* other moved: some other object moved more than 2 cm;
* unstable: NaN or an exploding state (the study drops such scenes);
* feasible: feasible pushes per evaluated segment, and why the others were rejected;
* physics steps per push; compile and run time of the batch; seconds per push (batched).

    PYTHONPATH=. python benchmarks/push_success.py --scenes 4 --pushes 6 --out results/push_cpu.json
    PYTHONPATH=. python benchmarks/push_success.py --scenes 50 --pushes 6 --rows baseline,compliant
    PYTHONPATH=. python benchmarks/push_success.py --scenes 2 --pushes 3 --rows aimed-firm --compare

Rates come with 95 % Wilson intervals. `--engine mujoco` (the default) runs the pushes on the native
engine, `--engine mjx` on MJX; `--compare` runs every push on both (from the same first states)
and reports how often they agree. Times are from one batched call per row (compile excluded), so
compare rows within one run.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from miil_jax import episode
from miil_jax.perception import Aim
from sims.physics import camera, env, loop, native, scene

# Rows: (name, parent row, what changes, env fields, aim). A row has its parent's settings plus
# its own change, so each row measures one change. `docs/physics.md` ("Pushes") has the measured
# table and which changes were kept.
FIRM = {"max_lead": 0.05, "force_filter": 0.075, "retreat": True}
CHANGES = (
    ("baseline", None, "the set-up before these changes (env.LEGACY_PUSH)", env.LEGACY_PUSH, None),
    ("contacts", "baseline", "object solref 10 ms (>= 2 steps of 4 ms)", {"contact_timeconst": 0.01}, None),
    ("elliptic", "contacts", "elliptic cones, impratio 10", {"cone": "elliptic", "impratio": 10.0}, None),
    (
        "slow", "contacts", "free travel 3 cm at 15 cm/s, then 5 cm at 5 cm/s",
        {"pre_distance": 0.03, "approach_speed": 0.15, "push_speed": 0.05, "push_distance": 0.05}, None,
    ),
    (
        "compliant", "slow", "kp x0.3, target leads joints by <= 0.02 rad, force low-passed 75 ms, retreat",
        {"stiffness": 0.3, "max_lead": 0.02, "force_filter": 0.075, "retreat": True}, None,
    ),
    ("firm", "slow", "kp as before, lead <= 0.05 rad, force low-passed 75 ms, retreat", FIRM, None),
    ("aimed", "compliant", "friction cone, 1/3-1/2 height, free path, no neighbour ahead", {}, Aim()),
    ("aimed-firm", "firm", "the same aim on the firm arm", {}, Aim()),
    ("aim-only", "baseline", "the aim alone, on today's arm and contacts", {}, Aim()),
    (
        "aimed-grid", "aimed-firm",
        "9 candidate pushes a segment: the paper's and 8 side headings through the point under its centre",
        {}, Aim(headings=9, snap=False),
    ),
    ("aimed-multi", "aimed-grid", "side pushes turned against the face they meet", {}, Aim(headings=9)),
    (
        "aimed-vertical", "aimed-multi", "side pushes' cone from the face's horizontal normal (tilt ignored)",
        {}, Aim(headings=9, vertical_faces=True),
    ),
    ("aimed-17", "aimed-vertical", "16 side headings, not 8", {}, Aim(headings=17, vertical_faces=True)),
)  # fmt: skip
ROWS = tuple(name for name, *_ in CHANGES)


def row_settings(name: str):
    """Environment overrides and aim of row `name` (its parents' changes, then its own)."""
    rows = {row: (parent, fields, aim) for row, parent, _, fields, aim in CHANGES}
    if name not in rows:
        raise ValueError(f"unknown row {name!r}; rows: {', '.join(ROWS)}")
    parent, fields, aim = rows[name]
    overrides, parent_aim = row_settings(parent) if parent is not None else ({}, None)
    return {**overrides, **fields}, aim if aim is not None else parent_aim


def _first_states(args):
    """The scenes' first loop state (observed and segmented), with the baseline environment, on
    `args.engine`; with the scene parameters each engine's pushes start from."""
    env_cfg = env.default_config(objects=args.objects, **env.LEGACY_PUSH)
    cfg = loop.LoopConfig(
        episode=episode.EpisodeConfig(segments=args.segments),
        camera=camera.CameraConfig(width=args.width, height=args.height),
    )
    keys = jax.random.split(jax.random.key(args.seed), args.scenes)
    start = time.perf_counter()
    if args.engine == "mjx":
        env0 = env.PushEnv(env_cfg)
        init, _, _ = loop.make_loop(env0, cfg)
        carry = jax.block_until_ready(jax.jit(jax.vmap(init))(keys))
    else:
        env0 = native.NativeEnv(env_cfg, workers=args.workers or None)
        steps = native.NativeLoop(env0, cfg)
        carry = steps.init(keys)
        steps.close()
    return env0, cfg, carry, time.perf_counter() - start


def _body_object(env_obj) -> np.ndarray:
    info = env_obj.info
    out = np.zeros(env_obj.mj_model.nbody, np.int32)
    out[info.object_bodies] = info.body_object
    return out


def _scene_keys(args):
    """The scene keys of the loop's first state (`loop.make_loop`'s init splits each trial key)."""
    keys = jax.random.split(jax.random.key(args.seed), args.scenes)
    return jax.vmap(lambda k: jax.random.split(k, 4)[0])(keys)


def execute(engine, env_cfg, args, scene_keys, scene_of, actions, waypoints):
    """Every push from its scene's first state on `engine`: (frames before, frames after, metrics,
    compile seconds, run seconds); frames are (xpos (n, nbody, 3), xmat (n, nbody, 3, 3))."""
    if engine == "mjx":
        env_r = env.PushEnv(env_cfg)
        states = jax.jit(jax.vmap(env_r.reset))(scene_keys[scene_of])
        step = jax.jit(jax.vmap(env_r.step))
        t0 = time.perf_counter()
        compiled = step.lower(states, actions).compile()
        compile_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        after = jax.block_until_ready(compiled(states, actions))
        run_s = time.perf_counter() - t0
        frames = [(np.asarray(s.data.xpos), np.asarray(s.data.xmat)) for s in (states, after)]
        return frames[0], frames[1], jax.tree.map(np.asarray, after.metrics), compile_s, run_s
    setup = env.PushSetup(env_cfg)
    params = jax.device_get(jax.jit(jax.vmap(lambda k: scene.randomize(k, setup.mj_model, setup.info)))(
        scene_keys[scene_of]
    ))  # fmt: skip
    with native.World(env_cfg, params, workers=args.workers or None) as world:
        before = world.frames()
        t0 = time.perf_counter()
        metrics = world.push(np.asarray(waypoints))
        run_s = time.perf_counter() - t0
        after = world.frames()
    return before, after, metrics, 0.0, run_s


def wilson(k: int, n: int, z: float = 1.96):
    """The 95 % Wilson score interval of a rate k / n."""
    if n == 0:
        return None
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return [float(max(0.0, centre - half)), float(min(1.0, centre + half))]


def outcomes(env_r, carry, scene_of, seg, before, after, metrics) -> dict:
    """Per push: success, force stop, slid off, missed, toppled, other moved, unstable (bool)."""
    body = np.asarray(carry.anchor_body)[scene_of, seg]
    local = np.asarray(carry.anchor_local)[scene_of, seg]
    rows = np.arange(len(seg))

    def anchor(frames):
        xpos, xmat = frames
        return xpos[rows, body] + np.einsum("nij,nj->ni", xmat[rows, body], local)

    displacement = np.linalg.norm(anchor(after) - anchor(before), axis=-1)
    moved_part = displacement > 0.02
    body_object = _body_object(env_r)
    target = body_object[body]  # the pushed segment's object (1-based)
    bodies = env_r.info.object_bodies
    shift = np.linalg.norm(after[0][:, bodies] - before[0][:, bodies], axis=-1)
    objects = env_r.info.num_objects
    moved_obj = np.zeros((len(seg), objects + 1), bool)
    for j, o in enumerate(env_r.info.body_object):
        moved_obj[:, o] |= shift[:, j] > 0.02
    others = moved_obj.copy()
    others[rows, target] = False
    z_before = before[1][:, bodies][..., 2]  # (n, bodies, 3) body z axes
    z_after = after[1][:, bodies][..., 2]
    tilt = np.degrees(np.arccos(np.clip(np.sum(z_before * z_after, -1), -1.0, 1.0)))
    stopped = np.asarray(metrics["stopped"])
    touched = np.asarray(metrics["touched"])[rows, target]
    return {
        "success": moved_part,
        "force_stop": stopped,
        "slid_off": touched & ~stopped & ~moved_part,
        "missed": ~touched & ~moved_part,
        "toppled": np.any(tilt > 45.0, -1),
        "other_moved": np.any(others[:, 1:], -1),
        "unstable": np.asarray(metrics["unstable"]),
        "displacement": displacement,
    }


def run_row(name, args, env0, cfg0, carry):
    overrides, aim = row_settings(name)
    env_cfg = env.default_config(objects=args.objects, **overrides)
    env_r = env.PushSetup(env_cfg)
    cfg = cfg0._replace(episode=cfg0.episode._replace(aim=aim))
    scenes, k = carry.g.shape
    jc = carry if args.engine == "mjx" else carry._replace(state=None)
    push = jax.jit(jax.vmap(lambda ep, c: loop.candidate_pushes(env_r, cfg, ep, c)))(jc.episode, jc.cloud)
    # The same random priority in every row; the `pushes` best feasible segments of each scene.
    priority = jax.random.uniform(jax.random.key(args.seed + 1), (scenes, k))
    priority = jnp.where(push.feasible, priority, -jnp.inf)
    score, chosen = jax.lax.top_k(priority, args.pushes)  # (scenes, pushes)
    valid = np.asarray(jnp.isfinite(score)).reshape(-1)
    scene_of = np.repeat(np.arange(scenes), args.pushes)
    seg = np.asarray(chosen).reshape(-1)
    contact = push.contact[scene_of, seg]
    direction = push.direction[scene_of, seg]
    actions = jnp.concatenate([contact, direction], -1)
    waypoints = jax.jit(jax.vmap(lambda c, d: env_r.plan(c, d).waypoints))(contact, direction)
    scene_keys = _scene_keys(args)
    engines = ("mujoco", "mjx") if args.compare else (args.engine,)
    result = {}
    for engine in engines:
        before, after, metrics, compile_s, run_s = execute(
            engine, env_cfg, args, scene_keys, scene_of, actions, waypoints
        )
        outcome = outcomes(env_r, carry, scene_of, seg, before, after, metrics)
        result[engine] = (outcome, metrics, compile_s, run_s)
    outcome, metrics, compile_s, run_s = result[engines[0]]
    n = int(valid.sum())
    reason = np.asarray(push.reason)
    evaluated = np.asarray(carry.evaluated)
    steps = sum(env_cfg.phase_steps())
    keys = ("success", "force_stop", "slid_off", "missed", "toppled", "other_moved", "unstable")
    row = {
        "row": name,
        "engine": engines[0],
        "change": {r: c for r, _, c, *_ in CHANGES}[name],
        "parent": {r: p for r, p, *_ in CHANGES}[name],
        "settings": {**overrides, "aim": aim._asdict() if aim is not None else None},
        "pushes": n,
        "rate": {key: float(outcome[key][valid].mean()) if n else None for key in keys},
        "count": {key: int(outcome[key][valid].sum()) for key in keys},
        "interval_95": {key: wilson(int(outcome[key][valid].sum()), n) for key in keys},
        "feasible_per_evaluated_segment": float((reason[evaluated] == 0).mean()),
        "rejected": {
            why: int((reason[evaluated] == i).sum()) for i, why in enumerate(loop.REJECTIONS) if i > 0
        },
        "max_force_median_n": float(np.median(np.asarray(metrics["max_force"])[valid])) if n else None,
        "physics_steps_per_push": steps,
        "compile_s": compile_s,
        "run_s": run_s,
        "s_per_push_batched": run_s / len(seg),
        "simulated_steps_per_s": len(seg) * steps / run_s,
    }
    if args.compare:  # the same pushes on both engines
        a, b = result["mujoco"][0], result["mjx"][0]
        both = valid & ~a["unstable"] & ~b["unstable"]
        diff = np.abs(a["displacement"] - b["displacement"])[both]
        same_success, same_stop = a["success"] == b["success"], a["force_stop"] == b["force_stop"]
        row["engines"] = {
            "pushes_compared": int(both.sum()),
            "agree_success": float(same_success[both].mean()),
            "agree_force_stop": float(same_stop[both].mean()),
            "agree_both": float((same_success & same_stop)[both].mean()),
            "displacement_difference_m": {
                "median": float(np.median(diff)), "p90": float(np.percentile(diff, 90)),
                "max": float(diff.max()),
            },
            "mjx_rate": {key: float(b[key][valid].mean()) for key in keys},
            "mjx_run_s": result["mjx"][3],
            "native_run_s": result["mujoco"][3],
            "native_vs_mjx_steps_per_s": result["mjx"][3] / result["mujoco"][3],
        }  # fmt: skip
    return row


def table(rows) -> str:
    """A markdown table of the rows (rates in percent)."""
    base = rows[0]["s_per_push_batched"]
    keys = ("success", "force_stop", "slid_off", "missed", "toppled", "other_moved", "unstable")
    head = "| row | pushes | " + " | ".join(k.replace("_", " ") for k in keys)
    head += " | feasible | steps/push | time/push vs first row |\n"
    head += "|---" * (len(keys) + 5) + "|\n"
    lines = []
    for r in rows:
        def rate(k, r=r):
            if r["rate"][k] is None:
                return "-"
            lo, hi = r["interval_95"][k]
            return f"{100 * r['rate'][k]:.0f} % ({100 * lo:.0f}-{100 * hi:.0f})"

        rates = " | ".join(rate(k) for k in keys)
        lines.append(
            f"| {r['row']} | {r['pushes']} | {rates} | {100 * r['feasible_per_evaluated_segment']:.0f} % |"
            f" {r['physics_steps_per_push']} | {r['s_per_push_batched'] / base:.2f}x |"
        )
    return head + "\n".join(lines)


def main(argv=None):
    parser = argparse.ArgumentParser(
        description=__doc__.splitlines()[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    parser.add_argument("--scenes", type=int, default=4, help="scenes (the study's first scenes of --seed)")
    parser.add_argument("--pushes", type=int, default=6, help="pushes per scene, among the feasible ones")
    parser.add_argument("--rows", default="all", help=f"'all' or comma-separated rows of: {', '.join(ROWS)}")
    parser.add_argument("--objects", type=int, default=4, help="objects per scene")
    parser.add_argument("--segments", type=int, default=30, help="segments per scene (K)")
    parser.add_argument("--width", type=int, default=64, help="camera image width (pixels)")
    parser.add_argument("--height", type=int, default=48, help="camera image height (pixels)")
    parser.add_argument("--seed", type=int, default=0, help="scene seed")
    parser.add_argument("--engine", choices=("mujoco", "mjx"), default="mujoco", help="physics engine")
    parser.add_argument("--workers", type=int, default=0, help="native engine's processes (0: one per core)")
    parser.add_argument(
        "--compare", action="store_true",
        help="run every push on both engines (the first states from the native engine) and report how "
        "often they agree",
    )  # fmt: skip
    parser.add_argument("--out", default="results/push_success.json", help="JSON output file")
    args = parser.parse_args(argv)
    rows = list(ROWS) if args.rows == "all" else [r.strip() for r in args.rows.split(",") if r.strip()]
    for r in rows:
        row_settings(r)  # unknown rows fail before any work
    if args.scenes < 1 or args.pushes < 1:
        parser.error("--scenes and --pushes must be >= 1")
    t_start = time.perf_counter()
    env0, cfg, carry, init_s = _first_states(args)
    results = []
    failed = {}
    for name in rows:
        try:
            results.append(run_row(name, args, env0, cfg, carry))
        except Exception as error:  # one row's failure is reported, the other rows still run
            failed[name] = f"{type(error).__name__}: {error}"
            print(f"row {name} failed: {failed[name]}", flush=True)
            continue
        print(json.dumps(results[-1]), flush=True)
    report = {
        "device": str(jax.devices()[0]),
        "engine": args.engine,
        "scenes": args.scenes,
        "pushes_per_scene": args.pushes,
        "image": [args.width, args.height],
        "segments": args.segments,
        "objects": args.objects,
        "seed": args.seed,
        "init_s_with_compile": init_s,
        "rows": results,
        "failed_rows": failed,
        "wall_s": time.perf_counter() - t_start,
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp")
    tmp.write_text(json.dumps(report, indent=2, allow_nan=False))
    tmp.replace(out)
    if results:
        print(table(results))
    return report


if __name__ == "__main__":
    main()
