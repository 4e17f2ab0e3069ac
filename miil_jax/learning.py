"""How the planner learns: one value for every study, simulated or real (docs/model.md, section 4).

After every push the planner re-estimates ``Params`` by EM (Algorithm 1, line 3). The choices that
section III-D of the paper leaves open are gathered here as one small, hashable value:

    learning = Learning()                               # the documented default
    learning = ML_RESTART                               # the paper read literally
    learning = Learning(warm_start=True)                # the default, each refit warm
    state = planner.init(K, learning.start())           # EM's first start
    state = planner.update(state, v, moved, learning=learning)

``Learning`` holds Python scalars only, so it is a static argument (a constant of the compiled
step, like a prior's pseudo-counts) and travels in JSON (``as_dict``/``from_dict``): summary.json,
the live log and a sweep's cells record it whole.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from miil_jax import em
from miil_jax.model import Params

__all__ = ["ML_RESTART", "PRIORS", "Learning"]

# The priors on every binomial parameter (theta[h, c] and pi) as Beta pseudo-counts (a, b):
#   ml           maximum likelihood, no pseudo-counts (the paper, section III-D)
#   laplace      Beta(2, 2) on every theta and on pi: the MAP estimate is (k + 1) / (n + 2), Laplace's
#                rule of succession, which no handful of counts drives to 0 or 1; symmetric in the
#                labels, so its mode is EM's label-symmetric fixed point
#   directional  em.DIRECTIONAL (the default): Beta(2, 4) on theta[0], Beta(4, 2) on theta[1],
#                Beta(1.5, 1.5) on pi: the label convention of docs/model.md, section 1 (segments of
#                one object move together) on every theta, besides no handful of counts at 0 or 1
PRIORS = ("ml", "laplace", "directional")


class Learning(NamedTuple):
    """The learning configuration: prior, first start, warm or restarted, iterations, tolerance,
    method and the M-step's rules (``em.fit``'s arguments, docs/model.md, section 4).

    Attributes:
      prior: one of ``PRIORS``.
      prior_strength: pseudo-counts above 1 scaled by this (``a = 1 + s (a0 - 1)``; 1 is the
        prior itself, 0 flat, i.e. maximum likelihood).
      init_theta: EM's first start ``theta[0, 0], theta[0, 1], theta[1, 0], theta[1, 1]`` (h = 0
        different objects, 1 same; c = 0 one of the pair pushed, 1 neither), the estimate before any
        push.
      init_pi: EM's first start of ``pi = P(same object)``.
      warm_start: start each refit from the previous estimate (True) or restart it from the first
        start after every push (False).
      iterations: the most EM steps of one refit.
      tol: a refit stops when no parameter moved by more than this in one EM step.
      method: ``em.METHODS``: ``"plain"`` EM or ``"squarem"``.
      pi_update: ``em.PI_UPDATES``: ``pi`` from every edge (``"all"``, the paper) or from the
        edges with data (``"observed"``: the same fixed points, reached without the drag of the
        edges no push has touched).
      labels: ``em.LABEL_RULES``: ``"relabel"`` keeps ``theta[1, 0] >= theta[0, 0]`` by swapping the
        labels; ``"none"`` (the default) leaves them to the prior: under the directional prior a swap
        is not a symmetry of the posterior, and EM without it never lowers the posterior.
    """

    prior: str = "directional"
    prior_strength: float = 1.0
    init_theta: tuple[float, float, float, float] = (0.1, 0.3, 0.9, 0.6)
    init_pi: float = 0.2
    warm_start: bool = False
    iterations: int = 1000
    tol: float = 2e-5
    method: str = "squarem"
    pi_update: str = "observed"
    labels: str = "none"

    def beta_prior(self, dtype=jnp.float32) -> em.BetaPrior | None:
        """The ``em.BetaPrior`` in ``dtype`` (None for maximum likelihood, or a strength of 0,
        which is the same estimate)."""
        if self.prior == "ml" or self.prior_strength == 0:
            return None
        if self.prior == "laplace":
            theta_a = theta_b = np.full((2, 2), 2.0)
            pi_a = pi_b = 2.0
        else:
            theta_a, theta_b, pi_a, pi_b = em.DIRECTIONAL
        s = float(self.prior_strength)
        scaled = (1.0 + s * (np.asarray(x, np.float64) - 1.0) for x in (theta_a, theta_b, pi_a, pi_b))
        return em.BetaPrior(*(jnp.asarray(x, dtype) for x in scaled))

    def start(self, dtype=jnp.float32) -> Params:
        """EM's first start (the estimate before any push): ``init_theta`` as ``(2, 2)``, ``init_pi``."""
        theta = np.asarray(self.init_theta, np.float64).reshape(2, 2)
        return Params(jnp.asarray(theta, dtype), jnp.asarray(self.init_pi, dtype))

    def as_dict(self) -> dict:
        """A JSON-ready dict (``init_theta`` a list); ``Learning.from_dict`` reads it back."""
        out = self._asdict()
        out["init_theta"] = [float(x) for x in self.init_theta]
        return out

    @staticmethod
    def from_dict(d: dict) -> Learning:
        """The checked ``Learning`` of ``as_dict``'s dict; fields it lacks take their defaults."""
        if not isinstance(d, dict):
            raise ValueError(f"learning must be a table of Learning's fields; got {type(d).__name__}")
        unknown = sorted(set(d) - set(Learning._fields))
        if unknown:
            raise ValueError(f"learning has no field(s) {unknown}; its fields are {list(Learning._fields)}")
        d = dict(d)
        if isinstance(d.get("init_theta"), list):
            d["init_theta"] = tuple(d["init_theta"])
        return Learning.validated(Learning(**d))

    @staticmethod
    def validated(learning) -> Learning:
        """``learning`` checked, its numbers as Python floats and ints.

        Raises:
          ValueError: naming the field (``learning.prior`` ...) and what it must be.
        """
        return _validated(learning)


