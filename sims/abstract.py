"""The paper's abstract simulation (section IV-B) and its paired, batched study.

A scene is ``segments`` segments over ``objects`` objects (every object at least one
segment; the rest assigned uniformly, so sizes vary). Pushing a segment moves every
segment of its object, and each element of the observation is flipped with probability
``flip``. Trials are paired: informed and random policies see the same scene and the same
flip noise at every action index. A batch of trials is one ``vmap``; the study loops
over actions in Python (one compiled step) so it can show progress.

``run_cells`` runs several studies ("cells", ``miil sweep``) in one batch: every cell's trials
side by side on the batch axis, on one device (``shard=True`` splits the batch over the local
devices, which can change the last bit of some errors). The settings that the
step reads as traced values (``CellValues``: flip, warm-up, EM iterations; the scenes, stuck
segments, seeds and EM's first start are inputs anyway) may differ between the cells of a
batch; the rest (``batch_key``: trials, segments, actions, the rest of the learning configuration,
success weighting) must be equal. The prior stays a constant of the compiled step:
as a traced value its pseudo-counts give other bits than the constant (XLA folds constants), so
cells of different priors or strengths compile apart. A cell's numbers are those of ``run_study`` on its
own: each trial's arithmetic is the same whatever else shares the batch (tests/test_sweep.py).
"""

from __future__ import annotations

import functools
import time
from collections.abc import Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from miil_jax import model, planner
from miil_jax.learning import Learning

__all__ = [
    "ACTION_ARRAYS",
    "CellValues",
    "StudyConfig",
    "batch_key",
    "config_dict",
    "config_from_dict",
    "run_cells",
    "run_study",
    "sample_scene",
    "sample_stuck",
    "simulate_push",
    "validate_config",
]


class StudyConfig(NamedTuple):
    """One abstract study (section IV-B): paired trials of ``actions`` pushes of both policies on
    scenes of ``segments`` segments over ``objects`` objects, every observed bit flipped with
    probability ``flip``, from ``seed``; then the planner's options (``warmup`` random actions),
    pushes that fail (``stuck``, ``stuck_by``, ``success_weighted``) and how EM learns
    (``learning``, every study's one learning configuration). Checked by ``validate_config``; the
    defaults are those of ``miil study``.
    """

    trials: int = 100
    actions: int = 30
    objects: int = 8
    segments: int = 60
    flip: float = 0.1
    seed: int = 0
    warmup: int = 0
    stuck: float = 0.0  # fraction of segments a push cannot move (a failed push moves nothing)
    stuck_by: str = "segment"  # "object": whole objects are stuck (each with probability stuck)
    success_weighted: bool = False  # informed: weight the gain by the push's estimated success
    learning: Learning = Learning()  # how EM re-estimates the model after every push


def config_dict(cfg: StudyConfig) -> dict:
    """``cfg`` as a JSON-ready dict (``learning`` a nested dict, ``Learning.as_dict``)."""
    return {**cfg._asdict(), "learning": cfg.learning.as_dict()}


def config_from_dict(d: dict) -> StudyConfig:
    """The ``StudyConfig`` of ``config_dict``'s dict."""
    return StudyConfig(**{**d, "learning": Learning.from_dict(d.get("learning", {}))})


def sample_scene(key: jax.Array, objects: int, segments: int) -> jax.Array:
    """``(segments,)`` int32 object label of every segment; each object gets at least one."""
    k_perm, k_rest = jax.random.split(key)
    first = jnp.arange(segments) < objects
    assign = jnp.where(first, jnp.arange(segments), jax.random.randint(k_rest, (segments,), 0, objects))
    order = jax.random.permutation(k_perm, segments)
    return jnp.zeros(segments, jnp.int32).at[order].set(assign.astype(jnp.int32))


def simulate_push(
    key: jax.Array, labels: jax.Array, pushed: jax.Array, flip: float, stuck: jax.Array | None = None
) -> jax.Array:
    """``(K,)`` bool observed movement: the pushed object's segments, each bit flipped w.p. ``flip``.

    ``stuck`` ``(K,)`` bool marks segments whose push fails (nothing moves; the bits are still
    flipped), a model of the physical failures (force stop, a rod that slides off) that the
    expected gain, which assumes the pushed segment moves, does not know about."""
    truth = labels == labels[pushed]
    if stuck is not None:
        truth = truth & ~stuck[pushed]
    return truth ^ jax.random.bernoulli(key, flip, labels.shape)


def sample_stuck(
    key: jax.Array, segments: int, fraction: float, labels: jax.Array | None = None
) -> jax.Array:
    """``(segments,)`` bool: each segment is stuck (its pushes fail) with probability ``fraction``.

    With ``labels`` (``(segments,)`` object of each segment) whole objects are stuck instead, each
    with probability ``fraction``: in the physics study a push's failure belongs mostly to the
    object (jammed against a neighbour, heavy), not to the segment (docs/physics.md).
    """
    stuck = jax.random.bernoulli(key, fraction, (segments,))
    return stuck if labels is None else stuck[labels]  # object o stuck with the o-th draw


