"""``miil live``'s options: the parser's arguments, frozen once into ``LiveOptions``, and checked.

    parser = argparse.ArgumentParser(); add_arguments(parser)
    options = LiveOptions.from_args(parser.parse_args(argv))  # the one place argparse is read
    limits, cfg = check_options(options, config)              # ValueError naming the first bad one

Everything below the command (``studies.live_session``, the sinks) reads ``LiveOptions``, never
argparse's namespace.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import types
from collections.abc import Mapping
from pathlib import Path

from miil_jax import episode, planner
from miil_jax.learning import Learning
from miil_jax.perception import SIDE_AIM, Aim
from robots import description
from studies import options

__all__ = ["LiveOptions", "add_arguments", "check_options", "ros_table"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """``miil live``'s options on ``parser``."""
    parser.add_argument(
        "--robot",
        choices=("sim", "ros"),
        default="sim",
        help="the simulated arm in-process, or an arm over rosbridge",
    )
    parser.add_argument(
        "--arm",
        default="pa10",
        help="the arm's description: pa10, ur5e, panda, or a path to an arm's MJCF (docs/hw.md, 'Arms'); "
        "its joints, limits and kinematics (and with --robot sim, the simulated arm)",
    )
    parser.add_argument("--url", default="ws://127.0.0.1:9090", help="rosbridge websocket (with --robot ros)")
    parser.add_argument(
        "--config", type=Path, default=None, help="TOML file with [ros], [safety] and [live] tables"
    )
    parser.add_argument(
        "--profile",
        default=None,
        help="with --robot ros: the arm's ROS driver (ur_robot_driver, franka_ros, or a .toml path; "
        "docs/hw.md, 'Driver profiles'): its topic, action and service names; --config's [ros] keys "
        "override it",
    )
    parser.add_argument("--actions", type=int, default=10, help="pushes in the session")
    parser.add_argument("--segments", type=int, default=30, help="segments (K)")
    parser.add_argument("--policy", choices=planner.POLICIES, default="informed", help="how to choose pushes")
    parser.add_argument("--seed", type=int, default=0, help="tie-breaking and (sim) the scene")
    parser.add_argument("--objects", type=int, default=4, help="objects on the table (sim)")
    parser.add_argument("--speed", type=float, default=1.0, help="simulated seconds per second (sim)")
    parser.add_argument("--push-speed", type=float, default=0.05, help="rod speed along a push, m/s")
    parser.add_argument("--out", type=Path, default=Path("results/live"), help="output folder")
    parser.add_argument("--resume", action="store_true", help="continue the session logged in --out")
    parser.add_argument(
        "--reconnect-timeout", type=float, default=30.0,
        help="seconds to wait for a dropped link to the arm to come back (--robot ros)",
    )  # fmt: skip
    parser.add_argument("--no-rerun", action="store_true", help="no Rerun recording")
    parser.add_argument("--no-png", action="store_true", help="no PNG per step")
    options.add_success_weighted(parser)
    options.add_learning(parser)


@dataclasses.dataclass(frozen=True)
class LiveOptions:
    """``miil live``'s options as ``add_arguments`` parses them (its defaults are the parser's)."""

    robot: str = "sim"  # "sim" or "ros"
    arm: str = "pa10"  # a description's name or an MJCF path (robots.description.load)
    url: str = "ws://127.0.0.1:9090"
    config: Path | None = None  # the TOML file of [ros], [safety], [live]
    profile: str | None = None  # a ROS driver profile (--robot ros)
    actions: int = 10
    segments: int = 30
    policy: str = "informed"
    seed: int = 0
    objects: int = 4
    speed: float = 1.0  # simulated seconds per second
    push_speed: float = 0.05  # m/s
    out: Path = Path("results/live")
    resume: bool = False
    reconnect_timeout: float = 30.0  # s
    no_rerun: bool = False
    no_png: bool = False
    success_weighted: bool = False
    warmup: int = 0
    # The other options of `studies.options.add_learning`, as parsed (`learning` builds them).
    learning_options: Mapping = dataclasses.field(default_factory=lambda: types.MappingProxyType({}))

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> LiveOptions:
        """The options of a parsed namespace; an option the namespace lacks keeps its default."""
        given = vars(args)
        names = [f.name for f in dataclasses.fields(cls) if f.name != "learning_options"]
        learning = {n: given[n] for n in options.LEARNING_OPTIONS if n != "warmup" and n in given}
        return cls(
            **{n: given[n] for n in names if n in given},
            learning_options=types.MappingProxyType(learning),
        )

    def learning(self) -> Learning:
        """The checked ``Learning`` of the learning options (``ValueError`` names the field)."""
        return options.learning_of(argparse.Namespace(**self.learning_options))


def _finite(x) -> bool:
    return isinstance(x, int | float) and math.isfinite(x)


