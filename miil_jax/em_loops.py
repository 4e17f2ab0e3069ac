"""EM's loops, whatever the EM map: plain EM and SQUAREM as loops over a carry, and a batch of fits
compacted as its trials converge (docs/model.md, section 4).

An *EM map* is a function ``Params -> (EM step, objective)``: ``miil_jax.em`` builds it from the
counts (dense, or over the list of edges ``i < j``) and runs it here. A ``Loop`` is a fit method
as ``init``, ``active``, ``cycle`` and ``result``; ``run`` is one fit, ``compacted`` a batch of
fits under ``vmap`` whose width shrinks as its trials finish (``compaction_widths``).
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp

from miil_jax.model import Params

__all__ = [
    "COMPACTION_FACTOR",
    "LOOPS",
    "PLAIN",
    "SQUAREM",
    "STEP_FACTOR",
    "STEP_MAX",
    "FitInfo",
    "Loop",
    "compacted",
    "compaction_widths",
    "run",
]

# SQUAREM's step length alpha starts bounded by 1 (alpha = 1 is two plain EM steps); the bound
# grows by STEP_FACTOR each time alpha reaches it and shrinks by it after a rejected step.
STEP_FACTOR = 4.0
STEP_MAX = 4.0**10


class FitInfo(NamedTuple):
    """What a fit did (``fit(..., return_info=True)``, ``fit_info_traced``).

    Attributes:
      iterations: ``()`` int32 trips of the loop: plain EM steps (``"plain"``), or SQUAREM cycles
        of three EM steps each (``"squarem"``).
      em_steps: ``()`` int32 EM steps (an E-step and an M-step each) the fit took, at most
        ``num_iters``. A SQUAREM cycle takes three (one, when its first step already meets ``tol``,
        or one or two, when fewer remain of ``num_iters``).
      converged: ``()`` bool, the fit's last EM step moved no parameter by more than ``tol``.
    """

    iterations: jax.Array
    em_steps: jax.Array
    converged: jax.Array


def _max_change(new: Params, old: Params) -> jax.Array:
    return jnp.maximum(jnp.max(jnp.abs(new.theta - old.theta)), jnp.abs(new.pi - old.pi))


def _plain_init(params):
    return jnp.asarray(0), params, jnp.asarray(jnp.inf, params.pi.dtype)


def _plain_active(carry, num_iters, tol):
    i, _, change = carry
    return (i < num_iters) & (change > tol)


def _plain_cycle(em_map, carry, num_iters, tol):
    """One plain EM step of the loop's carry ``(i, params, change)``; ``em_map`` is ``Params -> (EM
    step, objective)`` (the objective unused)."""
    i, p, _ = carry
    new, _ = em_map(p)
    return i + 1, new, _max_change(new, p)


def _plain_result(carry, tol):
    i, p, change = carry
    i = jnp.asarray(i, jnp.int32)
    return p, FitInfo(i, i, change <= tol)


def _as_vector(p: Params) -> jax.Array:
    """``(5,)``: ``theta[0, 0], theta[0, 1], theta[1, 0], theta[1, 1], pi``."""
    return jnp.concatenate([p.theta.reshape(4), p.pi.reshape(1)])


def _as_params(x: jax.Array) -> Params:
    return Params(x[:4].reshape(2, 2), x[4])


def _squarem_init(params):
    dtype = params.pi.dtype
    return (
        jnp.zeros((), jnp.int32),
        jnp.zeros((), jnp.int32),
        params,
        jnp.zeros((), bool),
        jnp.ones((), dtype),
    )


def _squarem_active(carry, num_iters, tol):
    _, steps, _, done, _ = carry
    return ~done & (steps < num_iters)


def _squarem_cycle(em_map, carry, num_iters, tol):
    """One SQUAREM cycle (Varadhan and Roland 2008, scheme S3) of the loop's carry ``(cycles, EM
    steps, params, done, step_max)``; ``em_map`` is ``Params -> (EM step, objective)``.

    A cycle from ``x0``: two EM steps ``x1 = F(x0)``, ``x2 = F(x1)``; with ``u = logit(x)``,
    ``r = u1 - u0``, ``v = u2 - 2 u1 + u0`` and ``alpha = |r| / |v|`` clipped to ``[1, step_max]``
    the extrapolation ``u0 + 2 alpha r + alpha^2 v`` (``alpha = 1`` gives ``u2``), mapped back into
    ``(0, 1)`` and stabilised by a third EM step. Safeguards: a parameter at exactly 0 or 1 in
    ``x0``, ``x1`` or ``x2`` is not extrapolated (it takes ``x2``'s value; ``theta[0, 0] = 0`` stays
    a fixed point); the cycle falls back to ``x2``, the plain EM steps, unless the objective
    (log-likelihood plus log-prior) at the extrapolation is finite and at least that at ``x1``,
    so no cycle lowers it below plain EM's first step (the third EM step raises it further).
    ``step_max`` grows by ``STEP_FACTOR`` when ``alpha`` reaches it and shrinks by it after a
    fallback.

    Per-trial stopping: the fit ends when its last EM step moved no parameter by more than
    ``tol`` (checked after the first step of a cycle, and after its last), or after ``num_iters``
    EM steps; a finished fit's carry stops changing.
    """
    it, steps, x0, done, step_max = carry
    dtype = x0.pi.dtype
    bound = -jnp.log(jnp.finfo(dtype).eps).astype(dtype)  # sigmoid(bound) < 1 in the dtype
    x1, _ = em_map(x0)
    x2, f1 = em_map(x1)
    v0, v1, v2 = _as_vector(x0), _as_vector(x1), _as_vector(x2)
    inside = (v0 > 0) & (v0 < 1) & (v1 > 0) & (v1 < 1) & (v2 > 0) & (v2 < 1)
    u0, u1, u2 = (jax.scipy.special.logit(jnp.where(inside, v, 0.5)) for v in (v0, v1, v2))
    r = jnp.where(inside, u1 - u0, 0.0)
    v = jnp.where(inside, (u2 - u1) - r, 0.0)
    sr2, sv2 = jnp.sum(r * r), jnp.sum(v * v)
    alpha = jnp.sqrt(sr2 / jnp.where(sv2 > 0, sv2, 1.0))
    alpha = jnp.where(sv2 > 0, alpha, jnp.where(sr2 > 0, step_max, 1.0))
    alpha = jnp.clip(jnp.where(jnp.isfinite(alpha), alpha, 1.0), 1.0, step_max)
    u_ext = jnp.clip(u0 + 2 * alpha * r + alpha**2 * v, -bound, bound)
    x_ext = _as_params(jnp.where(inside, jax.nn.sigmoid(u_ext), v2))
    x3, f_ext = em_map(x_ext)
    v3 = _as_vector(x3)
    ok = jnp.isfinite(f_ext) & jnp.all(jnp.isfinite(v3)) & (f_ext >= f1)
    at_max = alpha >= step_max
    grown = jnp.where(ok, step_max * STEP_FACTOR, jnp.maximum(step_max / STEP_FACTOR, 1.0))
    step_max = jnp.where(at_max, jnp.minimum(grown, STEP_MAX), step_max)
    # The result: one EM step when it meets tol or is all that remains, two when two remain.
    remaining = num_iters - steps
    first = (_max_change(x1, x0) <= tol) | (remaining <= 1)
    second = ~first & (remaining == 2)
    cycle = _as_params(jnp.where(ok, v3, v2))
    change = jnp.where(ok, jnp.max(jnp.abs(v3 - _as_vector(x_ext))), jnp.max(jnp.abs(v2 - v1)))
    pick = lambda a, b, c: jnp.where(first, a, jnp.where(second, b, c))  # noqa: E731
    new = jax.tree_util.tree_map(pick, x1, x2, cycle)
    change = pick(_max_change(x1, x0), jnp.max(jnp.abs(v2 - v1)), change)
    taken = pick(1, 2, 3)
    out = (it + 1, steps + taken, new, change <= tol, step_max)
    # A finished trial's carry stays as it is (under vmap, the loop runs for the slowest).
    return jax.tree_util.tree_map(lambda a, b: jnp.where(done, a, b), carry, out)


def _squarem_result(carry, tol):
    it, steps, p, done, _ = carry
    return p, FitInfo(it, steps, done)


class Loop(NamedTuple):
    """A fit method as a loop over a carry: ``init(params)``, ``active(carry, num_iters, tol)``,
    ``cycle(em_map, carry, num_iters, tol)`` (one trip) and ``result(carry, tol) -> (Params,
    FitInfo)``."""

    init: object
    active: object
    cycle: object
    result: object


PLAIN = Loop(_plain_init, _plain_active, _plain_cycle, _plain_result)  # one EM step a trip
SQUAREM = Loop(_squarem_init, _squarem_active, _squarem_cycle, _squarem_result)  # a SQUAREM cycle a trip
LOOPS = {"plain": PLAIN, "squarem": SQUAREM}


def run(loop: Loop, em_map, params: Params, num_iters, tol) -> tuple[Params, FitInfo]:
    """One fit: ``loop`` from ``params`` until ``loop.active`` says it is done (``num_iters``, ``tol``)."""
    carry = jax.lax.while_loop(
        partial(loop.active, num_iters=num_iters, tol=tol),
        partial(loop.cycle, em_map, num_iters=num_iters, tol=tol),
        loop.init(params),
    )
    return loop.result(carry, tol)


# Each loop of a compacted fit is its own program to compile (about 0.4 s on this 2-core CPU at K = 60):
# widths 100, 10, 1 beat 100, 1 (the tail at 100 times the cost) and 100, 25, 6, 1 (one more loop to
# compile for 0.1 s less run) in the default study (docs/benchmarks.md).
COMPACTION_FACTOR = 10


def compaction_widths(size: int) -> tuple[int, ...]:
    """The batch widths of a compacted fit: the whole batch, then ``1 / COMPACTION_FACTOR`` of the
    width at each compaction, down to 1."""
    widths = [size]
    while widths[-1] > 1:
        widths.append(max(1, widths[-1] // COMPACTION_FACTOR))
    return tuple(widths)


def compacted(loop: Loop, em_map, trials, shared, carry, widths):
    """Runs ``loop`` on a batch at ``widths[0]`` until at most ``widths[1]`` of its trials are still
    active, gathers those (and finished ones to fill the width) into a batch of ``widths[1]``, and so
    on: the batch's time is the sum over the widths of each width times its trips, not the batch
    times its slowest trial. ``trials`` (per-trial inputs: ``edges``, and what of ``num_iters``,
    ``tol``, ``prior`` is batched) and ``carry`` have the batch's leading axis; ``shared`` holds the
    unbatched rest."""

    def unpack(inputs):
        inputs = {**shared, **inputs}
        return inputs["edges"], inputs["num_iters"], inputs["tol"], inputs["prior"]

    def active(inputs, c):
        _, num_iters, tol, _ = unpack(inputs)
        return loop.active(c, num_iters, tol)

    def cycle(inputs, c):
        edges, num_iters, tol, prior = unpack(inputs)
        return loop.cycle(partial(em_map, edges, prior=prior), c, num_iters, tol)

    batch_active = jax.vmap(active)
    batch_cycle = jax.vmap(cycle)
    follow = widths[1] if len(widths) > 1 else 0

    def cond(c):
        return jnp.sum(batch_active(trials, c)) > follow

    def body(c):
        keep = batch_active(trials, c)
        new = batch_cycle(trials, c)
        return jax.tree_util.tree_map(
            lambda a, b: jnp.where(keep.reshape((-1,) + (1,) * (a.ndim - 1)), a, b), new, c
        )

    carry = jax.lax.while_loop(cond, body, carry)
    if not follow:
        return carry
    # The active trials first (a stable sort keeps the batch's order among them).
    rows = jnp.argsort(~batch_active(trials, carry), stable=True)[:follow]
    take = partial(jax.tree_util.tree_map, lambda x: x[rows])
    sub = compacted(loop, em_map, take(trials), shared, take(carry), widths[1:])
    return jax.tree_util.tree_map(lambda x, s: x.at[rows].set(s), carry, sub)
