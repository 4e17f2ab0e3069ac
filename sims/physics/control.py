"""The push controller: one law for both engines (MJX traced, native MuJoCo on the host).

A push follows the joint waypoints of `arm.PushPath` in time: descend (row 0 -> row 1), the free
travel and the contact travel (rows 1 -> last), then a retract to row 0 and a settle. Per physics
step the controller

  1. computes the wanted joint target at step `t` (the waypoints in time; a stopped push holds);
  2. limits how far the target leads the measured joints (`max_lead`: a force-limited, compliant
     approach, the actuators' force bounded by kp * max_lead);
  3. after the step, low-passes the tared force (`force_filter`) and stops the push when the
     filtered force exceeds `force_limit`; with `retreat` the target goes back to the push's start.

The functions take the array module `xp` (`jax.numpy` or `numpy`) and broadcast over leading batch
axes: MJX calls them per scene inside `jax.lax.scan` (vmapped over scenes), the native engine on
(scenes, ...) NumPy arrays, all scenes of a worker in lockstep (one `t` for all). Nothing here is
jitted or imports a simulator.
"""

from __future__ import annotations

import math
from typing import NamedTuple

__all__ = ["ControlState", "Timing", "command", "initial_state", "sense", "timing"]


class Timing(NamedTuple):
    """Static step counts and lengths of one push (plain Python numbers)."""

    descend: int  # steps of the descend from the approach pose to the push's start
    pre: int  # steps of the free travel (0: one speed over the whole push)
    contact: int  # steps of the contact travel (or of the whole push when `pre` is 0)
    retract: int
    settle: int
    pre_distance: float  # m
    push_distance: float  # m
    dt: float  # s

    @property
    def push(self) -> int:
        """Steps of the whole push (free travel and contact travel)."""
        return self.pre + self.contact

    @property
    def total(self) -> int:
        """Steps of the whole action: descend, push, retract and settle."""
        return self.descend + self.push + self.retract + self.settle


def timing(cfg) -> Timing:
    """The `Timing` of an `env.EnvConfig` (its `phase_steps` and `push_steps`)."""
    descend, _, retract, settle = cfg.phase_steps()
    pre, contact = cfg.push_steps()
    return Timing(
        descend=descend,
        pre=pre,
        contact=contact,
        retract=retract,
        settle=settle,
        pre_distance=cfg.pre_distance,
        push_distance=cfg.push_distance,
        dt=cfg.timestep,
    )


class ControlState(NamedTuple):
    """What the controller remembers between steps (each field with the batch's leading axes)."""

    stopped: object  # (...,) bool: the force limit stopped the push
    held: object  # (..., J) target held after a stop
    retract_from: object  # (..., J) where the retract starts
    max_force: object  # (...,) N, the largest raw force while pushing
    previous: object  # (..., J) the previous step's command (for the speed ratio)
    filtered: object  # (...,) N, the low-passed force


def initial_state(way, xp) -> ControlState:
    """The state before the first step of the push along `way` (..., W, J)."""
    start = way[..., 0, :]
    zero = xp.zeros(start.shape[:-1], start.dtype)
    return ControlState(
        stopped=zero > 1, held=start, retract_from=start, max_force=zero, previous=start, filtered=zero
    )


def _progress(tm: Timing, t, xp):
    """Waypoint progress in [0, segments] at step t of the push phase (from the descend's end),
    over `segments` = W - 2 waypoint intervals (returned as a fraction of the whole travel)."""
    steps = t - tm.descend + 1
    if tm.pre == 0:  # one speed: the original timing
        return xp.clip(steps / tm.push, 0.0, 1.0)
    s = (
        xp.clip(steps / tm.pre, 0.0, 1.0) * tm.pre_distance
        + xp.clip((steps - tm.pre) / tm.contact, 0.0, 1.0) * tm.push_distance
    )
    return s / (tm.pre_distance + tm.push_distance)


def _wanted(tm: Timing, way, t, xp):
    """(..., J) the planned joint target at step t (descend, then along the push)."""
    segments = way.shape[-2] - 2
    s_descend = xp.clip((t + 1) / tm.descend, 0.0, 1.0)
    descend = way[..., 0, :] + s_descend * (way[..., 1, :] - way[..., 0, :])
    progress = _progress(tm, t, xp) * segments
    k = int(min(max(math.floor(progress), 0), segments - 1)) if isinstance(t, int) else None
    if k is None:  # traced t: gather the waypoint pair
        k = xp.clip(xp.floor(progress).astype("int32"), 0, segments - 1)
        lo = xp.take(way, 1 + k, axis=-2)
        hi = xp.take(way, 2 + k, axis=-2)
    else:
        lo, hi = way[..., 1 + k, :], way[..., 2 + k, :]
    push = lo + (progress - k) * (hi - lo)
    if isinstance(t, int):
        return descend if t < tm.descend else push
    return xp.where(t < tm.descend, descend, push)


def command(cfg, tm: Timing, way, cs: ControlState, t, q, speed_limits, xp):
    """The joint command at step `t` given the measured joints `q` (..., J).

    Returns (target (..., J), wanted (..., J): the target before the retract and the lead limit,
    speed_ratio (...,): the commanded step over the joint speed limits (above 1: too fast)).
    """
    in_motion = t < tm.descend + tm.push
    wanted = xp.where(cs.stopped[..., None], cs.held, _wanted(tm, way, t, xp))
    s_retract = xp.clip((t - tm.descend - tm.push + 1) / tm.retract, 0.0, 1.0)
    retract = cs.retract_from + s_retract * (way[..., 0, :] - cs.retract_from)
    target = xp.where(in_motion, wanted, retract)
    if cfg.max_lead is not None:
        target = q + xp.clip(target - q, -cfg.max_lead, cfg.max_lead)
    ratio = xp.max(xp.abs(target - cs.previous) / (speed_limits * tm.dt), axis=-1)
    return target, wanted, ratio


def sense(cfg, tm: Timing, way, cs: ControlState, t, target, wanted, force, xp) -> ControlState:
    """The controller's state after the step at `t`, given the tared force magnitude (...,)."""
    in_motion = t < tm.descend + tm.push
    alpha = tm.dt / (cfg.force_filter + tm.dt)
    filtered = force if cfg.force_filter == 0 else cs.filtered + alpha * (force - cs.filtered)
    over = in_motion & (filtered > cfg.force_limit)
    newly = over & ~cs.stopped
    held = xp.where(newly[..., None], way[..., 1, :] if cfg.retreat else wanted, cs.held)
    stopped = cs.stopped | over
    retract_from = xp.where(in_motion, xp.where(stopped[..., None], held, wanted), cs.retract_from)
    max_force = xp.maximum(cs.max_force, xp.where(in_motion, force, 0.0))
    return ControlState(
        stopped=stopped,
        held=held,
        retract_from=retract_from,
        max_force=max_force,
        previous=target,
        filtered=filtered,
    )
