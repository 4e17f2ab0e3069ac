"""``miil bridge``: the simulated arm (``sims.physics.driver``) over rosbridge v2 (``hw.ros.server``).

    miil bridge [--host 127.0.0.1] [--port 9090] [--arm pa10|ur5e|PATH] [--seed 0] [--objects 4] [--speed 1]

``/joint_states`` carry the served arm's joint names (its description's, unless the ``[ros]``
table of ``--config`` names them). ``/tf`` carries the arm's tool at its joint state
(``base_frame -> tool0``) and ``/tf_static`` the wrist camera's mount (``tool0 -> camera_frame``),
the frames of the ``[ros]`` table: a client with ``camera_pose = "tf"`` finds the camera as it
would on a lab's arm, where the driver publishes the links and the hand-eye calibration the mount.

Anyone can then try the ROS path without a robot: ``miil live --robot ros --url
ws://127.0.0.1:9090`` drives it exactly as it would drive an arm with a ROS driver.
"""

from __future__ import annotations

import argparse

import numpy as np

__all__ = ["TOOL_FRAME", "add_sim_arguments", "main"]

TOOL_FRAME = "tool0"  # the tool link's tf frame (ur_robot_driver's name for the flange)


def add_sim_arguments(parser: argparse.ArgumentParser) -> None:
    """The simulated arm's options (the arm, its scene and clock)."""
    parser.add_argument(
        "--arm", default="pa10", help="the arm: pa10, ur5e, or a path to an arm's MJCF (docs/hw.md, 'Arms')"
    )
    parser.add_argument("--seed", type=int, default=0, help="the scene (the study's randomisation)")
    parser.add_argument("--objects", type=int, default=4, help="objects on the table")
    parser.add_argument("--speed", type=float, default=1.0, help="simulated seconds per second")


def _make_driver(args):
    from robots import description
    from sims.physics.driver import SimDriver

    if args.speed <= 0 or args.objects < 1:
        raise SystemExit("miil bridge: --speed must be > 0 and --objects >= 1")
    try:
        arm = description.load(args.arm)
    except ValueError as e:
        raise SystemExit(f"miil bridge: --arm: {e}") from e
    return SimDriver(args.seed, objects=args.objects, speed=args.speed, arm=arm)


def _make_transforms(args, driver):
    """``(transforms, static_transforms)`` of the simulated arm for ``/tf`` and ``/tf_static``."""
    import jax

    from robots import description, kinematics

    chain = description.arm_chain(driver.model)
    tool = jax.jit(lambda q: kinematics.tool_pose(chain, q))
    base, camera = args.ros_config.base_frame, args.ros_config.camera_frame

    def transforms(joints):  # (J,) -> the moving link at this joint state
        pos, rot = (np.asarray(a, np.float64) for a in tool(np.asarray(joints, np.float32)))
        m = np.eye(4)
        m[:3, :3], m[:3, 3] = rot, pos
        return [(base, TOOL_FRAME, m)]

    return transforms, [(TOOL_FRAME, camera, kinematics.camera_mount(chain))]


def main(argv: list[str]) -> int:
    from hw.ros import server

    return server.main(
        argv, make_driver=_make_driver, add_arguments=add_sim_arguments, make_transforms=_make_transforms
    )
