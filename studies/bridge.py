"""``miil bridge``: the simulated arm (``sims.physics.driver``) over rosbridge v2 (``hw.ros.server``),
or any ``robots.interface.Driver`` through ``main(make_driver=...)``.

    miil bridge [--host 127.0.0.1] [--port 9090] [--arm pa10|ur5e|panda|PATH] [--seed 0] [--objects 4]
                [--speed 1]
                [--profile ur_robot_driver|franka_ros|PATH] [--config FILE] [--duration S]

``/joint_states`` carry the served arm's joint names (its description's, unless the ``[ros]``
table of ``--config`` or the ``--profile`` names them). ``/tf`` carries the arm's tool at its joint state
(``base_frame -> tool0``) and ``/tf_static`` the wrist camera's mount (``tool0 -> camera_frame``),
the frames of the ``[ros]`` table: a client with ``camera_pose = "tf"`` finds the camera as it
would on a lab's arm, where the driver publishes the links and the hand-eye calibration the mount.

Anyone can then try the ROS path without a robot: ``miil live --robot ros --url
ws://127.0.0.1:9090`` drives it exactly as it would drive an arm with a ROS driver.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import signal
import socket
import sys
import threading
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from hw.ros.settings import RosConfig

__all__ = ["TOOL_FRAME", "BridgeOptions", "add_sim_arguments", "build_parser", "check_address", "main"]

TOOL_FRAME = "tool0"  # the tool link's tf frame (ur_robot_driver's name for the flange)


def add_sim_arguments(parser: argparse.ArgumentParser) -> None:
    """The simulated arm's options (the arm, its scene and clock)."""
    parser.add_argument(
        "--arm",
        default="pa10",
        help="the arm: pa10, ur5e, panda, or a path to an arm's MJCF (docs/hw.md, 'Arms')",
    )
    parser.add_argument("--seed", type=int, default=0, help="the scene (the study's randomisation)")
    parser.add_argument("--objects", type=int, default=4, help="objects on the table")
    parser.add_argument("--speed", type=float, default=1.0, help="simulated seconds per second")


def _make_driver(args):
    from robots import description
    from sims.physics.driver import SimDriver

    if not (math.isfinite(args.speed) and args.speed > 0) or args.objects < 1:
        raise ValueError(
            f"--speed must be a finite number > 0 and --objects >= 1; got {args.speed}, {args.objects}"
        )
    try:
        arm = description.load(args.arm)  # every rule of an arm file, MuJoCo's compile included
    except ValueError as e:
        raise ValueError(f"--arm: {e}") from e
    return SimDriver(args.seed, objects=args.objects, speed=args.speed, arm=arm)


def _make_transforms(ros, driver):
    """``(transforms, static_transforms)`` of the simulated arm for ``/tf`` and ``/tf_static``, in
    the frames of ``ros`` (the ``RosConfig``)."""
    import jax

    from robots import description, kinematics

    chain = description.arm_chain(driver.model)
    tool = jax.jit(lambda q: kinematics.tool_pose(chain, q))
    base, camera = ros.base_frame, ros.camera_frame

    def transforms(joints):  # (J,) -> the moving link at this joint state
        pos, rot = (np.asarray(a, np.float64) for a in tool(np.asarray(joints, np.float32)))
        m = np.eye(4)
        m[:3, :3], m[:3, 3] = rot, pos
        return [(base, TOOL_FRAME, m)]

    return transforms, [(TOOL_FRAME, camera, kinematics.camera_mount(chain))]


def build_parser(add_arguments=add_sim_arguments) -> argparse.ArgumentParser:
    """The ``miil bridge`` argument parser: ``--host``, ``--port``, ``--config``, ``--profile``,
    ``--duration``, and whatever ``add_arguments(parser)`` adds (the driver's own options; by default
    the simulated arm's).
    """
    p = argparse.ArgumentParser(
        prog="miil bridge",
        description=(
            "Serve the simulated arm (or another driver) over the rosbridge v2 websocket protocol: "
            "/joint_states, /ft_sensor/wrench, /robot/protective_stop, /camera/depth/points out; "
            "/arm_controller/joint_trajectory and the FollowJointTrajectory action in; /tf and /tf_static; "
            "/robot/stop and /robot/recover services (or a --profile's names). "
            "Runs until interrupted (Ctrl-C: exit 130; SIGTERM: exit 143) or --duration ends (exit 0); "
            "the arm is stopped first."
        ),
    )
    p.add_argument(
        "--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1: this machine only)"
    )
    p.add_argument(
        "--port", type=int, default=None, help="port (default: [ros] port of --config, else 9090; 0: any)"
    )
    p.add_argument(
        "--config", default=None, help="TOML file; its [ros] table overrides names, rates and timeouts"
    )
    p.add_argument(
        "--profile",
        default=None,
        help="ROS driver profile to look like (ur_robot_driver, franka_ros, or a .toml path); "
        "--config's [ros] keys override it",
    )
    p.add_argument(
        "--duration",
        type=float,
        default=None,
        help="stop after this many seconds (default: run until interrupted)",
    )
    if add_arguments is not None:
        add_arguments(p)
    return p


