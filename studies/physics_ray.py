"""``miil study --sim physics --ray``: the study's trial pairs in chunks, each chunk a Ray task.

A chunk is ``pairs`` consecutive trials with both policies (``2 * pairs`` scenes: the trials'
scenes informed, then the same scenes random), so a pair never straddles two tasks. Each task
builds the native engine in its worker (one physics process) and runs the chunk with
``sims.physics.batch.run_batches``, perception and the planner batched over the chunk's scenes;
the chunks' records come back to the driver, the only writer, and are laid out as the in-process
run lays them out (every informed trial, then every random one). Every scene depends only on its
own key, so the curves are those of the in-process run with the same seed
(``tests/test_physics_ray.py``).

Checkpoints: after every chunk that comes back, the finished chunks (``save(arrays, meta)``);
``resume=(arrays, meta)`` runs only the chunks still missing. A worker that dies loses only its
chunk, which Ray runs again (``studies.cluster.run_tasks``).

Test hooks (``FAULT_ENV``, comma-separated): ``exit-worker-once:PATH`` makes the first chunk to
start ``os._exit(1)`` (creating ``PATH`` first, so its retry runs); ``exit-after:N`` makes the
driver ``os._exit(1)`` after ``N`` chunks are checkpointed.
"""

from __future__ import annotations

import functools
import math
import os
import time

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from studies import cluster

__all__ = ["FAULT_ENV", "assemble", "plan_chunks", "run", "run_chunk"]

FAULT_ENV = "MIIL_PHYSICS_FAULT"


def _faults() -> dict[str, str]:
    """The test hooks set in ``FAULT_ENV`` (module docstring), name -> argument."""
    hooks = [h.split(":", 1) for h in os.environ.get(FAULT_ENV, "").split(",") if h.strip()]
    return {h[0].strip(): (h[1] if len(h) > 1 else "") for h in hooks}


def plan_chunks(trials: int, pairs: int) -> list[tuple[int, int]]:
    """The chunks' trial ranges ``[(lo, hi), ...]``: ``pairs`` trials each, the last one shorter."""
    if trials < 1 or pairs < 1:
        raise ValueError(f"trials and pairs per chunk must be >= 1, got {trials} and {pairs}")
    return [(lo, min(lo + pairs, trials)) for lo in range(0, trials, pairs)]


def default_pairs(trials: int, slots: int) -> int:
    """Trials per chunk so that every slot gets one chunk: ``ceil(trials / slots)``."""
    return max(1, math.ceil(trials / max(1, slots)))


def run_chunk(payload: dict) -> dict:
    """One chunk, in a Ray worker (or any process): the records of ``run_batches`` over the chunk's
    ``2 n`` scenes (``n`` informed, then the same ``n`` random), numpy arrays, plus its timings."""
    marker = _faults().get("exit-worker-once")
    if marker:
        try:
            os.close(os.open(marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY))  # only the first chunk exits
        except FileExistsError:
            pass
        else:
            os._exit(1)
    from sims.physics import batch

    keys = jax.random.wrap_key_data(jnp.asarray(payload["key_data"]), impl=payload["key_impl"])
    n = keys.shape[0]
    env_obj = _native_env(payload["env"], payload.get("workers", 1))
    timings = {}
    result = batch.run_batches(
        env_obj, payload["loop"], jnp.concatenate([keys, keys]), jnp.arange(2 * n) < n, payload["actions"],
        progress=False, timings=timings,
    )  # fmt: skip
    result["timings"] = {k: timings[k] for k in ("init_s", "action_s", "engine_s") if k in timings}
    return result


@functools.lru_cache(maxsize=2)
def _native_env(env_cfg, workers: int):
    """One native engine per configuration and worker process, so that the chunks a Ray worker runs
    after its first reuse its compiled loop (``sims.physics.batch`` caches it per env object)."""
    from sims.physics import native

    return native.NativeEnv(env_cfg, workers=workers)


def assemble(parts: list[dict]) -> dict:
    """The chunks' records (in chunk order) as the in-process run returns them: every array's
    leading axis the ``2 T`` scenes, the ``T`` informed trials first; ``frames`` of chunk 0."""
    names = [k for k in parts[0] if k not in ("frames", "timings")]
    out = {}
    for name in names:
        halves = [np.split(np.asarray(p[name]), 2) for p in parts]
        out[name] = np.concatenate([h[0] for h in halves] + [h[1] for h in halves])
    out["frames"] = parts[0]["frames"]
    return out


def _encode(index: int, part: dict) -> dict:
    """A finished chunk as flat checkpoint arrays (frames only of chunk 0, where they are kept)."""
    arrays = {f"part{index}.{k}": np.asarray(v) for k, v in part.items() if k not in ("frames", "timings")}
    if index == 0:
        for i, f in enumerate(part["frames"]):
            arrays.update({f"frame{i}.{k}": np.asarray(v) for k, v in f.items() if v is not None})
    return arrays