def _number(value, name: str, low: float, high: float, *, open_low=False, open_high=False) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise ValueError(f"learning.{name} must be a number; got {value!r}")
    v = float(value)
    bad_low = v <= low if open_low else v < low
    bad_high = v >= high if open_high else v > high
    if not math.isfinite(v) or bad_low or bad_high:
        lo, hi = "(" if open_low else "[", ")" if open_high else "]"
        raise ValueError(f"learning.{name} must lie in {lo}{low}, {high}{hi}; got {value!r}")
    return v


def _validated(learning) -> Learning:
    if not isinstance(learning, Learning):
        raise ValueError(f"learning must be a learning.Learning; got {type(learning).__name__}")
    choices = {"prior": PRIORS, "method": em.METHODS, "pi_update": em.PI_UPDATES, "labels": em.LABEL_RULES}
    for name, allowed in choices.items():
        if getattr(learning, name) not in allowed:
            raise ValueError(f"learning.{name} must be one of {allowed}; got {getattr(learning, name)!r}")
    strength = _number(learning.prior_strength, "prior_strength", 0.0, 1e6)
    theta = tuple(learning.init_theta) if isinstance(learning.init_theta, tuple | list) else ()
    if len(theta) != 4:
        raise ValueError(
            f"learning.init_theta must be 4 probabilities T00,T01,T10,T11; got {learning.init_theta!r}"
        )
    theta = tuple(_number(t, "init_theta", 0.0, 1.0) for t in theta)
    if not theta[2] > theta[0]:
        raise ValueError(
            "learning.init_theta: theta[1,0] must exceed theta[0,0] (the label convention: segments of "
            f"one object move together more often when one is pushed); got {learning.init_theta!r}"
        )
    if learning.prior == "ml" and strength != 1:
        raise ValueError(
            f"learning.prior_strength ({strength:g}) scales a prior's pseudo-counts: prior 'ml' (maximum "
            "likelihood) has no prior to scale"
        )
    pi = _number(learning.init_pi, "init_pi", 0.0, 1.0, open_low=True, open_high=True)
    if not isinstance(learning.warm_start, bool | np.bool_):
        raise ValueError(f"learning.warm_start must be True or False; got {learning.warm_start!r}")
    iterations = learning.iterations
    integer = isinstance(iterations, int | np.integer) and not isinstance(iterations, bool)
    if not integer or not 0 <= iterations <= 10**6:
        raise ValueError(f"learning.iterations must be an integer in [0, 1000000]; got {iterations!r}")
    tol = _number(learning.tol, "tol", 0.0, 1.0)
    return learning._replace(
        prior_strength=strength,
        init_theta=theta,
        init_pi=pi,
        warm_start=bool(learning.warm_start),
        iterations=int(iterations),
        tol=tol,
    )


# Maximum-likelihood EM restarted from model.default_params() (theta 0.25 / 0.75, pi 0.5) after every
# push, at most 100 plain steps to 1e-6, pi over every edge, the labels kept in order: the paper read
# literally, and the learning of every study and live session before 2026-12-24 (a live log without a
# learning record was made with it).
ML_RESTART = Learning(
    prior="ml", init_theta=(0.25, 0.25, 0.75, 0.75), init_pi=0.5, warm_start=False, iterations=100, tol=1e-6,
    method="plain", pi_update="all", labels="relabel",
)  # fmt: skip