@dataclasses.dataclass(frozen=True)
class BridgeOptions:
    """``miil bridge``'s options, frozen once in ``main`` from the parsed namespace."""

    host: str
    port: int  # --port, else [ros] port of --config (0: any free port)
    duration: float | None  # s, or None: until interrupted
    ros: RosConfig  # of --profile and --config (its [ros] over the profile's)
    joints_named: bool  # --profile or --config name the joints (a vendor driver's: served as such)
    parsed: argparse.Namespace  # every parsed option, the driver's own (add_arguments) among them

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> BridgeOptions:
        """The options of ``build_parser``'s namespace.

        Raises:
          OSError, ValueError: a missing or bad file, an unknown profile or key, a bad --duration.
        """
        from hw.config import load_config
        from hw.ros.settings import RosConfig, profile_table

        table = load_config(args.config)["ros"] if args.config else {}
        if args.profile:
            ros = RosConfig.from_profile(args.profile, overrides=table)
        else:
            ros = RosConfig.from_table(table)
        if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
            raise ValueError(f"--duration must be a finite number of seconds > 0; got {args.duration}")
        # A profile's names are the vendor driver's: served as such, for an arm of as many joints.
        named = "joint_names" in table or bool(args.profile and "joint_names" in profile_table(args.profile))
        port = ros.port if args.port is None else args.port
        return cls(args.host, port, args.duration, ros, named, args)


def check_address(host: str, port: int) -> None:
    """Whether ``miil bridge`` can listen on ``host:port``, asked of the OS before any work.

    Raises:
      ValueError: one line: a port outside 0..65535, a host that does not resolve, or an address
        that cannot be bound (in use, not this machine's).
    """
    if not 0 <= port <= 65535:
        raise ValueError(f"--port must be in 0..65535 (0: any free port); got {port}")
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
    except (OSError, UnicodeError) as e:
        raise ValueError(f"--host {host!r}: not an address of this machine ({_reason(e)})") from None
    family, kind, proto, _, address = infos[0]
    with socket.socket(family, kind, proto) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as the server binds (asyncio)
        try:
            s.bind(address)
        except OSError as e:
            raise ValueError(f"cannot listen on {host}:{port}: {_reason(e)}") from None


def _reason(e: BaseException) -> str:
    return " ".join(str(getattr(e, "strerror", None) or e).split())


def main(argv: list[str] | None = None, make_driver=_make_driver, make_transforms=_make_transforms,
         add_arguments=add_sim_arguments) -> int:  # fmt: skip
    """``miil bridge``: serve ``make_driver(args)`` until SIGINT/SIGTERM or ``--duration``; the arm is
    stopped (``driver.stop()``) before the server and the driver close. Returns 0 after
    ``--duration``, 130 after SIGINT, 143 after SIGTERM (a service manager's stop, ``docker stop``).

    By default the simulated arm of ``--arm``, ``--seed``, ``--objects`` and ``--speed`` with its /tf
    (module docstring). ``make_driver(args)`` builds another driver from the parsed arguments
    (``add_arguments`` may add its options); ``make_transforms(ros, driver)`` returns
    ``(transforms, static_transforms)`` for ``/tf`` and ``/tf_static`` in the frames of ``ros`` (the
    ``RosConfig`` of ``--profile`` and ``--config``), or is None for none. The options are frozen
    once (``BridgeOptions``). The driver is connected before serving and closed after.
    """
    from hw.ros.server import serve
    from robots.interface import NamedJoints

    parser = build_parser(add_arguments)
    try:
        o = BridgeOptions.from_args(parser.parse_args(argv))
        check_address(o.host, o.port)
    except (OSError, ValueError) as e:
        parser.error(str(e))
    done = threading.Event()
    received = []  # the signal that ended the bridge, if one did

    def on_signal(signum, frame):
        if not received:
            received.append(signum)
        done.set()

    previous = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, on_signal)
    try:
        driver = make_driver(o.parsed)
    except ValueError as e:  # a bad --arm (any rule of robots.description), --speed, --objects
        for sig, old in previous.items():
            signal.signal(sig, old)
        parser.error(" ".join(str(e).split()))
    config = o.ros
    # The served arm's joints (a driver that names them: robots.interface.NamedJoints), unless [ros] does.
    names = driver.joint_names if isinstance(driver, NamedJoints) else None
    if names is not None and o.joints_named and len(names) != len(config.joint_names):
        driver.close()
        parser.error(
            f"the served arm has {len(names)} joints ({', '.join(names)}); [ros] joint_names (of "
            f"--profile or --config) name {len(config.joint_names)}: pick the arm that fits (--arm)"
        )
    if names is not None and not o.joints_named:
        config = dataclasses.replace(config, joint_names=tuple(names))
    driver.connect()
    try:
        tf, static = make_transforms(o.ros, driver) if make_transforms is not None else (None, ())
        try:
            handle = serve(driver, o.host, o.port, config, transforms=tf, static_transforms=static)
        except (OSError, OverflowError) as e:  # taken since check_address asked
            print(f"{parser.prog}: error: cannot listen on {o.host}:{o.port}: {_reason(e)}", file=sys.stderr)
            return 1
        with handle:
            print(f"rosbridge v2 serving {type(driver).__name__} on {handle.url}", flush=True)
            done.wait(o.duration)
            stopped = _stop_arm(driver)  # before the clients go: the arm holds, whoever commanded it
    finally:
        driver.close()
        for sig, old in previous.items():
            signal.signal(sig, old)
    if received:
        word = "terminated (SIGTERM)" if received[0] == signal.SIGTERM else "interrupted"
        print(f"{parser.prog}: {word}; {stopped}", file=sys.stderr, flush=True)
        return 128 + received[0]
    return 0


def _stop_arm(driver) -> str:
    """Holds the served arm (``driver.stop()``) as the bridge ends; what happened, in words."""
    try:
        driver.stop()
    except Exception as e:  # noqa: BLE001 (the bridge ends either way; say why the stop failed)
        return f"stopping the arm failed: {type(e).__name__}: {e}"
    return "the arm was stopped"
