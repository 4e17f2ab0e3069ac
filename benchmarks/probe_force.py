"""Force-torque readings of scripted pushes: through free air, and at an object.

Answers where the study's force stops come from: if pushes that touch nothing read far below the
stop threshold (`EnvConfig.force_limit`, 60 N), the stops come from contacts, not from the tool's
own inertia. Four scenes (seed 0); free-air pushes start at the table's corners, away from the
objects; object pushes hit the first part of object 1 from -x at its centre height.

    PYTHONPATH=. python benchmarks/probe_force.py --out results/probe_force.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from sims.physics import env

FREE_AIR = np.array(  # contact point (3,), direction (3,): nothing within reach of these pushes
    [
        [0.40, 0.35, 0.03, 1, 0, 0],
        [0.40, -0.35, 0.03, 1, 0, 0],
        [0.85, 0.35, 0.03, -1, 0, 0],
        [0.45, 0.0, 0.03, 0, 1, 0],
    ],
    np.float32,
)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=0, help="scene seed")
    parser.add_argument("--out", default="results/probe_force.json", help="JSON output file")
    args = parser.parse_args(argv)

    push_env = env.PushEnv(env.default_config(objects=4))
    states = jax.jit(jax.vmap(push_env.reset))(jax.random.split(jax.random.key(args.seed), len(FREE_AIR)))
    step = jax.jit(jax.vmap(push_env.step))
    part = np.asarray(states.obs["part_pos"])[:, 0]
    at_object = np.concatenate([part - [0.05, 0.0, 0.0], np.tile([1.0, 0.0, 0.0], (len(part), 1))], 1)
    at_object[:, 2] = part[:, 2]
    result = {"force_limit_n": push_env.config.force_limit}
    for name, actions in (("free_air", FREE_AIR), ("at_object", at_object.astype(np.float32))):
        metrics = step(states, jnp.asarray(actions)).metrics
        result[name] = {k: np.asarray(metrics[k]).tolist() for k in ("max_force", "stopped", "reached")}
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2))
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