def validate_config(cfg: StudyConfig) -> None:
    """Raises ``ValueError`` for a configuration the study cannot run."""
    for name in ("trials", "actions", "objects", "segments"):
        value, least = getattr(cfg, name), 0 if name == "actions" else 1
        if int(value) != value or value < least:
            kind = "a non-negative" if least == 0 else "a positive"
            raise ValueError(f"{name} must be {kind} integer; got {value!r}")
    if cfg.segments < 2:
        raise ValueError(f"segments must be >= 2; got {cfg.segments}")
    if cfg.objects > cfg.segments:
        raise ValueError(f"objects ({cfg.objects}) cannot exceed segments ({cfg.segments})")
    if not 0 <= cfg.flip <= 0.5:
        raise ValueError(f"flip must lie in [0, 0.5] (above 0.5 the labels invert); got {cfg.flip}")
    if not 0 <= cfg.stuck < 1:
        raise ValueError(f"stuck must lie in [0, 1); got {cfg.stuck}")
    if cfg.stuck_by not in ("segment", "object"):
        raise ValueError(f"stuck_by must be 'segment' or 'object'; got {cfg.stuck_by!r}")
    if int(cfg.warmup) != cfg.warmup or cfg.warmup < 0:
        raise ValueError(f"warmup must be a non-negative integer; got {cfg.warmup!r}")
    learning = Learning.validated(cfg.learning)
    if learning.iterations < 1:
        raise ValueError(f"learning.iterations must be >= 1 in a study; got {learning.iterations}")


class _Action(NamedTuple):
    """What one action of one policy gives back, per trial (``_batched_step``)."""

    pushed: jax.Array  # () int32 segment pushed
    error: jax.Array  # () average error per edge after the refit
    em_steps: jax.Array  # () int32 EM steps of the refit
    converged: jax.Array  # () bool, the refit met its tolerance (else it stopped at the cap)
    params: jax.Array  # (5,) the estimate: theta[0, 0], theta[0, 1], theta[1, 0], theta[1, 1], pi


# The per-trial arrays run_cells returns per policy beside the error curves, from _Action's fields:
# "<name>_<policy>" of shape (trials, actions[, 5]).
ACTION_ARRAYS = ("pushed", "em_steps", "converged", "params")


class CellValues(NamedTuple):
    """Per-trial settings that the step reads as traced values (``(B,)`` leading axis): cells
    that differ only in these, the scenes, the seeds and the starting parameters share a batch."""

    flip: jax.Array  # float32
    warmup: jax.Array  # int32
    em_iters: jax.Array  # int32


def _compiled_learning(learning: Learning) -> Learning:
    """The part of ``learning`` that is a constant of the compiled step: EM's first start and its
    iterations are the step's inputs (the state's ``em_start``, ``CellValues.em_iters``)."""
    d = Learning()
    return Learning.validated(learning)._replace(
        init_theta=d.init_theta, init_pi=d.init_pi, iterations=d.iterations
    )


def batch_key(cfg: StudyConfig) -> tuple:
    """What must be equal for cells to run in one batch: the shapes (trials, segments, actions)
    and the settings that change the step's program (the learning configuration but its first
    start and iterations, success weighting). The number of objects changes no shape: it only
    shapes the scenes, sampled per cell."""
    return (cfg.trials, cfg.segments, cfg.actions, _compiled_learning(cfg.learning), cfg.success_weighted)


@functools.cache
def _batched_step(learning: Learning, success_weighted: bool):
    """The step of a batch (``learning`` as ``_compiled_learning`` gives it)."""

    def one_policy(values, state, labels, stuck, key, policy):
        key_select, key_noise = jax.random.split(key)
        v = planner.select_traced(
            state=state,
            key=key_select,
            feasible=None,
            policy=policy,
            warmup=values.warmup,
            success_weighted=success_weighted,
        )
        moved = simulate_push(key=key_noise, labels=labels, pushed=v, flip=values.flip, stuck=stuck)
        state = planner.update_traced(
            state=state, pushed=v, moved=moved, learning=learning, num_iters=values.em_iters
        )
        return state, v

    def step(values, states, labels, stuck, key):
        """One action of both policies for one trial, with the same keys (paired): the new states,
        and per policy the pushed segment, the error, the refit's EM steps and whether it met its
        tolerance, and the estimate ``(5,)`` (theta row-major, pi)."""
        new, out = {}, {}
        g = model.same_object(labels)
        for policy in planner.POLICIES:
            new[policy], pushed = one_policy(
                values=values, state=states[policy], labels=labels, stuck=stuck, key=key, policy=policy
            )
            p = new[policy].params
            out[policy] = _Action(
                pushed=pushed,
                error=model.average_edge_error(planner.posterior(new[policy]), g),
                em_steps=new[policy].fit.em_steps,
                converged=new[policy].fit.converged,
                params=jnp.concatenate([p.theta.reshape(4), p.pi.reshape(1)]),
            )
        return new, out

    return jax.jit(jax.vmap(step))


