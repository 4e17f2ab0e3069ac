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

Times are from one batched call per row (compile excluded), so compare rows within one run.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from miil_jax import episode
from miil_jax.perception import Aim
from sims.physics import camera, env, loop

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
    """The scenes' first loop state (observed and segmented), with the baseline environment."""
    env0 = env.PushEnv(env.default_config(objects=args.objects, **env.LEGACY_PUSH))
    cfg = loop.LoopConfig(
        episode=episode.EpisodeConfig(segments=args.segments),
        camera=camera.CameraConfig(width=args.width, height=args.height),
    )
    init, _, _ = loop.make_loop(env0, cfg)
    keys = jax.random.split(jax.random.key(args.seed), args.scenes)
    start = time.perf_counter()
    carry = jax.block_until_ready(jax.jit(jax.vmap(init))(keys))
    return env0, cfg, carry, time.perf_counter() - start


def _body_object(env_obj) -> np.ndarray:
    info = env_obj.info
    out = np.zeros(env_obj.mj_model.nbody, np.int32)
    out[info.object_bodies] = info.body_object
    return out


def run_row(name, args, env0, cfg0, carry):
    overrides, aim = row_settings(name)
    env_r = env.PushEnv(env.default_config(objects=args.objects, **overrides))
    cfg = cfg0._replace(episode=cfg0.episode._replace(aim=aim))
    scenes, k = carry.g.shape
    push = jax.jit(jax.vmap(lambda ep, c: loop.candidate_pushes(env_r, cfg, ep, c)))(
        carry.episode, carry.cloud
    )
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
    states = jax.tree.map(lambda x: x[scene_of], carry.state)

    def push_once(state, action):
        # The scene's state in this row's model: its constraint arrays differ in size between
        # friction cones, so the physics data is remade and the positions copied (the first state
        # of a scene is at rest: positions are all it has).
        data = mjx.make_data(env_r.model).replace(
            qpos=state.data.qpos, qvel=state.data.qvel, ctrl=state.data.ctrl
        )
        return env_r.step(dataclasses.replace(state, data=data), action)

    step = jax.jit(jax.vmap(push_once))
    t0 = time.perf_counter()
    compiled = step.lower(states, actions).compile()
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    after = jax.block_until_ready(compiled(states, actions))
    run_s = time.perf_counter() - t0

    # Truth: the pushed segment's anchor point, every object's bodies.
    body = np.asarray(carry.anchor_body)[scene_of, seg]
    local = np.asarray(carry.anchor_local)[scene_of, seg]

    def anchor(data):
        xpos, xmat = np.asarray(data.xpos), np.asarray(data.xmat)
        rows = np.arange(len(seg))
        return xpos[rows, body] + np.einsum("nij,nj->ni", xmat[rows, body], local)

    moved_part = np.linalg.norm(anchor(after.data) - anchor(states.data), axis=-1) > 0.02
    body_object = _body_object(env_r)
    target = body_object[body]  # the pushed segment's object (1-based)
    bodies = env_r.info.object_bodies
    shift = np.linalg.norm(
        np.asarray(after.data.xpos)[:, bodies] - np.asarray(states.data.xpos)[:, bodies], axis=-1
    )
    objects = env_r.info.num_objects
    obj_of_body = env_r.info.body_object  # (bodies,)
    moved_obj = np.zeros((len(seg), objects + 1), bool)
    for j, o in enumerate(obj_of_body):
        moved_obj[:, o] |= shift[:, j] > 0.02
    others = moved_obj.copy()
    others[np.arange(len(seg)), target] = False
    z_before = np.asarray(states.data.xmat)[:, bodies][..., 2]  # (n, bodies, 3) body z axes
    z_after = np.asarray(after.data.xmat)[:, bodies][..., 2]
    tilt = np.degrees(np.arccos(np.clip(np.sum(z_before * z_after, -1), -1.0, 1.0)))
    metrics = after.metrics
    stopped = np.asarray(metrics["stopped"])
    touched = np.asarray(metrics["touched"])[np.arange(len(seg)), target]
    unstable = np.asarray(metrics["unstable"])
    outcome = {
        "success": moved_part,
        "force_stop": stopped,
        "slid_off": touched & ~stopped & ~moved_part,
        "missed": ~touched & ~moved_part,
        "toppled": np.any(tilt > 45.0, -1),
        "other_moved": np.any(others[:, 1:], -1),
        "unstable": unstable,
    }
    n = int(valid.sum())
    reason = np.asarray(push.reason)
    evaluated = np.asarray(carry.evaluated)
    steps = sum(env_r.config.phase_steps())
    return {
        "row": name,
        "change": {r: c for r, _, c, *_ in CHANGES}[name],
        "parent": {r: p for r, p, *_ in CHANGES}[name],
        "settings": {**overrides, "aim": aim._asdict() if aim is not None else None},
        "pushes": n,
        "rate": {key: float(v[valid].mean()) if n else None for key, v in outcome.items()},
        "count": {key: int(v[valid].sum()) for key, v in outcome.items()},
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


def table(rows) -> str:
    """A markdown table of the rows (rates in percent)."""
    base = rows[0]["s_per_push_batched"]
    keys = ("success", "force_stop", "slid_off", "missed", "toppled", "other_moved", "unstable")
    head = "| row | pushes | " + " | ".join(k.replace("_", " ") for k in keys)
    head += " | feasible | steps/push | time/push vs first row |\n"
    head += "|---" * (len(keys) + 5) + "|\n"
    lines = []
    for r in rows:
        rates = " | ".join("-" if r["rate"][k] is None else f"{100 * r['rate'][k]:.0f} %" for k in keys)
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
