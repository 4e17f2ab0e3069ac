"""Many trials of the physics loop at once: vmapped, sharded over all local devices, in chunks.

`run_batches(env, cfg, keys, informed, actions)` runs one trial per key (the policy of each is the
traced flag `informed`) and returns every record as numpy arrays. The batch is split into chunks
of `batch` scenes (bounding device memory), each padded to a multiple of the device count and
sharded along its batch axis (`jax.sharding.NamedSharding` over a 1-D mesh), so the same code uses
one GPU or several; every chunk reuses the same compiled step (and so does a later call with the
same `env` object and loop config: the jitted functions are cached).

Checkpoints: `run_batches(..., save=f, checkpoint_every=n)` calls `f(arrays, meta)` after every
`n` actions of a chunk and at the end of every chunk, with the run's progress as flat numpy arrays
(the finished chunks' records, the current chunk's records, and the leaves of its loop state,
flattened generically, PRNG keys as their key data) and a JSON-able `meta` (where the run stands,
the loop state's tree structure as a string, the timings). `run_batches(..., resume=(arrays, meta))`
continues from such a checkpoint and returns what the uninterrupted run would have returned; a
checkpoint whose structure differs from this code's loop state is refused (`ValueError`), and so is
one edited by hand before anything runs: an array missing, of another shape (``CHUNK_NAMES``: trials,
actions, the loop config's K segments) or not numbers, progress counts that do not add up, NaN errors
of a trial not flagged unstable (each a one-line ``ValueError`` naming the array).
"""

from __future__ import annotations

import functools
import math
import re
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec
from tqdm import tqdm

from sims.physics import loop

__all__ = [
    "CHUNK_NAMES",
    "PER_TRIAL",
    "check_frames",
    "check_records",
    "chunk_size",
    "combine_chunks",
    "device_sharding",
    "pad_batch",
    "run_batches",
]

PER_TRIAL = ("unstable", "evaluated", "objects")  # (n, ...) per trial, not per action
# What a finished chunk holds (run_batches), and each array's axes after (n,): "A" the actions
# (errors: A + 1), "K" the segments.
CHUNK_NAMES = {
    "errors": ("A+1",), "unstable": (), "stopped": ("A",), "pushed": ("A",), "feasible": ("A",),
    "moved": ("A", "K"), "moved_truth": ("A", "K"), "reliable": ("A", "K"), "displacement": ("A", "K"),
    "displacement_truth": ("A", "K"), "evaluated": ("K",), "objects": ("K",),
}  # fmt: skip
_FRAME_AXES = {"centers": ("K", 3), "valid": ("K",), "g": ("K",), "evaluated": ("K",), "action": (6,),
               "pushed": (), "moved": ("K",)}  # fmt: skip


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
        raise ValueError(f"batch (scenes per chunk; 0: the whole batch) must be >= 0, got {requested}")
    size = batch if requested == 0 else min(requested, batch)
    return math.ceil(size / devices) * devices


def _compiled(env_obj, loop_cfg):
    """The jitted, vmapped, sharded `init`, `act` and `error` of a loop, once per (env, config)
    (every time for a config that cannot be hashed)."""
    try:
        hash((env_obj, loop_cfg))
    except TypeError:
        return _jitted(env_obj, loop_cfg)
    return _jitted_cached(env_obj, loop_cfg)


def _jitted(env_obj, loop_cfg):
    sharding, n_dev = device_sharding()
    if getattr(env_obj, "engine", "mjx") == "mujoco":  # the native engine: host physics between stages
        from sims.physics import native

        steps = native.NativeLoop(env_obj, loop_cfg)
        one = jax.sharding.SingleDeviceSharding(jax.devices()[0])
        return one, 1, steps.init, steps.act, steps.error
    init, act, error = loop.make_loop(env_obj, loop_cfg)

    def act_strong(carry, informed):
        carry, record = act(carry, informed)
        return _strong(carry), record

    init_b = jax.jit(jax.vmap(lambda key: _strong(init(key))), out_shardings=sharding)
    act_b = jax.jit(jax.vmap(act_strong), out_shardings=sharding)
    return sharding, n_dev, init_b, act_b, jax.jit(jax.vmap(error))


def _strong(tree):
    """`tree` with no weakly typed leaf (same dtypes): a loop state restored from a checkpoint has
    none, and a weak type in the state would make `act` compile again for it."""
    return jax.tree.map(lambda x: jax.lax.convert_element_type(x, jnp.result_type(x)), tree)


