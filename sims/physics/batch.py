"""Many trials of the physics loop at once: vmapped, sharded over all local devices, in chunks.

`run_batches(env, cfg, keys, informed, actions)` runs one trial per key (the policy of each is the
traced flag `informed`) and returns every record as numpy arrays. The batch is split into chunks
of `batch` scenes (bounding device memory), each padded to a multiple of the device count and
sharded along its batch axis (`jax.sharding.NamedSharding` over a 1-D mesh), so the same code uses
one GPU or several; every chunk reuses the same compiled step.
"""

from __future__ import annotations

import functools
import math
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec
from tqdm import tqdm

from sims.physics import loop

__all__ = ["PER_TRIAL", "chunk_size", "combine_chunks", "device_sharding", "pad_batch", "run_batches"]

PER_TRIAL = ("unstable", "evaluated", "objects")  # (n, ...) per trial, not per action


def device_sharding():
    """NamedSharding over a 1-D mesh of all local devices, the batch axis split across them."""
    devices = np.array(jax.devices())
    return NamedSharding(Mesh(devices, ("batch",)), PartitionSpec("batch")), len(devices)


def pad_batch(x, size: int):
    """Pads the leading axis of `x` to `size` rows by repeating its rows cyclically."""
    n = x.shape[0]
    if size < n:
        raise ValueError(f"cannot pad a batch of {n} to {size}")
    return x if size == n else x[jnp.arange(size) % n]


def chunk_size(batch: int, requested: int, devices: int) -> int:
    """Scenes per chunk: `requested` (0: the whole batch) rounded up to a multiple of `devices`."""
    if requested < 0:
        raise ValueError(f"--batch must be >= 0, got {requested}")
    size = batch if requested == 0 else min(requested, batch)
    return math.ceil(size / devices) * devices


def run_batches(
    env_obj, loop_cfg, keys, informed, actions, *, batch=0, progress=True, timings=None, keep_carry=False,
    time_limit=None,
):  # fmt: skip
    """Runs trials (one per key, `informed` (B,) bool) for `actions` actions.

    `time_limit` (seconds, None: none) is soft: an action is not started if the previous one's
    time would take the run past it; later chunks then run only as many actions as completed, and
    every chunk is cut to the fewest actions done, so all trials stay paired and equally long
    (`timings["actions_done"]`).

    Returns:
      dict of numpy arrays: errors (B, actions + 1), unstable (B,), stopped, pushed, feasible
      (B, actions), moved and moved_truth (B, actions, K), evaluated and objects (ground-truth
      object of each segment, 0 = table) (B, K), and `frames` of
      trial 0 (segment centres, truth, actions); with `keep_carry`, `carry`: the first chunk's
      final loop state (padded, on the devices).
    """
    init, act, error = loop.make_loop(env_obj, loop_cfg)
    sharding, n_dev = device_sharding()
    total = keys.shape[0]
    size = chunk_size(total, batch, n_dev)
    init_b = jax.jit(jax.vmap(init), out_shardings=sharding)
    act_b = jax.jit(jax.vmap(act), out_shardings=sharding)
    err_b = jax.jit(jax.vmap(error))
    timings = {} if timings is None else timings
    timings.setdefault("init_s", [])
    timings.setdefault("action_s", [])
    timings["chunk_scenes"] = size
    timings["devices"] = n_dev
    chunks = []
    frames = []
    deadline = None if time_limit is None else time.perf_counter() + time_limit
    bar = tqdm(
        total=actions * math.ceil(total / size), desc="physics study (actions)", unit="action",
        disable=not progress,
    )  # fmt: skip
    for lo in range(0, total, size):
        n = min(size, total - lo)
        k = jax.device_put(pad_batch(keys[lo : lo + n], size), sharding)
        inf = jax.device_put(pad_batch(informed[lo : lo + n], size), sharding)
        t0 = time.perf_counter()
        carry = jax.block_until_ready(init_b(k))
        timings["init_s"].append(time.perf_counter() - t0)
        errors = [np.asarray(err_b(carry))]
        if lo == 0:
            frames.append(_frame(carry, None, 0))
            first = carry
        records = []
        for _ in range(actions):
            last = timings["action_s"][-1] if timings["action_s"] else 0.0
            if deadline is not None and time.perf_counter() + last > deadline:
                actions = len(records)  # later chunks run only as many
                print(f"physics study: --time-limit reached after {actions} actions", file=sys.stderr)
                break
            t0 = time.perf_counter()
            carry, rec = act_b(carry, inf)
            rec = jax.block_until_ready(rec)
            timings["action_s"].append(time.perf_counter() - t0)
            records.append(jax.tree.map(np.asarray, rec))
            errors.append(records[-1].error)
            if lo == 0:
                frames.append(_frame(carry, records[-1], 0))
                first = carry
            bar.update(1)
        stack = functools.partial(_stack, records, n)
        chunks.append(
            {
                "errors": np.stack(errors, 1)[:n],
                "unstable": stack("unstable").any(1),
                "stopped": stack("stopped"),
                "pushed": stack("pushed"),
                "feasible": stack("feasible").sum(-1),
                "moved": stack("moved"),
                "moved_truth": stack("moved_truth"),
                "reliable": stack("reliable"),
                "displacement": stack("displacement"),
                "displacement_truth": stack("displacement_truth"),
                "evaluated": np.asarray(carry.evaluated)[:n],
                "objects": np.asarray(carry.g)[:n],
            }
        )
    bar.close()
    result, done = combine_chunks(chunks)
    timings["actions_done"] = done
    result["frames"] = frames[: done + 1]
    if keep_carry:
        result["carry"] = first
    result["segments_evaluated"] = result["evaluated"].sum(-1)
    return result


def combine_chunks(chunks):
    """Concatenates the chunks' arrays along the trial axis, cut to the fewest actions any ran.

    Returns (result, actions done)."""
    done = min(c["stopped"].shape[1] for c in chunks)
    return {name: np.concatenate([_cut(name, c[name], done) for c in chunks]) for name in chunks[0]}, done


def _cut(name, x, done):
    """A chunk's array cut to `done` actions (errors keep the value before the first action)."""
    if name in PER_TRIAL:
        return x
    return x[:, : done + 1] if name == "errors" else x[:, :done]


def _stack(records, n, name):
    """(n, actions, ...) of one Record field over the actions of a chunk, padding dropped."""
    return np.stack([getattr(r, name) for r in records], 1)[:n]


def _frame(carry, record, i):
    """What the frames of trial `i` show: segment centres, truth, and the push (numpy)."""
    seg = carry.episode.segmentation
    return {
        "centers": np.asarray(seg.centers[i]),
        "valid": np.asarray(seg.valid[i]),
        "g": np.asarray(carry.g[i]),
        "evaluated": np.asarray(carry.evaluated[i]),
        "action": None if record is None else np.asarray(record.action[i]),
        "pushed": None if record is None else int(record.pushed[i]),
        "moved": None if record is None else np.asarray(record.moved[i]),
    }
