"""The paper's abstract simulation (section IV-B) and its paired, batched study.

A scene is ``segments`` segments over ``objects`` objects (every object at least one
segment; the rest assigned uniformly, so sizes vary). Pushing a segment moves every
segment of its object, and each element of the observation is flipped with probability
``flip``. Trials are paired: informed and random policies see the same scene and the same
flip noise at every action index. A batch of trials is one ``vmap``; the study loops
over actions in Python (one compiled step) so it can show progress.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from miil_jax import em, model, planner

__all__ = [
    "StudyConfig",
    "run_study",
    "sample_scene",
    "sample_stuck",
    "simulate_push",
    "validate_config",
]


class StudyConfig(NamedTuple):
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
        value = getattr(cfg, name)
        if int(value) != value or value < (0 if name == "actions" else 1):
            raise ValueError(f"{name} must be a positive integer; got {value!r}")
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


def _make_step(cfg: StudyConfig):
    prior = em.default_prior() if cfg.map_prior else None

    def one_policy(state, labels, stuck, key, policy):
        key_select, key_noise = jax.random.split(key)
        v = planner.select_traced(state, key_select, None, policy, cfg.warmup, cfg.success_weighted)
        moved = simulate_push(key_noise, labels, v, cfg.flip, stuck)
        state = planner.observe_traced(state, v, moved, prior, cfg.em_iters, 1e-6, cfg.warm_start)
        return state, v

    def step(states, labels, stuck, key):
        """One action of both policies for one trial, with the same keys (paired)."""
        new, pushed, errors = {}, {}, {}
        g = model.same_object(labels)
        for policy in planner.POLICIES:
            new[policy], pushed[policy] = one_policy(states[policy], labels, stuck, key, policy)
            errors[policy] = model.average_edge_error(planner.posterior(new[policy]), g)
        return new, pushed, errors

    return jax.jit(jax.vmap(step))


def _initial_error(labels):
    K = labels.shape[0]
    state = planner.init(K)
    return model.average_edge_error(planner.posterior(state), model.same_object(labels))


def run_study(cfg: StudyConfig, progress: bool = True) -> dict[str, np.ndarray]:
    """Runs ``cfg.trials`` paired trials of both policies.

    Returns:
      ``{"informed": (trials, actions + 1), "random": ...}`` average error per edge
      (index 0 before any action), plus ``"labels"`` and ``"stuck"`` ``(trials, K)`` and
      ``"pushed_<policy>"`` ``(trials, actions)``.
    """
    validate_config(cfg)
    from tqdm.auto import tqdm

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
    batch_init = jax.vmap(lambda _: planner.init(cfg.segments))(jnp.arange(cfg.trials))
    states = {p: batch_init for p in planner.POLICIES}
    e0 = np.asarray(jax.vmap(_initial_error)(labels))
    errors = {p: [e0] for p in planner.POLICIES}
    pushed = {p: [] for p in planner.POLICIES}
    step = _make_step(cfg)
    bar = tqdm(range(cfg.actions), desc="study", unit="action", disable=not progress)
    for t in bar:
        keys = jax.random.split(jax.random.fold_in(key_actions, t), cfg.trials)
        states, v, err = step(states, labels, stuck, keys)
        for p in planner.POLICIES:
            errors[p].append(np.asarray(err[p]))
            pushed[p].append(np.asarray(v[p]))
        bar.set_postfix({p: f"{errors[p][-1].mean():.4f}" for p in planner.POLICIES})
    out = {p: np.stack(errors[p], axis=1) for p in planner.POLICIES}
    out["labels"] = np.asarray(labels)
    out["stuck"] = np.asarray(stuck)
    for p in planner.POLICIES:
        out[f"pushed_{p}"] = np.stack(pushed[p], axis=1) if pushed[p] else np.zeros((cfg.trials, 0), int)
    return out