_jitted_cached = functools.lru_cache(maxsize=4)(_jitted)


def run_batches(
    env_obj, loop_cfg, keys, informed, actions, *, batch=0, progress=True, timings=None, keep_carry=False,
    time_limit=None, save=None, checkpoint_every=0, resume=None,
):  # fmt: skip
    """Runs trials (one per key, `informed` (B,) bool) for `actions` actions.

    `time_limit` (seconds, None: none) is soft: an action is not started if the previous one's
    time would take the run past it; later chunks then run only as many actions as completed, and
    every chunk is cut to the fewest actions done, so all trials stay paired and equally long
    (`timings["actions_done"]`). After a `resume` the limit counts from the resumed call.

    `save(arrays, meta)` (None: no checkpoints) is called after every `checkpoint_every` actions
    of a chunk (0: only at chunk ends) and at the end of every chunk; `resume=(arrays, meta)`, as
    saved, continues the run (module docstring). `keep_carry` cannot be combined with `resume`.

    Returns:
      dict of numpy arrays: errors (B, actions + 1), unstable (B,), stopped, pushed, feasible
      (B, actions), moved and moved_truth (B, actions, K), evaluated and objects (ground-truth
      object of each segment, 0 = table) (B, K), and `frames` of
      trial 0 (segment centres, truth, actions); with `keep_carry`, `carry`: the first chunk's
      final loop state (padded, on the devices).
    """
    sharding, n_dev, init_b, act_b, err_b = _compiled(env_obj, loop_cfg)
    total = keys.shape[0]
    size = chunk_size(total, batch, n_dev)
    timings = {} if timings is None else timings
    timings.setdefault("init_s", [])
    timings.setdefault("action_s", [])
    timings.update(chunk_scenes=size, devices=n_dev)
    chunks, frames = [], []
    start, restored = 0, None
    if resume is not None:
        if keep_carry:
            raise ValueError("keep_carry cannot be combined with resume")
        segments = getattr(getattr(loop_cfg, "episode", None), "segments", None)
        start, actions, chunks, frames, restored = _restore(
            resume=resume, size=size, total=total, sharding=sharding, init_b=init_b, keys=keys,
            actions=actions, segments=segments,
        )  # fmt: skip
        for name in ("init_s", "action_s"):
            timings[name][:0] = resume[1]["timings"][name]
    deadline = None if time_limit is None else time.perf_counter() + time_limit
    bar = tqdm(
        total=actions * math.ceil(total / size), desc="physics study (actions)", unit="action",
        disable=not progress, initial=actions * len(chunks) + (len(restored[2]) if restored else 0),
    )  # fmt: skip

    def checkpoint(lo, carry=None, errors=None, records=None):
        if save is not None:
            save(*_progress(
                chunks=chunks, frames=frames, lo=lo, actions=actions, size=size, total=total,
                timings=timings, carry=carry, errors=errors, records=records,
            ))  # fmt: skip

    for lo in range(start, total, size):
        n = min(size, total - lo)
        inf = jax.device_put(pad_batch(informed[lo : lo + n], size), sharding)
        if restored is not None:  # the chunk the checkpoint was taken in
            carry, errors, records = restored
            restored = None
        else:
            carry, errors, records = _start_chunk(init_b, err_b, keys[lo : lo + n], size, sharding, timings)
            if lo == 0:
                frames.append(_frame(carry, None, 0))
        if lo == 0:
            first = carry
        while len(records) < actions:
            if _out_of_time(deadline, time_limit, timings, records):
                actions = len(records)  # later chunks run only as many
                print(f"physics study: time_limit reached after {actions} actions", file=sys.stderr)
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
            if checkpoint_every and len(records) % checkpoint_every == 0 and len(records) < actions:
                checkpoint(lo, carry, errors, records)
        chunks.append(_chunk(records, errors, carry, n))
        checkpoint(lo + size)
    bar.close()
    engine = getattr(act_b, "__self__", None)  # the native engine says where its time went
    if hasattr(engine, "seconds"):
        timings["engine_s"] = dict(engine.seconds)
    result, done = combine_chunks(chunks)
    timings["actions_done"] = done
    result["frames"] = frames[: done + 1]
    if keep_carry:
        result["carry"] = first
    result["segments_evaluated"] = result["evaluated"].sum(-1)
    return result