@functools.partial(jax.jit, static_argnames=("trials", "size"))
def _action_keys(key_actions, t, trials, size):
    """``(size, 2)``: each cell's ``split(fold_in(key_actions, t), trials)``, cells one after
    another, rows repeated cyclically up to ``size`` (padding for the devices)."""
    keys = jax.vmap(lambda k: jax.random.split(jax.random.fold_in(k, t), trials))(key_actions)
    keys = keys.reshape(-1, keys.shape[-1])
    return keys[jnp.arange(size) % keys.shape[0]]


def _initial_error(state, labels):
    return model.average_edge_error(planner.posterior(state), model.same_object(labels))


class _CellInputs(NamedTuple):
    """What a cell brings to a batch (NumPy, ``(trials, K)`` rows but ``key_actions`` and ``state``)."""

    labels: np.ndarray  # (trials, K) int32 object of every segment
    stuck: np.ndarray  # (trials, K) bool segments whose pushes fail
    key_actions: np.ndarray  # the key of the cell's actions (folded with the action's index)
    state: planner.PlannerState  # the starting state, one for every trial
    initial_error: np.ndarray  # (trials,) average error per edge before any action


@functools.partial(jax.jit, static_argnames=("trials", "objects", "segments", "by_object"))
def _draws(key, stuck_fraction, state, *, trials: int, objects: int, segments: int, by_object: bool):
    """A cell's random draws and its error before any action, in one compiled call (drawn op by op,
    they were 46 small compilations, 2.6 s of the default study's start: docs/benchmarks.md)."""
    key_scenes, key_actions = jax.random.split(key)
    labels = jax.vmap(lambda k: sample_scene(k, objects, segments))(jax.random.split(key_scenes, trials))
    # Its own stream (fold_in), so that stuck = 0 leaves the scenes and actions of earlier runs as they were.
    stuck = jax.vmap(lambda k, lab: sample_stuck(k, segments, stuck_fraction, lab if by_object else None))(
        jax.random.split(jax.random.fold_in(key, 1), trials), labels
    )
    return labels, stuck, key_actions, jax.vmap(lambda lab: _initial_error(state, lab))(labels)


def _cell_inputs(cfg: StudyConfig) -> _CellInputs:
    """A cell's scenes, stuck segments, action key, starting state and error before any action."""
    state = planner.init(cfg.segments, cfg.learning.start())
    labels, stuck, key_actions, e0 = _draws(
        jax.random.PRNGKey(cfg.seed), cfg.stuck, state, trials=cfg.trials,
        objects=cfg.objects, segments=cfg.segments, by_object=cfg.stuck_by == "object",
    )  # fmt: skip
    return _CellInputs(
        labels=np.asarray(labels),
        stuck=np.asarray(stuck),
        key_actions=np.asarray(key_actions),
        state=state,
        initial_error=np.asarray(e0),
    )


def _rows(x, size: int):
    """``x`` with its leading axis repeated cyclically to ``size`` rows."""
    x = np.asarray(x)
    return x if x.shape[0] == size else x[np.arange(size) % x.shape[0]]


def _per_trial(value, trials: int):
    return np.broadcast_to(np.asarray(value), (trials, *np.shape(value)))


_COMPILED: dict = {}  # (step settings, batch size, K, dtype, devices) -> compiled step