def _check(arrays: dict, meta: dict, trials: int, actions: int, segments) -> None:
    """Everything :func:`_decode` reads of a checkpoint of :func:`run`, checked first: a hand-edited
    one is a one-line ``ValueError`` naming the array (``sims.physics.batch.check_records``)."""
    from sims.physics import batch

    def bad(why):
        raise ValueError(f"the checkpoint cannot be resumed: {why}; --overwrite discards the interrupted run")

    pairs = meta.get("pairs") if isinstance(meta, dict) else None
    if isinstance(pairs, bool) or not isinstance(pairs, int) or pairs < 1:
        bad(f"progress pairs is {pairs!r}, not a count >= 1")
    chunks = plan_chunks(trials, pairs)
    done = meta.get("done")
    if not isinstance(done, list) or not all(isinstance(i, int) and 0 <= i < len(chunks) for i in done):
        bad(f"progress done is {done!r}, not chunk indices below {len(chunks)}")
    names = {**batch.CHUNK_NAMES, "segments_evaluated": ()}
    if done and meta.get("names") != sorted(names):
        bad(f"progress names is {meta.get('names')!r}, not {sorted(names)}")
    timings = meta.get("timings")
    if not isinstance(timings, dict) or any(not isinstance(timings.get(str(i)), dict) for i in done):
        bad("progress timings do not cover every finished chunk")
    for i in done:
        lo, hi = chunks[i]
        batch.check_records(arrays, f"part{i}.", names, 2 * (hi - lo), actions, segments)
    if 0 in done:
        batch.check_frames(arrays, meta, actions, segments)


def _decode(arrays: dict, meta: dict, trials: int | None = None, actions: int | None = None,
            segments: int | None = None) -> dict[int, dict]:  # fmt: skip
    """The finished chunks of a checkpoint of :func:`run` (checked first when ``trials`` and
    ``actions`` are given)."""
    if trials is not None and actions is not None:
        _check(arrays, meta, trials, actions, segments)
    parts = {}
    for index in meta["done"]:
        parts[index] = {k: arrays[f"part{index}.{k}"] for k in meta["names"]}
        parts[index]["timings"] = meta["timings"][str(index)]
        if index == 0:
            frames = []
            for i in range(meta["frames"]):
                f = {k: arrays.get(f"frame{i}.{k}") for k in meta["frame_keys"]}
                frames.append({k: v.item() if v is not None and v.ndim == 0 else v for k, v in f.items()})
            parts[index]["frames"] = frames
    return parts


def run(env_cfg, loop_cfg, keys, actions: int, *, address: str, pairs: int = 0, save=None, resume=None,
        progress: bool = True):  # fmt: skip
    """The study's ``T`` trial pairs (``keys`` (T,): one scene each) over Ray, in chunks of
    ``pairs`` trials (0: one chunk per task slot of the cluster; a resumed run keeps the
    checkpoint's). Returns ``(result, timings)`` as ``run_batches`` (with ``informed`` the first
    ``T`` scenes) would for the ``2 T`` scenes, and the run's timings (``ray``: chunks, slots,
    pairs per chunk, wall seconds of the chunks' run)."""
    trials = keys.shape[0]
    parts: dict[int, dict] = {}
    if resume is not None:  # checked before any cluster starts
        arrays, meta = resume
        segments = getattr(getattr(loop_cfg, "episode", None), "segments", None)
        parts = _decode(arrays, meta, trials, actions, segments)
        pairs = meta["pairs"]
    started = cluster.start(address)
    try:
        slots, _ = cluster.slots()
        pairs = pairs or default_pairs(trials, slots)
        chunks = plan_chunks(trials, pairs)
        key_data = np.asarray(jax.random.key_data(keys))
        impl = str(jax.random.key_impl(keys))
        todo = [i for i in range(len(chunks)) if i not in parts]
        payloads = [
            {"env": env_cfg, "loop": loop_cfg, "actions": actions, "key_data": key_data[lo:hi],
             "key_impl": impl, "workers": 1}
            for lo, hi in (chunks[i] for i in todo)
        ]  # fmt: skip
        exit_after = _faults().get("exit-after")
        exit_after = int(exit_after) if exit_after else None
        bar = tqdm(total=len(chunks), initial=len(parts), desc="physics study (chunks)", unit="chunk",
                   disable=not progress)  # fmt: skip
        t0 = time.perf_counter()

        def on_done(j, part):
            parts[todo[j]] = part
            bar.update(1)
            if save is not None:
                save(*_checkpoint(parts, pairs))
            if exit_after is not None and len(parts) >= exit_after:
                os._exit(1)

        cluster.run_tasks(run_chunk, payloads, on_done)
        bar.close()
        wall = time.perf_counter() - t0
    finally:
        cluster.stop(started)
    ordered = [parts[i] for i in range(len(chunks))]
    result = assemble(ordered)
    result["segments_evaluated"] = result["evaluated"].sum(-1)
    timings = {
        "init_s": [s for p in ordered for s in p["timings"]["init_s"]],
        "action_s": [s for p in ordered for s in p["timings"]["action_s"]],
        "chunk_scenes": 2 * pairs,
        "devices": 1,
        "actions_done": actions,
        "ray": {"chunks": len(chunks), "pairs_per_chunk": pairs, "slots": slots, "run_s": wall,
                "resumed_chunks": len(chunks) - len(todo)},
    }  # fmt: skip
    return result, timings


def _checkpoint(parts: dict[int, dict], pairs: int) -> tuple[dict, dict]:
    arrays = {}
    for index, part in parts.items():
        arrays.update(_encode(index, part))
    first = parts.get(0)
    frames = first["frames"] if first is not None else []
    meta = {
        "ray": True, "pairs": pairs, "done": sorted(parts),
        "names": sorted(k for k in next(iter(parts.values())) if k not in ("frames", "timings")),
        "timings": {str(i): {k: v for k, v in p["timings"].items()} for i, p in parts.items()},
        "frames": len(frames), "frame_keys": sorted(frames[0]) if frames else [],
    }  # fmt: skip
    return arrays, meta
