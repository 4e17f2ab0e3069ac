"""The PA-10's description: its MJCF, joint names, limits, speed limits, rest posture and the
kinematic chain read from a compiled model. NumPy only (MuJoCo is imported only by
`load_arm_model`, to compile the MJCF): `sims` and `hw` both build on it, neither on the other.

`robots/assets/pa10.xml`: Mitsubishi PA-10 (7 joints) with a pushing rod, a force-torque sensor on
the flange and an RGB-D camera on the end effector (van Hoof et al., IROS 2012, Fig. 1).
"""

from __future__ import annotations

import os
from typing import NamedTuple

import numpy as np

__all__ = [
    "ASSET",
    "JOINT_NAMES",
    "NUM_JOINTS",
    "REST_POSTURE",
    "SPEED_LIMITS",
    "ArmIndex",
    "Chain",
    "arm_chain",
    "arm_index",
    "load_arm_model",
    "quat_to_mat",
]

ASSET = os.path.join(os.path.dirname(os.path.abspath(__file__)), "assets", "pa10.xml")
NUM_JOINTS = 7
JOINT_NAMES = tuple(f"joint{i}" for i in range(1, NUM_JOINTS + 1))
# Published PA-10 joint speed limits (rad/s); the trajectory generator scales motions to respect them.
SPEED_LIMITS = np.array([1.0, 1.0, 2.0, 2.0, 2.0, 6.28, 6.28])
# A posture with the rod pointing down in front of the robot (q2 + q4 + q6 = pi); IK starts here
# and its null-space term pulls towards it, which keeps the elbow up.
REST_POSTURE = np.array([0.0, 0.45, 0.0, 1.45, 0.0, 1.2416, 0.0])


def load_arm_model():
    """Compiles `robots/assets/pa10.xml` (the arm alone) as a `mujoco.MjModel`."""
    import mujoco

    return mujoco.MjModel.from_xml_path(ASSET)


class ArmIndex(NamedTuple):
    """Static indices of the arm in a compiled model (plain Python ints / numpy arrays)."""

    qpos: np.ndarray  # (7,) qpos addresses of joint1..joint7
    dof: np.ndarray  # (7,) dof addresses
    lower: np.ndarray  # (7,) joint lower limits, rad
    upper: np.ndarray  # (7,) joint upper limits, rad
    flange: int  # site ids
    rod_tip: int
    camera: int
    tool_body: int  # body carrying rod, F/T site and camera
    force_adr: int  # sensordata address of the 3 force components
    rod_geom: int


def arm_index(model) -> ArmIndex:
    """Looks up the arm's joints, sites and sensors in a compiled MuJoCo model."""
    joints = [model.joint(n) for n in JOINT_NAMES]
    force = model.sensor("ft_force")
    return ArmIndex(
        qpos=np.array([int(j.qposadr[0]) for j in joints]),
        dof=np.array([int(j.dofadr[0]) for j in joints]),
        lower=np.array([float(j.range[0]) for j in joints]),
        upper=np.array([float(j.range[1]) for j in joints]),
        flange=model.site("flange").id,
        rod_tip=model.site("rod_tip").id,
        camera=model.site("camera_site").id,
        tool_body=model.body("tool").id,
        force_adr=int(force.adr[0]),
        rod_geom=model.geom("rod_geom").id,
    )


def quat_to_mat(q):
    """(3, 3) rotation matrix of a unit quaternion (w, x, y, z)."""
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


class Chain(NamedTuple):
    """The arm's kinematic chain read from a compiled model (numpy constants).

    Body k (k = 0..7: link1..link7, then the tool) sits at `offsets[k]` with rotation `rotations[k]`
    in its parent's frame and turns about `axes[k]` by joint k (the tool has no joint).
    """

    base_pos: np.ndarray  # (3,)
    base_rot: np.ndarray  # (3, 3)
    offsets: np.ndarray  # (8, 3)
    rotations: np.ndarray  # (8, 3, 3)
    axes: np.ndarray  # (7, 3)
    sites: dict  # name -> (3,) position in the tool frame


def arm_chain(model) -> Chain:
    """Reads the arm's chain (link offsets, joint axes, tool sites) from a compiled MuJoCo model."""
    names = [f"link{i}" for i in range(1, NUM_JOINTS + 1)] + ["tool"]
    bodies = [model.body(n) for n in names]
    base = model.body("base")
    sites = {}
    for site in ("flange", "rod_tip", "camera_site", "ft_site"):
        s = model.site(site)
        pos = np.array(s.pos)
        if int(s.bodyid[0]) == bodies[6].id:  # on link7: express in the tool frame
            pos = pos - np.array(bodies[7].pos)
        sites[site.removesuffix("_site")] = pos
    return Chain(
        base_pos=np.array(base.pos),
        base_rot=quat_to_mat(np.array(base.quat)),
        offsets=np.array([b.pos for b in bodies]),
        rotations=np.array([quat_to_mat(np.array(b.quat)) for b in bodies]),
        axes=np.array([model.jnt_axis[model.joint(n).id] for n in JOINT_NAMES]),
        sites=sites,
    )