def run_cells(
    cfgs: Sequence[StudyConfig],
    progress: bool = True,
    on_action=None,
    *,
    timings: dict | None = None,
    desc: str = "study",
    shard: bool = False,
) -> list[dict[str, np.ndarray]]:
    """Runs several studies ("cells") of one ``batch_key`` in one batch; returns ``run_study``'s
    dict for each. The batch (every cell's trials, cells in order) is one ``vmap`` on the default
    device; with ``shard`` it is split over all local devices along the batch axis
    (``NamedSharding``), which can change the last bit of some errors against one device (seen on
    CPU with two host devices), so a cell then no longer equals ``run_study`` bit for bit.
    ``on_action(t)``, if given, is called after action ``t`` (0-based) of every trial is done.
    ``timings``, if given, receives ``setup``, ``compile`` and ``run`` seconds (added to what it
    holds)."""
    cfgs = list(cfgs)
    if not cfgs:
        return []
    for cfg in cfgs:
        validate_config(cfg)
    keys = {batch_key(cfg) for cfg in cfgs}
    if len(keys) != 1:
        raise ValueError(f"run_cells runs cells of one batch_key (trials, segments, actions...); got {keys}")
    from tqdm.auto import tqdm

    clock = time.perf_counter()
    first = cfgs[0]
    trials, K, actions = first.trials, first.segments, first.actions
    inputs = [_cell_inputs(cfg) for cfg in cfgs]
    batch = trials * len(cfgs)
    devices = jax.local_devices() if shard else jax.local_devices()[:1]
    size = -(-batch // len(devices)) * len(devices)
    labels = _rows(np.concatenate([x.labels for x in inputs]), size)
    stuck = _rows(np.concatenate([x.stuck for x in inputs]), size)
    key_actions = jnp.asarray(np.stack([x.key_actions for x in inputs]))
    state = jax.tree_util.tree_map(
        lambda *leaves: _rows(np.concatenate([_per_trial(x, trials) for x in leaves]), size),
        *[x.state for x in inputs],
    )
    values = CellValues(
        flip=np.repeat(np.asarray([cfg.flip for cfg in cfgs], np.float32), trials),
        warmup=np.repeat(np.asarray([cfg.warmup for cfg in cfgs], np.int32), trials),
        em_iters=np.repeat(np.asarray([cfg.learning.iterations for cfg in cfgs], np.int32), trials),
    )
    values = jax.tree_util.tree_map(lambda x: _rows(x, size), values)
    sharding = None
    if len(devices) > 1:
        sharding = NamedSharding(Mesh(np.array(devices), ("batch",)), PartitionSpec("batch"))
    put = (lambda tree: jax.device_put(tree, sharding)) if sharding else (lambda tree: jax.device_put(tree))
    states = put({p: state for p in planner.POLICIES})
    values, labels, stuck = put(values), put(labels), put(stuck)

    def keys_at(t):
        out = _action_keys(key_actions, t, trials, size)
        return jax.device_put(out, sharding) if sharding else out

    settings = batch_key(first)[3:]  # the compiled learning, success weighting
    step = _batched_step(*settings)
    signature = (settings, size, K, str(state.counts.dtype), tuple(devices))
    now = time.perf_counter()
    if timings is not None:
        timings["setup"] = timings.get("setup", 0.0) + now - clock
    compiled = _COMPILED.get(signature)
    if compiled is None:
        compiled = _COMPILED[signature] = step.lower(values, states, labels, stuck, keys_at(0)).compile()
    clock, now = now, time.perf_counter()
    if timings is not None:
        timings["compile"] = timings.get("compile", 0.0) + now - clock
    steps = []  # per action: {policy: _Action of (size,) arrays}
    bar = tqdm(range(actions), desc=desc, unit="action", disable=not progress)
    for t in bar:
        states, out = compiled(values, states, labels, stuck, keys_at(t))
        steps.append(out)
        if progress:
            bar.set_postfix({p: f"{np.asarray(out[p].error)[:batch].mean():.4f}" for p in planner.POLICIES})
        if on_action is not None:
            jax.block_until_ready(out)
            on_action(t)
    steps = jax.device_get(steps)
    if timings is not None:
        timings["run"] = timings.get("run", 0.0) + time.perf_counter() - now
    out = []
    for c, (cfg, x) in enumerate(zip(cfgs, inputs, strict=True)):
        rows = slice(c * trials, (c + 1) * trials)
        result = {
            p: np.stack([x.initial_error, *(np.asarray(a[p].error)[rows] for a in steps)], axis=1)
            for p in planner.POLICIES
        }
        result["labels"] = x.labels
        result["stuck"] = x.stuck
        for p in planner.POLICIES:
            for name in ACTION_ARRAYS:
                per_action = [np.asarray(getattr(a[p], name))[rows] for a in steps]
                empty = np.zeros((cfg.trials, 0, *((5,) if name == "params" else ())), int)
                result[f"{name}_{p}"] = np.stack(per_action, axis=1) if actions else empty
        out.append(result)
    return out


def run_study(cfg: StudyConfig, progress: bool = True, on_action=None) -> dict[str, np.ndarray]:
    """Runs ``cfg.trials`` paired trials of both policies; ``on_action(t)``, if given, is called
    after action ``t`` (0-based) of every trial is done.

    Returns:
      ``{"informed": (trials, actions + 1), "random": ...}`` average error per edge
      (index 0 before any action), plus ``"labels"`` and ``"stuck"`` ``(trials, K)`` and per
      policy ``"pushed_<policy>"``, ``"em_steps_<policy>"``, ``"converged_<policy>"``
      ``(trials, actions)`` and ``"params_<policy>"`` ``(trials, actions, 5)`` (``ACTION_ARRAYS``).
    """
    return run_cells([cfg], progress, on_action)[0]
