"""Command-line options that more than one command offers, defined once."""

from __future__ import annotations

import argparse

from miil_jax import em
from miil_jax.learning import PRIORS, Learning

__all__ = [
    "ENGINES", "FLIP_MAX", "LEARNING_OPTIONS", "add_engine", "add_flip", "add_learning", "add_out",
    "add_success_weighted", "engine_of", "flip_probability", "learning_of", "learning_option",
]  # fmt: skip

# Every command's --flip lies in [0, FLIP_MAX]: at 0.5 an observed bit says nothing about the push;
# above it the bit is more often wrong than right, which is the same experiment with the observation
# inverted (the model would learn theta's columns swapped), not more noise. The loop itself
# (`sims.physics.loop`) accepts any probability in [0, 1]; the commands offer the meaningful half.
FLIP_MAX = 0.5


def flip_probability(text: str) -> float:
    """argparse type of ``--flip``: a float in ``[0, FLIP_MAX]``."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not 0.0 <= value <= FLIP_MAX:
        raise argparse.ArgumentTypeError(
            f"{value} is outside [0, {FLIP_MAX}] (above {FLIP_MAX} the observation is inverted, not noisier)"
        )
    return value


def add_flip(parser: argparse.ArgumentParser, default: float = 0.1, extra: str = "") -> None:
    """``--flip``: the probability that each observed movement bit is flipped, in [0, 0.5]."""
    parser.add_argument(
        "--flip",
        type=flip_probability,
        default=default,
        help=f"probability that each observed movement bit is flipped, in [0, {FLIP_MAX}] (at 0.5 the "
        f"observation is pure noise; above it, inverted){extra}",
    )


def add_out(parser: argparse.ArgumentParser, default: str) -> None:
    """``--out`` and ``--overwrite`` of a command that writes results (``studies.results.outputs``)."""
    parser.add_argument(
        "--out",
        default=default,
        help="output folder; written to a hidden folder beside it and renamed into place when complete",
    )
    parser.add_argument(
        "--overwrite", action="store_true", help="replace an existing non-empty --out (else refused)"
    )


def add_success_weighted(parser: argparse.ArgumentParser) -> None:
    """``--success-weighted`` (``planner.select(success_weighted=True)``)."""
    parser.add_argument(
        "--success-weighted",
        action="store_true",
        help="informed policy: weight each push's gain by its estimated chance of moving the segment",
    )


ENGINES = ("auto", "mujoco", "mjx")


def add_engine(parser: argparse.ArgumentParser) -> None:
    """``--engine`` and ``--workers`` of the commands that simulate physics."""
    parser.add_argument(
        "--engine", choices=ENGINES, default="auto",
        help="physics engine: mujoco (native MuJoCo on the CPU, in worker processes), mjx (MuJoCo MJX "
        "under JAX, for GPUs), auto (mjx where JAX has a GPU, else mujoco); the same scenes, push and "
        "camera either way (docs/physics.md)",
    )  # fmt: skip
    parser.add_argument(
        "--workers", type=int, default=0,
        help="native engine: worker processes stepping the scenes (0: one per core); results are the "
        "same for any number",
    )  # fmt: skip


def engine_of(args) -> str:
    """The engine ``--engine`` names (``auto`` resolved against JAX's backend)."""
    if args.engine != "auto":
        return args.engine
    import jax

    return "mjx" if jax.default_backend() != "cpu" else "mujoco"


# The options of add_learning (argparse dests), every one a field of miil_jax.learning.Learning but
# em_start (Learning.warm_start), em_iters (iterations), em_tol (tol) and em_method (method); warmup
# is the planner's (random pushes first), offered beside them by every command that plans.
LEARNING_OPTIONS = (
    "prior", "prior_strength", "init_theta", "init_pi", "em_start", "em_iters", "em_tol", "em_method",
    "pi_update", "labels", "warmup",
)  # fmt: skip


def _four_probabilities(text: str) -> tuple[float, float, float, float]:
    """``"a,b,c,d"`` -> four floats (``--init-theta``)."""
    try:
        values = tuple(float(x) for x in text.split(","))
    except ValueError:
        values = ()
    if len(values) != 4:
        raise argparse.ArgumentTypeError(f"expected four numbers T00,T01,T10,T11; got {text!r}")
    return values


def add_learning(parser: argparse.ArgumentParser, inherit: str | None = None) -> None:
    """The learning options (``miil_jax.learning.Learning``, docs/model.md, section 4) and
    ``--warmup``, the same in every command that plans: ``miil study`` (both simulations),
    ``miil live``, ``miil diagnose``'s replay and, by name, ``miil sweep``'s cells.

    With ``inherit`` (``miil diagnose``: ``"the study's"``) every option defaults to None, which
    ``learning_of(args, base)`` reads as ``base``'s value."""
    d = Learning()
    values = {
        "prior": d.prior, "prior_strength": f"{d.prior_strength:g}",
        "init_theta": ",".join(f"{x:g}" for x in d.init_theta), "init_pi": f"{d.init_pi:g}",
        "em_start": "warm" if d.warm_start else "restart", "em_iters": d.iterations, "em_tol": f"{d.tol:g}",
        "em_method": d.method, "pi_update": d.pi_update, "labels": d.labels, "warmup": 0,
    }  # fmt: skip

    def default(name):  # the option's default: Learning()'s field, or None under inherit
        return None if inherit else getattr(d, _FIELD.get(name, name))

    def said(name):
        return f"(default {inherit})" if inherit else f"(default {values[name]})"

    group = parser.add_argument_group(
        "learning", "how EM re-estimates the model after every push (docs/model.md, section 4)"
    )
    group.add_argument(
        "--prior", choices=PRIORS, default=default("prior"),
        help="Beta pseudo-counts on every theta and on pi: ml (none, maximum likelihood: the paper), "
        "laplace (Beta(2, 2): (k + 1) / (n + 2), Laplace's rule), directional (Beta(2, 4) on "
        "different-object theta, Beta(4, 2) on same-object theta, Beta(1.5, 1.5) on pi: the labels' "
        f"meaning as a prior) {said('prior')}",
    )  # fmt: skip
    group.add_argument(
        "--prior-strength", type=float, default=default("prior_strength"),
        help="scale of the prior's pseudo-counts above 1 (0: flat, 2: twice as strong) "
        f"{said('prior_strength')}",
    )  # fmt: skip
    group.add_argument(
        "--init-theta", type=_four_probabilities, default=default("init_theta"), metavar="T00,T01,T10,T11",
        help="EM's first start theta[h, c]: h = 0 different objects, 1 same object; c = 0 one of the "
        f"pair pushed, 1 neither {said('init_theta')}",
    )  # fmt: skip
    group.add_argument(
        "--init-pi", type=float, default=default("init_pi"),
        help=f"EM's first start of pi = P(same object) {said('init_pi')}",
    )  # fmt: skip
    group.add_argument(
        "--em-start", choices=("warm", "restart"),
        default=None if inherit else values["em_start"],
        help="warm: each refit starts from the previous estimate; restart: from the first start after "
        f"every push {said('em_start')}",
    )  # fmt: skip
    group.add_argument(
        "--em-iters", type=int, default=default("em_iters"),
        help=f"the most EM steps of one refit {said('em_iters')}",
    )  # fmt: skip
    group.add_argument(
        "--em-tol", type=float, default=default("em_tol"),
        help=f"a refit stops when no parameter moves by more than this in one step {said('em_tol')}",
    )  # fmt: skip
    group.add_argument(
        "--em-method", choices=em.METHODS, default=default("em_method"),
        help=f"plain EM or SQUAREM-accelerated EM {said('em_method')}",
    )  # fmt: skip
    group.add_argument(
        "--pi-update", choices=em.PI_UPDATES, default=default("pi_update"),
        help="pi's M-step: the mean posterior over all edges (the paper) or over the edges with data "
        f"(the same fixed points, reached faster) {said('pi_update')}",
    )  # fmt: skip
    group.add_argument(
        "--labels", choices=em.LABEL_RULES, default=default("labels"),
        help="relabel: keep theta[1,0] >= theta[0,0] by swapping the labels; none: leave them "
        f"{said('labels')}",
    )  # fmt: skip
    group.add_argument(
        "--warmup", type=int, default=None if inherit else 0,
        help=f"random pushes before the informed policy takes over (the paper's bootstrapping cure) "
        f"{said('warmup')}",
    )  # fmt: skip


# The Learning field of each option whose dest is not the field's name.
_FIELD = {"em_start": "warm_start", "em_iters": "iterations", "em_tol": "tol", "em_method": "method"}


def learning_option(learning: Learning, name: str):
    """The value of ``add_learning``'s option ``name`` that gives ``learning``'s field (``em_start``
    as "warm" or "restart", ``init_theta`` as a list), as a sweep's cells table shows it."""
    if name == "em_start":
        return "warm" if learning.warm_start else "restart"
    value = getattr(learning, _FIELD.get(name, name))
    return list(value) if name == "init_theta" else value


def learning_of(args: argparse.Namespace, base: Learning | None = None) -> Learning:
    """The checked ``Learning`` of ``add_learning``'s parsed options; an option left at None
    (``add_learning(inherit=...)``) takes ``base``'s value. ``ValueError`` names the field."""
    base = Learning() if base is None else base
    fields = base.as_dict()
    for name in LEARNING_OPTIONS:
        value = getattr(args, name, None)
        if value is None or name == "warmup":
            continue
        if name == "em_start":
            value = value == "warm"
        elif name == "init_theta":
            value = tuple(value)
        fields[_FIELD.get(name, name)] = value
    return Learning.from_dict(fields)
