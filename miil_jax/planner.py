"""The maximally informative interaction loop as pure functions (Algorithm 1).

    state = planner.init(K)
    loop:
        v = planner.select(state, key, feasible)      # line 4: arg-max expected gain
        moved = robot.push(v)                         # lines 5-7: act and observe
        state = planner.update(state, v, moved)       # update counts, re-estimate (line 3)

``select`` and ``update`` are traceable: a batch of trials is ``jax.vmap`` over a
leading axis, and the drivers (``sims``, ``hw``) jit them. Nothing here knows whether
``moved`` came from a simulator or a camera.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from miil_jax import _checks, em, infogain, model
from miil_jax.learning import Learning
from miil_jax.model import Params

__all__ = [
    "DEFAULT_LEARNING",
    "K_MAX",
    "POLICIES",
    "PlannerState",
    "choose",
    "choose_random",
    "init",
    "posterior",
    "scores",
    "select",
    "select_traced",
    "success_probability",
    "update",
    "update_traced",
]

POLICIES = ("informed", "random")

# The most segments a planner takes: its dense (K, K, 4) counts at K_MAX are 16 GiB in float32, more
# than any one device holds with the gain's (K, K) temporaries beside them. Far above it, the array's
# size overflows XLA's shape arithmetic and aborts the process instead of raising.
K_MAX = 2**15

DEFAULT_LEARNING = Learning()  # how update refits unless told (docs/model.md, section 4)


class PlannerState(NamedTuple):
    """What the robot knows after ``num_actions`` pushes.

    Attributes:
      counts: ``(K, K, 4)`` counts ``(n, N, m, M)``.
      params: current ``Params`` estimate.
      num_actions: ``()`` int32, pushes observed so far.
      em_start: where EM starts after every action when ``Learning.warm_start`` is False.
      pushes: ``(K, 2)`` per segment: times pushed, and times the pushed segment moved
        (read by ``select(success_weighted=True)``).
      fit: ``em.FitInfo`` of the last refit (zero steps, converged, before any push).
    """

    counts: jax.Array
    params: Params
    num_actions: jax.Array
    em_start: Params
    pushes: jax.Array
    fit: em.FitInfo


def init(K: int, params: Params | None = None) -> PlannerState:
    """A planner for ``K`` segments with no observations.

    ``params`` (default ``DEFAULT_LEARNING.start()``, the first start of the learning ``update``
    uses unless told; another configuration's is its ``Learning.start()``) is the estimate before
    any action and EM's first start. ``K`` is an integer in ``[2, K_MAX]``.
    """
    K = _checks.check_int(K, "K", 2)
    if K > K_MAX:
        raise ValueError(
            f"K must be at most {K_MAX} (the planner's (K, K, 4) counts alone would need "
            f"{16 * K * K / 2**30:.3g} GiB); got {K}"
        )
    params = DEFAULT_LEARNING.start() if params is None else model.as_params(params)
    counts = model.empty_counts(K, params.pi.dtype)
    return PlannerState(
        counts=counts,
        params=params,
        num_actions=jnp.zeros((), jnp.int32),
        em_start=params,
        pushes=jnp.zeros((K, 2), params.pi.dtype),
        fit=em.FitInfo(jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32), jnp.ones((), bool)),
    )


def _check_state(state) -> int:
    """Validates a ``PlannerState`` (shapes always, values when concrete); returns K."""
    if not isinstance(state, PlannerState):
        raise ValueError(
            f"state must be a planner.PlannerState (see planner.init); got {type(state).__name__}"
        )
    leaves = {"counts": state.counts, "num_actions": state.num_actions, "pushes": state.pushes}
    for part in ("params", "em_start"):
        for field in ("theta", "pi"):
            leaves[f"{part}.{field}"] = getattr(getattr(state, part), field, None)
    for name, x in leaves.items():
        if not hasattr(x, "dtype"):
            raise ValueError(f"state.{name} must be an array (build states with planner.init); got {x!r}")
    dtype = _checks.dtype_of(state.counts, "state.counts")
    floating = _checks.is_real(dtype) and jnp.issubdtype(dtype, jnp.floating)
    if floating:
        _checks.check_count_dtype(dtype, "state.counts")
    K = _checks.check_counts(state.counts, "state.counts", dtype=dtype if floating else None)
    _checks.check_params(state.params, "state.params")
    _checks.check_params(state.em_start, "state.em_start")
    if _checks.shape_of(state.num_actions, "state.num_actions") != ():
        raise ValueError(f"state.num_actions must be a scalar; got shape {np.shape(state.num_actions)}")
    _checks.check_real(state.num_actions, "state.num_actions")
    if _checks.shape_of(state.pushes, "state.pushes") != (K, 2):
        raise ValueError(f"state.pushes must have shape ({K}, 2); got {np.shape(state.pushes)}")
    _checks.check_real(state.pushes, "state.pushes")
    p = _checks.concrete(state.pushes)
    if p is not None:
        p = p.astype(np.float64)
        if not (np.all(np.isfinite(p)) and np.all(p >= 0) and np.all(p[:, 1] <= p[:, 0])):
            raise ValueError(
                "state.pushes must hold finite counts >= 0, (pushed, moved) with moved <= pushed"
            )
    return K


def choose(scores: jax.Array, key: jax.Array, feasible: jax.Array | None = None, *, rtol: float = 1e-5):
    """Arg-max of ``scores`` over feasible candidates, ties broken uniformly at random.

    Scores within ``rtol`` (relative to the largest) of the best count as ties: at the
    start every push is equally informative up to rounding. Returns ``-1`` when no
    candidate is feasible (``select`` raises instead when its inputs are concrete).
    """
    K = scores.shape[0]
    feasible = jnp.ones(K, bool) if feasible is None else feasible.astype(bool)
    best = jnp.max(jnp.where(feasible, scores, -jnp.inf))
    ties = feasible & (scores >= best - rtol * jnp.abs(best))
    noise = jax.random.uniform(key, (K,))
    pick = jnp.argmax(jnp.where(ties, noise, -1.0)).astype(jnp.int32)
    return jnp.where(jnp.any(feasible), pick, -1)


def choose_random(key: jax.Array, feasible: jax.Array) -> jax.Array:
    """A uniformly random feasible candidate (the paper's baseline); ``-1`` if none."""
    return choose(jnp.zeros(feasible.shape[0]), key, feasible)


def scores(state: PlannerState) -> jax.Array:
    """``(K,)`` expected information gain of every push under the current estimate."""
    return infogain.expected_info_gain_traced(state.counts, state.params, "highest")


def success_probability(state: PlannerState, strength: float = 2.0) -> jax.Array:
    """``(K,)`` estimated chance that pushing a segment moves it (empirical Bayes).

    Each segment's pushes are shrunk towards the rate over all pushes so far: its estimate is
    ``(moved_v + c r) / (pushed_v + c)`` with ``r = (moved + 1) / (pushed + 2)`` over all
    segments (Laplace) and ``c = strength`` pseudo-pushes. A segment never pushed gets ``r``,
    so untried segments are not penalised against ones that moved once.
    """
    total = state.pushes.sum(0)
    rate = (total[1] + 1.0) / (total[0] + 2.0)
    return (state.pushes[:, 1] + strength * rate) / (state.pushes[:, 0] + strength)


def select_traced(
    state, key, feasible, policy: str = "informed", warmup: int = 0, success_weighted: bool = False
):
    """``select`` without input checks, for use inside a caller's ``jit``."""
    K = state.counts.shape[0]
    feasible = jnp.ones(K, bool) if feasible is None else feasible
    key_random, key_ties = jax.random.split(key)
    random_pick = choose_random(key_random, feasible)
    if policy == "random":
        return random_pick
    gain = scores(state)
    if success_weighted:
        gain = gain * success_probability(state)
    informed_pick = choose(gain, key_ties, feasible)
    return jnp.where(state.num_actions < warmup, random_pick, informed_pick)


_select_jit = _checks.jitted(select_traced, static_argnames=("policy", "warmup", "success_weighted"))


def select(
    state: PlannerState,
    key: jax.Array,
    feasible: jax.Array | None = None,
    *,
    policy: str = "informed",
    warmup: int = 0,
    success_weighted: bool = False,
) -> jax.Array:
    """Chooses the next push (Algorithm 1, line 4; paper III-F).

    Args:
      state: the current ``PlannerState``.
      key: randomness for tie-breaking (informed) or the choice itself (random).
      feasible: optional ``(K,)`` bool; infeasible pushes are never chosen.
      policy: ``"informed"`` (maximum expected information gain) or ``"random"``.
      warmup: the first ``warmup`` actions are random, the paper's suggested cure for
        its bootstrapping problem.
      success_weighted: multiply each candidate's gain by ``success_probability``, the
        estimated chance that its push moves it (not in the paper). The gain assumes the
        pushed segment moves; a push that moves nothing changes no counts and gains nothing,
        so the expected gain of a push that succeeds with probability p is p times the gain.
        Without it a segment whose pushes keep failing keeps the highest score and is pushed
        again and again (docs/study.md, "Pushes that fail").

    Returns:
      int32 index of the segment to push.

    Raises:
      ValueError: naming ``state``, ``key`` (a ``jax.random`` key is required), ``feasible``,
        ``policy`` or ``warmup`` (an integer >= 0).
    """
    if not isinstance(policy, str) or policy not in POLICIES:
        raise ValueError(f"policy must be one of {POLICIES}; got {policy!r}")
    warmup = _checks.check_int(warmup, "warmup", 0)
    K = _check_state(state)
    _checks.check_key(key)
    if feasible is not None:
        _checks.check_mask(feasible, K, "feasible")
        f = _checks.concrete(feasible)
        if f is not None and not f.any():
            raise ValueError("feasible allows no push: at least one segment must be feasible")
        feasible = jnp.asarray(feasible, bool)
    return _select_jit(
        state=state,
        key=key,
        feasible=feasible,
        policy=policy,
        warmup=warmup,
        success_weighted=bool(success_weighted),
    )


def update_traced(
    state, pushed, moved, learning: Learning = DEFAULT_LEARNING, num_iters=None, em_implementation="compact"
):
    """``update`` without input checks, for use inside a caller's ``jit`` (``learning`` static).
    ``num_iters``, if given, replaces ``learning.iterations`` and may be traced. ``em_implementation``
    (static) is ``em.fit_info_traced``'s ``implementation``: how the refit runs, not what it
    computes (``"compact"``: a batch under ``vmap`` does not wait for its slowest trial; ``"dense"``:
    the refit before issue 36, for benchmarks/bench_core.py's same-run baseline)."""
    counts = model.update_counts_traced(state.counts, pushed, moved)
    start = state.params if learning.warm_start else state.em_start
    dtype = state.params.pi.dtype
    params, fit = em.fit_info_traced(
        counts=counts,
        params=start,
        prior=learning.beta_prior(dtype),
        num_iters=learning.iterations if num_iters is None else num_iters,
        tol=jnp.asarray(learning.tol, dtype),
        method=learning.method,
        pi_update=learning.pi_update,
        labels=learning.labels,
        implementation=em_implementation,
    )
    outcome = jnp.stack([jnp.ones((), bool), jnp.asarray(moved, bool)[pushed]]).astype(state.pushes.dtype)
    pushes = state.pushes.at[pushed].add(outcome)
    return state._replace(
        counts=counts, params=params, num_actions=state.num_actions + 1, pushes=pushes, fit=fit
    )


_update_jit = _checks.jitted(update_traced, static_argnames=("learning",))


def update(
    state: PlannerState, pushed, moved: jax.Array, *, learning: Learning | None = None
) -> PlannerState:
    """Adds one push's outcome and re-estimates the parameters (Algorithm 1, lines 3 and 7).

    Args:
      state: the current ``PlannerState``.
      pushed: the segment pushed.
      moved: ``(K,)`` bool, which segments were seen to move.
      learning: how EM refits (``learning.Learning``: prior, warm or restarted, iterations,
        tolerance, method, rules); default ``Learning()``, the documented default
        (docs/model.md, section 4). Restarted EM (``warm_start=False``) starts from
        ``state.em_start`` after every push; warm-started, from the previous estimate.

    Returns:
      The new state; ``state.fit`` says how the refit ended (EM steps, converged).

    Raises:
      ValueError: naming ``state``, ``pushed``, ``moved`` or the ``learning`` field.
    """
    K = _check_state(state)
    _checks.check_segment(pushed, K)
    _checks.check_mask(moved, K, "moved")
    learning = Learning.validated(DEFAULT_LEARNING if learning is None else learning)
    return _update_jit(
        state=state,
        pushed=jnp.asarray(pushed, jnp.int32),
        moved=jnp.asarray(moved, bool),
        learning=learning,
    )


_posterior_jit = _checks.jitted(model.edge_posterior_traced)


def posterior(state: PlannerState) -> jax.Array:
    """``(K, K)`` edge posterior ``q`` of the current state (traceable; the state is checked,
    values only when concrete)."""
    _check_state(state)
    return _posterior_jit(state.counts, state.params)