def _start_chunk(init_b, err_b, keys, size, sharding, timings):
    """A chunk's first loop state (its `keys` padded to `size`), its errors before any action and
    no records yet; the time it took in `timings["init_s"]`."""
    t0 = time.perf_counter()
    carry = jax.block_until_ready(init_b(jax.device_put(pad_batch(keys, size), sharding)))
    timings["init_s"].append(time.perf_counter() - t0)
    return carry, [np.asarray(err_b(carry))], []


def _out_of_time(deadline, time_limit, timings, records) -> bool:
    """Whether the next action would take the run past `deadline` (None: never): it takes about as
    long as the last one that did not compile (the run's first action compiles the step: on the
    H200 98 s against 1.4 s for the others). Raises `ValueError` when no action ran yet."""
    last = timings["action_s"][-1] if len(timings["action_s"]) > 1 else 0.0
    if deadline is None or time.perf_counter() + last <= deadline:
        return False
    if not records:  # nothing to keep: no trial ran an action
        raise ValueError(
            f"time_limit (--time-limit) of {time_limit:g} s passed before the first action "
            f"began (starting the scenes took {sum(timings['init_s']):.1f} s, compiling "
            "included): allow more time"
        )
    return True


def _chunk(records, errors, carry, n) -> dict:
    """The arrays of one chunk's first `n` trials (`run_batches`' result, before `combine_chunks`)."""
    stack = functools.partial(_stack, records, n)
    return {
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


def _progress(chunks, frames, lo, actions, size, total, timings, carry, errors, records):
    """A checkpoint of `run_batches`: (arrays, meta) (module docstring). `lo`: the first scene of
    the chunk under way (with `carry`, `errors` and `records` of its actions so far) or, without
    `carry`, of the next chunk."""
    arrays = {f"chunk{i}.{name}": x for i, c in enumerate(chunks) for name, x in c.items()}
    frame_keys = sorted(frames[0]) if frames else []
    for i, f in enumerate(frames):
        arrays.update({f"frame{i}.{k}": np.asarray(v) for k, v in f.items() if v is not None})
    meta = {
        "next_scene": lo, "actions": actions, "chunk_scenes": size, "scenes": total, "chunks": len(chunks),
        "chunk_names": sorted(chunks[0]) if chunks else [], "frames": len(frames), "frame_keys": frame_keys,
        "timings": {"init_s": list(timings["init_s"]), "action_s": list(timings["action_s"])},
        "carry": None,
    }  # fmt: skip
    if carry is not None:
        leaves, treedef = jax.tree.flatten(carry)
        key_leaves = {}
        for j, leaf in enumerate(leaves):
            if jax.dtypes.issubdtype(leaf.dtype, jax.dtypes.prng_key):
                key_leaves[str(j)] = str(jax.random.key_impl(leaf))
                leaf = jax.random.key_data(leaf)
            arrays[f"carry.{j}"] = np.asarray(leaf)
        arrays["errors"] = np.stack(errors, 1)
        fields = list(type(records[0])._fields) if records else []
        arrays.update({f"record.{f}": np.stack([getattr(r, f) for r in records], 1) for f in fields})
        meta["carry"] = {
            "treedef": _structure(treedef), "leaves": len(leaves), "keys": key_leaves, "done": len(records),
            "record_fields": fields,
        }  # fmt: skip
    return arrays, meta


def _structure(treedef) -> str:
    """The tree structure as a string, without the object addresses that some nodes' static data
    shows (MJX's hashed numpy arrays), so that it is the same in every process."""
    return re.sub(r" at 0x[0-9a-fA-F]+", "", str(treedef))


def _bad(why: str):
    raise ValueError(f"the checkpoint cannot be resumed: {why}; --overwrite discards the interrupted run")


def _count(meta: dict, key: str, low: int = 0, high: int | None = None) -> int:
    v = meta.get(key)
    if isinstance(v, bool) or not isinstance(v, int) or v < low or (high is not None and v > high):
        _bad(f"progress {key} is {v!r}, not a count in {low}..{'' if high is None else high}")
    return v


def check_records(arrays: dict, prefix: str, names: dict, n: int, actions: int, segments: int | None) -> None:
    """The arrays ``prefix + name`` of one chunk (``names``: name -> axes after the ``n`` trials, as
    `CHUNK_NAMES`) are there, numeric, of those shapes (``actions`` A, ``segments`` K when known),
    and the errors of every trial not flagged unstable are finite.

    Raises:
      ValueError: one line naming the array (a checkpoint edited by hand, or of another version).
    """
    sizes = {"A": actions, "A+1": actions + 1, "K": segments}
    for name, axes in names.items():
        key = prefix + name
        if key not in arrays:
            _bad(f"the array {key} is missing")
        x = arrays[key]
        if not (np.issubdtype(x.dtype, np.number) or x.dtype == np.bool_):
            _bad(f"{key} has dtype {x.dtype}, not numbers")
        want = [n] + [sizes[a] if isinstance(a, str) else a for a in axes]
        if x.ndim != len(want) or any(w is not None and d != w for d, w in zip(x.shape, want, strict=True)):
            shown = tuple("K" if w is None else w for w in want)
            _bad(f"{key} has shape {x.shape}, not {shown}")
        if "K" in axes and segments is None:
            sizes["K"] = segments = x.shape[1 + axes.index("K")]  # the same K everywhere after
    if "pushed" in names:
        _check_pushed(prefix + "pushed", arrays[prefix + "pushed"], segments)
    errors = np.asarray(arrays.get(prefix + "errors"), float) if "errors" in names else None
    stable = ~np.asarray(arrays[prefix + "unstable"], bool) if "unstable" in names else np.ones(n, bool)
    kept = errors[stable] if errors is not None else np.zeros(0)
    if not np.all(np.isfinite(kept)):
        _bad(f"{prefix}errors holds NaN or infinite errors of trials not flagged unstable (only an unstable "
             "trial's error may be undefined)")  # fmt: skip


def _check_pushed(key: str, x: np.ndarray, segments: int | None) -> None:
    """The pushed segments index the records (``moved[..., pushed]``): whole numbers in 0..K-1."""
    if not np.issubdtype(x.dtype, np.integer):
        _bad(f"{key} has dtype {x.dtype}, not integers (segment indices)")
    if x.size and (x.min() < 0 or (segments is not None and x.max() >= segments)):
        k = "K" if segments is None else segments
        _bad(f"{key} holds {x.min()}..{x.max()}, not segment indices in 0..{k}-1")


def check_frames(arrays: dict, meta: dict, actions: int, segments: int | None) -> None:
    """The frames of trial 0 in a checkpoint: at most ``actions`` + 1, each array of its shape."""
    count = _count(meta, "frames", 0, actions + 1)
    keys = meta.get("frame_keys")
    if not isinstance(keys, list) or (count and sorted(keys) != sorted(_FRAME_AXES)):
        _bad(f"progress frame_keys is {keys!r}, not {sorted(_FRAME_AXES)}")
    for i in range(count):
        for k in keys:
            x = arrays.get(f"frame{i}.{k}")
            if x is None:
                if i == 0 and k in ("action", "pushed", "moved"):  # the first look has no push
                    continue
                _bad(f"the array frame{i}.{k} is missing")
            want = tuple(segments if a == "K" else a for a in _FRAME_AXES[k])
            if x.ndim != len(want) or any(a != "K" and d != w for d, w, a in
                                          zip(x.shape, want, _FRAME_AXES[k], strict=True)):  # fmt: skip
                _bad(f"frame{i}.{k} has shape {x.shape}, not {want}")
            if segments is not None and "K" in _FRAME_AXES[k] and x.shape[0] != segments:
                _bad(f"frame{i}.{k} has shape {x.shape}, not {want}")


def _check_resume(arrays: dict, meta: dict, size: int, total: int, actions: int, segments) -> None:
    """Everything `_restore` reads of a checkpoint, before it reads it (module docstring)."""
    if not isinstance(arrays, dict) or not isinstance(meta, dict):
        _bad("not the arrays and progress run_batches saves")
    if meta.get("chunk_scenes") != size or meta.get("scenes") != total:
        raise ValueError(
            f"the checkpoint has {meta.get('scenes')} scenes in chunks of {meta.get('chunk_scenes')}, "
            f"not {total} in chunks of {size}"
        )
    done_actions = _count(meta, "actions", 1, actions)
    lo = _count(meta, "next_scene", 0, total + size)
    chunks = _count(meta, "chunks", 0, math.ceil(total / size))
    if meta.get("chunks") and meta.get("chunk_names") != sorted(CHUNK_NAMES):
        _bad(f"progress chunk_names is {meta.get('chunk_names')!r}, not {sorted(CHUNK_NAMES)}")
    if lo != chunks * size:
        _bad(f"progress says {chunks} chunks done but the next scene is {lo}")
    most = done_actions  # chunk 0 (the frames' trial) may have run more before a time limit cut the rest
    for i in range(chunks):
        n = min(size, total - i * size)
        a = arrays.get(f"chunk{i}.stopped")
        a = a.shape[1] if isinstance(a, np.ndarray) and a.ndim == 2 else done_actions
        if a < done_actions:
            _bad(f"chunk{i} ran {a} actions, fewer than the {done_actions} of the progress")
        check_records(arrays, f"chunk{i}.", CHUNK_NAMES, n, a, segments)
        segments = segments or arrays[f"chunk{i}.evaluated"].shape[1]
        most = max(most, a) if i == 0 else most
    check_frames(arrays, meta, most, segments)
    c = meta.get("carry")
    if c is None:
        return
    if not isinstance(c, dict) or not isinstance(c.get("keys"), dict) or not isinstance(
        c.get("record_fields"), list
    ):
        _bad("progress carry is not what run_batches saves")
    done = _count(c, "done", 0, done_actions)
    _count(c, "leaves", 0)
    if "errors" not in arrays or arrays["errors"].shape != (size, done + 1):
        _bad(f"the array errors (the chunk under way) is missing or not ({size}, {done + 1})")
    for f in c["record_fields"]:
        x = arrays.get(f"record.{f}")
        if x is None or x.ndim < 2 or x.shape[:2] != (size, done):
            _bad(f"the array record.{f} is missing or not ({size}, {done}, ...)")
        if f == "pushed":
            _check_pushed("record.pushed", x, segments)
    for j in range(c["leaves"]):
        if f"carry.{j}" not in arrays:
            _bad(f"the array carry.{j} (the loop state) is missing")


def _restore(resume, size, total, sharding, init_b, keys, actions=None, segments=None):
    """(first scene to run, actions, chunks, frames, (carry, errors, records) or None) of a checkpoint,
    every array of it checked first (`_check_resume`: a ``ValueError`` naming the first bad one)."""
    arrays, meta = resume
    _check_resume(arrays, meta, size, total, meta.get("actions") if actions is None else actions, segments)
    chunks = [{n: arrays[f"chunk{i}.{n}"] for n in meta["chunk_names"]} for i in range(meta["chunks"])]
    frames = []
    for i in range(meta["frames"]):
        f = {k: arrays.get(f"frame{i}.{k}") for k in meta["frame_keys"]}
        frames.append({k: v.item() if v is not None and v.ndim == 0 else v for k, v in f.items()})
    c = meta["carry"]
    if c is None:
        return meta["next_scene"], meta["actions"], chunks, frames, None
    lo = meta["next_scene"]
    k = pad_batch(keys[lo : lo + min(size, total - lo)], size)
    # The structure (and shapes) this code's loop state has; the native engine's physics state is
    # a NumPy leaf (float64) that stays on the host.
    steps = getattr(init_b, "__self__", None)
    template = steps.template(k) if hasattr(steps, "template") else jax.eval_shape(init_b, k)
    like, treedef = jax.tree.flatten(template)
    if _structure(treedef) != c["treedef"] or len(like) != c["leaves"]:
        raise ValueError("the checkpoint's loop state is structured unlike this code's (another version?)")
    leaves = []
    for j, t in enumerate(like):
        x = arrays[f"carry.{j}"]
        if str(j) in c["keys"]:
            x = jax.random.wrap_key_data(x, impl=c["keys"][str(j)])
        if x.shape != t.shape or x.dtype != t.dtype:
            raise ValueError(f"checkpoint's loop state leaf {j}: {x.dtype}{x.shape}, not {t.dtype}{t.shape}")
        leaves.append(np.asarray(x) if isinstance(t, np.ndarray) else jax.device_put(x, sharding))
    carry = jax.tree.unflatten(treedef, leaves)
    done = c["done"]
    if c["record_fields"] and c["record_fields"] != list(loop.Record._fields):
        raise ValueError("the checkpoint's records have other fields than this code's (another version?)")
    errors = [arrays["errors"][:, t] for t in range(done + 1)]
    fields = c["record_fields"]
    records = [loop.Record(**{f: arrays[f"record.{f}"][:, t] for f in fields}) for t in range(done)]
    return lo, meta["actions"], chunks, frames, (carry, errors, records)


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
