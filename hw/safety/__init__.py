"""The safety envelope: what a push may ask of the arm, checked before anything moves, and the
monitors that watch it while it moves. Three modules of one job each (NumPy and the standard
library only: importing the package never pulls in JAX or MuJoCo):

- ``limits``: ``Limits``, the envelope's numbers; ``default_limits(arm=...)`` (the joint ranges
  and speeds of the arm's description, ``robots.description``), ``limits_from_toml`` (the
  ``[safety]`` table), ``override``;
- ``rules``: ``check``, ``check_push``, ``check_plan``, ``check_motion`` and their answer
  ``Verdict``; ``RULES`` names every rule (the list and what each checks: ``hw.safety.rules``);
- ``monitors``: ``ForceFilter``, ``Watchdog``, ``Deadline`` and ``push_deadline``, pure update
  methods that ``hw.executor.Executor``'s watch loop feeds.

    limits = default_limits()                      # the PA-10's (robots/assets/pa10.xml), or Limits()
    limits = default_limits(arm="ur5e")           # another arm's joint ranges and speeds
    verdict = check(push, plan, limits)            # Verdict(ok, rule, reason)
    verdict.require()                              # raises SafetyViolation when not ok
"""

from hw.safety.limits import JOINT_MARGIN, Limits, default_limits, joint_ranges, limits_from_toml, override
from hw.safety.monitors import Deadline, ForceFilter, Watchdog, push_deadline
from hw.safety.rules import RULES, Verdict, check, check_motion, check_plan, check_push

__all__ = [
    "JOINT_MARGIN",
    "RULES",
    "Deadline",
    "ForceFilter",
    "Limits",
    "Verdict",
    "Watchdog",
    "check",
    "check_motion",
    "check_plan",
    "check_push",
    "default_limits",
    "joint_ranges",
    "limits_from_toml",
    "override",
    "push_deadline",
]
