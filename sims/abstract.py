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
segments, seeds and starting parameters are inputs anyway) may differ between the cells of a
batch; the rest (``batch_key``: trials, segments, actions, ML or MAP and the prior's strength,
success weighting, warm start) must be equal. The prior stays a constant of the compiled step:
as a traced value its pseudo-counts give other bits than the constant (XLA folds constants), so
MAP cells of different strengths compile apart. A cell's numbers are those of ``run_study`` on its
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

from miil_jax import em, model, planner

__all__ = [
    "MODEL_START",
    "CellValues",
    "StudyConfig",
    "batch_key",
    "config_dict",
    "initial_params",
    "run_cells",
    "run_study",
    "sample_scene",
    "sample_stuck",
    "simulate_push",
    "study_prior",
    "validate_config",
]


class StudyConfig(NamedTuple):
    """One abstract study (section IV-B): paired trials of ``actions`` pushes of both policies on
    scenes of ``segments`` segments over ``objects`` objects, every observed bit flipped with
    probability ``flip``, from ``seed``; then the planner's options (``warmup`` random actions,
    MAP-EM with ``map_prior``, at most ``em_iters`` EM iterations, ``warm_start``), pushes that
    fail (``stuck``, ``stuck_by``, ``success_weighted``) and the model's starting point. Checked by
    ``validate_config``; the defaults are those of ``miil study``.
    """

    trials: int = 100
    actions: int = 30
    objects: int = 8
    segments: int = 60
    flip: float = 0.1
    seed: int = 0
    warmup: int = 0
    map_prior: bool = False
    em_iters: int = 100
    warm_start: bool = False
    stuck: float = 0.0  # fraction of segments a push cannot move (a failed push moves nothing)
    stuck_by: str = "segment"  # "object": whole objects are stuck (each with probability stuck)
    success_weighted: bool = False  # informed: weight the gain by the push's estimated success
    # The model's starting point (EM restarts from it after every action unless warm_start) and
    # the MAP prior's strength: theta[0, 0], theta[0, 1], theta[1, 0], theta[1, 1] and pi of
    # model.default_params(), and the scale of em.default_prior()'s pseudo-counts above 1.
    init_theta: tuple[float, float, float, float] = (0.25, 0.25, 0.75, 0.75)
    init_pi: float = 0.5
    prior_strength: float = 1.0


# Fields added after the first studies were written: config_dict leaves them out at their defaults.
MODEL_START = ("init_theta", "init_pi", "prior_strength")


def config_dict(cfg: StudyConfig, full: bool = False) -> dict:
    """``cfg`` as a JSON-ready dict. Unless ``full``, the ``MODEL_START`` fields are left out
    where they hold their defaults, so a summary reads as it did before they existed."""
    out = cfg._asdict()
    out["init_theta"] = [float(x) for x in cfg.init_theta]
    for name in MODEL_START if not full else ():
        default = StudyConfig._field_defaults[name]
        if out[name] == (list(default) if isinstance(default, tuple) else default):
            del out[name]
    return out


def initial_params(cfg: StudyConfig) -> model.Params:
    """The model's starting point: ``init_theta`` as ``(2, 2)`` and ``init_pi`` (float32)."""
    theta = np.asarray(cfg.init_theta, np.float32).reshape(2, 2)
    return model.Params(jnp.asarray(theta), jnp.asarray(np.float32(cfg.init_pi)))


def study_prior(cfg: StudyConfig) -> em.BetaPrior | None:
    """None (maximum likelihood) unless ``map_prior``; then ``em.default_prior()`` with every
    pseudo-count above 1 scaled by ``prior_strength`` (``a = 1 + s (a0 - 1)``: 1 is the default
    prior itself, 0 a flat Beta(1, 1), 2 twice as strong)."""
    if not cfg.map_prior:
        return None
    if cfg.prior_strength == 1:
        return em.default_prior()
    s, one = np.float32(cfg.prior_strength), np.float32(1)
    scaled = (one + s * (np.asarray(x, np.float32) - one) for x in em.default_prior())
    return em.BetaPrior(*(jnp.asarray(x) for x in scaled))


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
    for name in ("trials", "actions", "objects", "segments", "em_iters"):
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
    theta = np.asarray(cfg.init_theta, float)
    if theta.shape != (4,) or not np.all((theta >= 0) & (theta <= 1)):
        raise ValueError(
            f"init_theta must be 4 probabilities theta[0,0], theta[0,1], theta[1,0], theta[1,1]; "
            f"got {cfg.init_theta!r}"
        )
    if not theta[2] > theta[0]:
        raise ValueError(
            f"init_theta: theta[1,0] must exceed theta[0,0] (the label convention: segments of one "
            f"object move together more often); got {cfg.init_theta!r}"
        )
    if not 0 < cfg.init_pi < 1:
        raise ValueError(f"init_pi must lie in (0, 1); got {cfg.init_pi!r}")
    if not (np.isfinite(cfg.prior_strength) and cfg.prior_strength >= 0):
        raise ValueError(f"prior_strength must be a finite number >= 0; got {cfg.prior_strength!r}")
    if cfg.prior_strength != 1 and not cfg.map_prior:
        raise ValueError(
            f"prior_strength ({cfg.prior_strength}) scales the MAP prior: it needs map_prior "
            "(maximum likelihood has no prior)"
        )


