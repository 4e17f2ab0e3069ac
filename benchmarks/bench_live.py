"""Decision latency of the live planner: from a new observation to the chosen, checked push.

    python benchmarks/bench_live.py [--segments 30] [--repeats 20] [--out results/bench_live.json]

Takes one real observation of the simulated PA-10's table (three viewpoints, ``sims.physics.driver``), then
times, after warm-up (compilation excluded), each stage of what ``miil live`` does between the
camera and the arm: merge (``episode.prepare``), track (``episode.track``), learn (count update
and EM), score and choose (candidates, expected gain, arg-max), and plan and check (IK of the
push, ``hw.safety.check``). Medians over ``--repeats``; the machine is named in the output.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from hw import safety
from hw.executor import Executor
from miil_jax import episode
from miil_jax.perception import Aim
from robots.interface import PushCommand
from sims.physics.driver import SimDriver
from studies import live_session


def _median(fn, repeats):
    fn()  # warm-up (compiles)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return float(np.median(times)), fn()


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--segments", type=int, default=30, help="K")
    parser.add_argument("--repeats", type=int, default=20, help="timed calls of each stage")
    parser.add_argument("--seed", type=int, default=0, help="scene")
    parser.add_argument("--out", default="results/bench_live.json", help="JSON output")
    args = parser.parse_args(argv)
    with jax.numpy_rank_promotion("allow"), Executor(SimDriver(args.seed, speed=8.0)) as robot:
        cloud = robot.observe(live_session.VIEWS)
        q0, _ = robot.driver.joint_state()
    cfg = episode.EpisodeConfig(segments=args.segments, aim=Aim())  # aimed, as miil live's
    steps = live_session.Steps(cfg)
    views = live_session.views_of(cloud)
    key = jax.random.key(0)
    obs = steps.prepare(views, key)
    ep = steps.begin(obs, key)
    kin = robot.kinematics
    stages = {}
    stages["merge"], obs = _median(lambda: steps.prepare(views, key), args.repeats)
    stages["track"], (seg, seen) = _median(lambda: steps.track(ep, obs), args.repeats)
    stages["learn"], ep = _median(lambda: steps.learn(ep, 0, seen.moved, seg), args.repeats)

    def choose():
        push = steps.candidates(ep, obs.cloud)
        return push, steps.select(ep, key, push.feasible, True)

    stages["score_and_choose"], (push, v) = _median(choose, args.repeats)
    command = PushCommand(np.asarray(push.contact[v], float), np.asarray(push.direction[v], float))

    def plan_and_check():
        plan = kin.plan_push(command, q0)
        return jnp.asarray(safety.check(command, plan, robot.limits).ok)

    stages["plan_and_check"], ok = _median(plan_and_check, args.repeats)
    total = sum(stages.values())
    result = {
        "machine": f"{platform.processor() or platform.machine()}, {jax.devices()[0]}",
        "segments": args.segments,
        "points_per_view": int(cloud.points.shape[1]),
        "views": int(cloud.points.shape[0]),
        "stage_s": stages,
        "observe_to_chosen_push_s": total,
        "stage_fraction": {k: s / total for k, s in stages.items()},
        "check_ok": bool(ok),
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2))
    print(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    main()