def check_options(o: LiveOptions, config: dict):
    """Every option and config table, before anything starts (no robot, no folder, no JAX):
    returns ``(limits, episode config)`` or raises ``ValueError`` naming the first bad one."""
    from hw import safety
    from hw.ros.settings import RosConfig

    if o.actions < 1:
        raise ValueError(f"--actions must be >= 1; got {o.actions}")
    if o.segments < 2:
        raise ValueError(f"--segments must be >= 2; got {o.segments}")
    if o.objects < 1:
        raise ValueError(f"--objects must be >= 1; got {o.objects}")
    if not (_finite(o.speed) and o.speed > 0):
        raise ValueError(f"--speed must be a finite number > 0; got {o.speed}")
    if not (_finite(o.push_speed) and o.push_speed > 0):
        raise ValueError(f"--push-speed must be a finite number of m/s > 0; got {o.push_speed}")
    if not (_finite(o.reconnect_timeout) and o.reconnect_timeout >= 0):
        raise ValueError(f"--reconnect-timeout must be finite seconds >= 0; got {o.reconnect_timeout}")
    if o.robot == "ros" and not str(o.url).startswith(("ws://", "wss://")):
        raise ValueError(f"--url must be a ws:// or wss:// address; got {o.url!r}")
    unknown = sorted(set(config) - {"ros", "safety", "live"})
    if unknown:
        raise ValueError(f"--config: unknown tables {unknown}")
    arm = description.load(o.arm)  # ValueError naming the known arms
    limits = safety.limits_from_toml(config.get("safety", {}), base=safety.default_limits(arm=arm))
    if o.push_speed > limits.max_cartesian_speed:
        raise ValueError(
            f"--push-speed {o.push_speed} m/s is above the safety envelope's max_cartesian_speed "
            f"{limits.max_cartesian_speed} m/s: every push would be rejected"
        )
    if o.profile is not None and o.robot != "ros":
        raise ValueError("--profile names a ROS driver: it needs --robot ros")
    RosConfig.from_table(ros_table(config, arm, o.profile))  # a bad [ros] table is named now
    live = dict(config.get("live", {}))
    unknown = sorted(set(live) - {"episode"})
    if unknown:
        raise ValueError(f"[live] has unknown keys {unknown}; known: ['episode']")
    return limits, _episode_config(o, live.get("episode", {}))


def _episode_config(o: LiveOptions, table: dict) -> episode.EpisodeConfig:
    """The ``EpisodeConfig`` of the options and ``[live.episode]`` (its keys over the options')."""
    learning = o.learning()  # ValueError naming the field
    episode_options = {"success_weighted": o.success_weighted, "warmup": o.warmup, **table}
    unknown = sorted(set(episode_options) - set(episode.EpisodeConfig._fields))
    if unknown:
        raise ValueError(f"[live.episode] has unknown keys {unknown}; known: {episode.EpisodeConfig._fields}")
    aim = episode_options.pop("aim", True)  # the study's aim (`SIDE_AIM`); false: centre and normal only
    if aim is True:
        aim = SIDE_AIM
    elif aim is False:
        aim = None
    elif isinstance(aim, dict):
        bad = sorted(set(aim) - set(Aim._fields))
        if bad:
            raise ValueError(f"[live.episode.aim] has unknown keys {bad}; known: {Aim._fields}")
        aim = SIDE_AIM._replace(**aim)  # the fields given, the kept aim's for the rest
    else:
        raise ValueError(f"[live.episode] aim must be true, false or a table of Aim's fields; got {aim!r}")
    learned = episode_options.pop("learning", {})  # [live.episode.learning]: fields over the options'
    if not isinstance(learned, dict):
        raise ValueError(f"[live.episode] learning must be a table of Learning's fields; got {learned!r}")
    try:
        learning = Learning.from_dict({**learning.as_dict(), **learned})
    except ValueError as e:
        raise ValueError(f"[live.episode.learning]: {e}") from None
    warmup = episode_options["warmup"]
    if isinstance(warmup, bool) or not isinstance(warmup, int) or warmup < 0:
        raise ValueError(f"--warmup must be an integer >= 0; got {warmup!r}")
    return episode.EpisodeConfig(segments=o.segments, aim=aim, learning=learning, **episode_options)


def ros_table(config: dict, arm, profile=None) -> dict:
    """The ``[ros]`` table over ``profile``'s (a driver profile's name or path, or None), with the
    arm's joint names unless one of the two names them (a vendor driver's names are its own).

    Raises:
      ValueError: an unknown profile or a bad profile file.
    """
    from hw.ros.settings import profile_table

    table = {**(profile_table(profile) if profile is not None else {}), **config.get("ros", {})}
    table.setdefault("joint_names", list(description.load(arm).joint_names))
    return table