class CellValues(NamedTuple):
    """Per-trial settings that the step reads as traced values (``(B,)`` leading axis): cells
    that differ only in these, the scenes, the seeds and the starting parameters share a batch."""

    flip: jax.Array  # float32
    warmup: jax.Array  # int32
    em_iters: jax.Array  # int32


def batch_key(cfg: StudyConfig) -> tuple:
    """What must be equal for cells to run in one batch: the shapes (trials, segments, actions)
    and the settings that change the step's program (ML or MAP and the prior's strength, success
    weighting, warm start). The number of objects changes no shape: it only shapes the scenes,
    sampled per cell."""
    strength = float(cfg.prior_strength) if cfg.map_prior else None
    return (cfg.trials, cfg.segments, cfg.actions, strength, cfg.success_weighted, cfg.warm_start)


@functools.cache
def _batched_step(prior_strength: float | None, success_weighted: bool, warm_start: bool):
    """The step of a batch; ``prior_strength`` None for maximum likelihood."""
    map_prior = prior_strength is not None
    prior = study_prior(StudyConfig(map_prior=map_prior, prior_strength=prior_strength if map_prior else 1.0))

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
            state=state,
            pushed=v,
            moved=moved,
            prior=prior,
            num_iters=values.em_iters,
            tol=1e-6,
            warm_start=warm_start,
        )
        return state, v

    def step(values, states, labels, stuck, key):
        """One action of both policies for one trial, with the same keys (paired)."""
        new, pushed, errors = {}, {}, {}
        g = model.same_object(labels)
        for policy in planner.POLICIES:
            new[policy], pushed[policy] = one_policy(
                values=values, state=states[policy], labels=labels, stuck=stuck, key=key, policy=policy
            )
            errors[policy] = model.average_edge_error(planner.posterior(new[policy]), g)
        return new, pushed, errors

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


def _cell_inputs(cfg: StudyConfig) -> _CellInputs:
    """A cell's scenes, stuck segments, action key, starting state and error before any action."""
    key = jax.random.PRNGKey(cfg.seed)
    key_scenes, key_actions = jax.random.split(key)
    labels = jax.vmap(lambda k: sample_scene(k, cfg.objects, cfg.segments))(
        jax.random.split(key_scenes, cfg.trials)
    )
    # Its own stream (fold_in), so that stuck = 0 leaves the scenes and actions of earlier runs as they were.
    by_object = cfg.stuck_by == "object"
    stuck = jax.vmap(lambda k, lab: sample_stuck(k, cfg.segments, cfg.stuck, lab if by_object else None))(
        jax.random.split(jax.random.fold_in(key, 1), cfg.trials), labels
    )
    state = planner.init(cfg.segments, initial_params(cfg))
    e0 = np.asarray(jax.vmap(lambda lab: _initial_error(state, lab))(labels))
    return _CellInputs(
        labels=np.asarray(labels),
        stuck=np.asarray(stuck),
        key_actions=np.asarray(key_actions),
        state=state,
        initial_error=e0,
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
        em_iters=np.repeat(np.asarray([cfg.em_iters for cfg in cfgs], np.int32), trials),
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

    settings = batch_key(first)[3:]  # prior strength, success weighting, warm start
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
    errors = {p: [] for p in planner.POLICIES}
    pushed = {p: [] for p in planner.POLICIES}
    bar = tqdm(range(actions), desc=desc, unit="action", disable=not progress)
    for t in bar:
        states, v, err = compiled(values, states, labels, stuck, keys_at(t))
        for p in planner.POLICIES:
            errors[p].append(err[p])
            pushed[p].append(v[p])
        if progress:
            bar.set_postfix({p: f"{np.asarray(err[p])[:batch].mean():.4f}" for p in planner.POLICIES})
        if on_action is not None:
            jax.block_until_ready(err)
            on_action(t)
    errors, pushed = jax.device_get((errors, pushed))
    if timings is not None:
        timings["run"] = timings.get("run", 0.0) + time.perf_counter() - now
    out = []
    for c, (cfg, x) in enumerate(zip(cfgs, inputs, strict=True)):
        rows = slice(c * trials, (c + 1) * trials)
        result = {
            p: np.stack([x.initial_error, *(np.asarray(e)[rows] for e in errors[p])], axis=1)
            for p in planner.POLICIES
        }
        result["labels"] = x.labels
        result["stuck"] = x.stuck
        for p in planner.POLICIES:
            result[f"pushed_{p}"] = (
                np.stack([np.asarray(v)[rows] for v in pushed[p]], axis=1)
                if actions
                else np.zeros((cfg.trials, 0), int)
            )
        out.append(result)
    return out


def run_study(cfg: StudyConfig, progress: bool = True, on_action=None) -> dict[str, np.ndarray]:
    """Runs ``cfg.trials`` paired trials of both policies; ``on_action(t)``, if given, is called
    after action ``t`` (0-based) of every trial is done.

    Returns:
      ``{"informed": (trials, actions + 1), "random": ...}`` average error per edge
      (index 0 before any action), plus ``"labels"`` and ``"stuck"`` ``(trials, K)`` and
      ``"pushed_<policy>"`` ``(trials, actions)``.
    """
    return run_cells([cfg], progress, on_action)[0]
