"""The robot boundary: the interface between the planner and an arm, and its implementations.

``robots.interface`` (the ``Robot`` and ``Driver`` interfaces, their messages and errors, re-exported
here), ``hw.executor`` (``Executor``: a ``Robot`` from any ``Driver``), ``hw.safety`` (the envelope every
motion passes), ``hw.arm_motion`` (an arm's kinematics, ``robots.description``), ``hw.config`` (the live
system's config file), and the ROS path (the ``hw.ros`` package: the client ``RosDriver``, the
rosbridge server, their codec and ``RosConfig``); the simulated arm is ``sims.physics.driver``,
which ``hw`` never imports. Nothing here is traced; see docs/hw.md. The implementations need MuJoCo
or roslibpy, so import them by module (``from hw.executor import Executor``); this face loads only the
interface (NumPy).
"""

from robots.interface import (
    CommandTimeout,
    Driver,
    NotConnected,
    Plan,
    PointCloud,
    PushCommand,
    PushReport,
    PushStatus,
    Robot,
    RobotError,
    RobotState,
    SafetyViolation,
    StaleData,
)

__all__ = [
    "CommandTimeout",
    "Driver",
    "NotConnected",
    "Plan",
    "PointCloud",
    "PushCommand",
    "PushReport",
    "PushStatus",
    "Robot",
    "RobotError",
    "RobotState",
    "SafetyViolation",
    "StaleData",
]
