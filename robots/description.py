"""Arm descriptions: an arm's MJCF, joint names, limits, speed limits, rest posture and the kinematic
chain read from a compiled model, for any number of joints. NumPy and the standard library only
(MuJoCo is imported only to compile a model: `Arm.model`, `load_arm_model`): `sims` and `hw` both
build on it, neither on the other.

    arm = load("ur5e")                 # or "pa10", "panda", or a path to an MJCF file (KNOWN lists the names)
    arm.joint_names, arm.num_joints    # ('shoulder_pan_joint', ...), 6
    arm.lower, arm.upper               # (J,) rad, the MJCF's joint ranges
    arm.speed_limits, arm.rest_posture # (J,) rad/s and rad, the MJCF's custom numeric data
    model = arm.model()                # mujoco.MjModel of the arm alone
    index, chain = arm_index(model), arm_chain(model)   # what kinematics and the simulators need

Conventions of an arm's MJCF (docs/hw.md, "Arms"; `robots/assets/pa10.xml` and `ur5e.xml` follow
them):

- a body ``base`` (the robot base frame) and, below it, one body per arm joint down to a body
  ``tool``; the arm's joints are the hinge joints of the bodies on that path, in order (each body
  has at most one, at its origin, with an explicit ``range``); bodies without a joint may sit in
  between (their transforms are folded into the chain);
- on ``tool``: sites ``ft_site`` (the force-torque sensor), ``rod_tip`` and ``camera_site`` (the
  wrist camera, looking along the tool's z axis), the pushing rod's geom ``rod_geom``; a site
  ``flange`` on ``tool`` or on a body of the path after the last joint;
- sensors ``ft_force`` and ``ft_torque`` on ``ft_site``;
- one position actuator per arm joint, in joint order, before any other actuator;
- ``<custom><numeric name="arm_speed_limits" data="..."/>`` (rad/s, one per joint) and
  ``<numeric name="arm_rest_posture" data="..."/>`` (rad: the rod pointing down in front of the
  robot over the table; IK starts there and its null-space term pulls towards it);
- sections ``<asset>``, ``<default>`` and ``<worldbody>`` (the physics scene adds its table and
  objects there).

Every description is validated once, by `load` (and again by `Arm` itself, so an `Arm` built by hand
is held to the same rules): every number of the file (and of the files it includes) finite; each arm
joint's ``range`` two numbers, lower below upper, both within ``MAX_TURNS`` turns of zero
(``MAX_ANGLE`` rad); each speed limit in (0, ``MAX_JOINT_SPEED``] rad/s; every actuator's
``forcerange`` and joint's ``actuatorfrcrange`` within ``MAX_JOINT_EFFORT`` N m; the rest posture
inside the ranges; a file given by path must also compile in MuJoCo, with every limit in force
(no ``limited="false"`` on an arm joint, no ``<flag limit="disable"/>``, every arm joint's torque bounded
by a ``forcerange`` or ``actuatorfrcrange``). A file that breaks a rule is a
``ValueError`` naming the file, the joint (or element) and the attribute. The safety envelope
(`hw.safety.Limits`) holds its joint limits to the same bounds (`check_joint_bounds`), so no file and
no ``[safety]`` table can switch a joint check off.

`robots/assets/pa10.xml`: Mitsubishi PA-10 (7 joints) with a pushing rod, a force-torque sensor on
the flange and an RGB-D camera on the end effector (van Hoof et al., IROS 2012, Fig. 1).
`robots/assets/ur5e.xml`: Universal Robots UR5e (6 joints, from UR's published DH parameters) with
the same tool. `robots/assets/panda.xml`: Franka Emika Panda (7 joints, from Franka's published DH
parameters and limits, the masses of Gaz et al. 2019's identification) with the same tool.
"""

from __future__ import annotations

import math
import os
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

__all__ = [
    "ASSET",
    "ASSETS",
    "MAX_ANGLE",
    "MAX_JOINT_EFFORT",
    "MAX_JOINT_SPEED",
    "MAX_TURNS",
    "JOINT_NAMES",
    "KNOWN",
    "NUM_JOINTS",
    "PA10",
    "REST_POSTURE",
    "SPEED_LIMITS",
    "Arm",
    "ArmIndex",
    "Chain",
    "arm_chain",
    "arm_index",
    "check_joint_bounds",
    "joint_range",
    "load",
    "load_arm_model",
    "quat_to_mat",
]

ASSETS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "assets")
KNOWN = {
    "pa10": os.path.join(ASSETS, "pa10.xml"),
    "ur5e": os.path.join(ASSETS, "ur5e.xml"),
    "panda": os.path.join(ASSETS, "panda.xml"),
}
SITES = ("flange", "rod_tip", "camera_site", "ft_site")  # what the code looks for (module docstring)
SPEED_KEY, REST_KEY = "arm_speed_limits", "arm_rest_posture"  # the MJCF's <custom><numeric> names

# Physical bounds of an arm joint (module docstring), beyond which a number is a mistake, never an arm.
# A hinge's range: each end within MAX_TURNS turns of zero. Two turns: the widest real ranges are one
# turn each way (the UR5e's +-360 degrees); a range of +-177 "radians" (degrees under
# <compiler angle="radian">) is 28 turns.
MAX_TURNS = 2
MAX_ANGLE = 2 * math.pi * MAX_TURNS  # rad, about 12.6
# rad/s: above the fastest joints of industrial arms (of the order of 1,000 degrees/s, 17 rad/s; the
# PA-10's wrist 6.28, the UR5e's pi).
MAX_JOINT_SPEED = 30.0
# N m: a joint's torque (an actuator's forcerange, a joint's actuatorfrcrange); the largest industrial
# arms' base joints are of the order of 10^4 N m (the PA-10's 300, the UR5e's 150).
MAX_JOINT_EFFORT = 1e5
# Attributes that hold names, not numbers: a body may be called "inf" or "nan".
_NAME_ATTRIBUTES = frozenset(
    "name class childclass joint joint1 joint2 site site1 site2 body body1 body2 geom geom1 geom2 mesh "
    "material texture hfield tendon tendon1 tendon2 actuator objname refname target file prefix model "
    "cranksite slidersite jointinparent".split()
)


@dataclass(frozen=True, eq=False)
class Arm:
    """One arm's description (module docstring), read from its MJCF without MuJoCo.

    Arrays are read-only float arrays of shape (num_joints,).
    """

    name: str  # "pa10", "ur5e", "panda", or the file's stem
    asset: str  # absolute path of the MJCF
    joint_names: tuple[str, ...]
    lower: np.ndarray  # rad, the joints' ranges
    upper: np.ndarray
    speed_limits: np.ndarray  # rad/s
    rest_posture: np.ndarray  # rad

    def __post_init__(self):
        """Holds the joints to the module docstring's rules (``ValueError`` naming file, joint, attribute)."""
        names = tuple(self.joint_names)
        if not names or not all(isinstance(n, str) and n for n in names):
            _fail(self.asset, f"joint names must be non-empty strings; got {self.joint_names!r}")
        if len(set(names)) != len(names):
            _fail(self.asset, f"joint names repeat: {list(names)}")
        object.__setattr__(self, "joint_names", names)
        arrays = {}
        for field_name, what in (("lower", "range"), ("upper", "range"), ("speed_limits", SPEED_KEY),
                                 ("rest_posture", REST_KEY)):  # fmt: skip
            try:
                a = np.array(getattr(self, field_name), dtype=float)
            except (TypeError, ValueError):
                _fail(self.asset, f"{what} is not numbers: {getattr(self, field_name)!r}")
            if a.shape != (len(names),):
                _fail(self.asset, f"{what} has shape {a.shape} for {len(names)} joints")
            a.setflags(write=False)
            arrays[field_name] = a
            object.__setattr__(self, field_name, a)
        for j, name in enumerate(names):
            _check_range(self.asset, name, arrays["lower"][j], arrays["upper"][j])
        check_joint_bounds(arrays["speed_limits"], names, where=f"arm description {self.asset}: {SPEED_KEY}")
        rest, lower, upper = arrays["rest_posture"], arrays["lower"], arrays["upper"]
        for j, name in enumerate(names):
            if not (math.isfinite(rest[j]) and lower[j] <= rest[j] <= upper[j]):
                _fail(self.asset, f"{REST_KEY} is outside the joint ranges: joint {name!r} at {rest[j]:g} "
                                  f"rad, range [{lower[j]:g}, {upper[j]:g}] rad")  # fmt: skip

    @property
    def num_joints(self) -> int:
        """J, the arm's joints."""
        return len(self.joint_names)

    def model(self):
        """The arm alone as a compiled `mujoco.MjModel`."""
        import mujoco

        return mujoco.MjModel.from_xml_path(self.asset)

    def xml(self) -> str:
        """The MJCF text (the physics scene embeds it)."""
        with open(self.asset) as f:
            return f.read()


def _fail(path, why):
    raise ValueError(f"arm description {path}: {why} (conventions: robots/description.py, docs/hw.md 'Arms')")


def _numbers(path, text, what):
    try:
        return [float(v) for v in text.split()]
    except (AttributeError, ValueError):
        _fail(path, f"{what} is not a list of numbers: {text!r}")


def _check_range(path, joint, lower, upper, unit_hint=""):
    """A hinge's range in rad: finite, lower < upper, each end within ``MAX_ANGLE`` of zero."""
    lo, hi = float(lower), float(upper)
    if not (math.isfinite(lo) and math.isfinite(hi)):
        _fail(path, f"joint {joint!r} range: not finite ({lo:g}, {hi:g} rad); a hinge needs finite limits")
    if lo >= hi:
        _fail(path, f"joint {joint!r} range: empty (lower {lo:g} rad is not below upper {hi:g} rad)")
    if max(abs(lo), abs(hi)) > MAX_ANGLE:
        _fail(path, f"joint {joint!r} range: [{lo:g}, {hi:g}] rad reaches past {MAX_TURNS} turns "
                    f"(|range| <= MAX_ANGLE = {MAX_ANGLE:.4g} rad){unit_hint}")  # fmt: skip


def joint_range(path, joint: str, text, scale: float = 1.0) -> tuple[float, float]:
    """A hinge's ``range`` attribute (``text``, in the file's units; ``scale`` rad per unit) as
    ``(lower, upper)`` rad, held to the module docstring's rules.

    Raises:
      ValueError: naming ``path``, the joint and the attribute: not two numbers, not finite, empty,
        or past ``MAX_TURNS`` turns.
    """
    if text is None:
        _fail(path, f"joint {joint!r} has no range (every arm joint needs an explicit range)")
    values = _numbers(path, text, f"joint {joint!r} range")
    if len(values) != 2:
        _fail(path, f"joint {joint!r} range={text!r}: {len(values)} number(s), expected 2 (lower upper)")
    finite = [abs(v) for v in values if math.isfinite(v)]
    degrees = scale == 1.0 and finite and MAX_ANGLE < max(finite) <= 360.0 * MAX_TURNS
    hint = ' under <compiler angle="radian">: are these degrees?' if degrees else ""
    lo, hi = values[0] * scale, values[1] * scale
    _check_range(path, joint, lo, hi, hint)
    return lo, hi


def check_joint_bounds(speed, names=None, *, where: str = "joint speed limits") -> None:
    """Joint speed limits ``(J,)`` rad/s: every one finite, > 0 and <= ``MAX_JOINT_SPEED``.

    Raises ``ValueError`` starting with ``where`` and naming the joint (``names``, or the index).
    """
    speed = np.asarray(speed, dtype=float).reshape(-1)
    for j, v in enumerate(speed):
        joint = repr(names[j]) if names is not None and j < len(names) else str(j)
        if not (math.isfinite(v) and 0.0 < v <= MAX_JOINT_SPEED):
            raise ValueError(f"{where}: joint {joint}: {v:g} rad/s is not in (0, MAX_JOINT_SPEED = "
                             f"{MAX_JOINT_SPEED:g}] rad/s (robots/description.py)")  # fmt: skip


def _element(node) -> str:
    name = node.get("name")
    return f"<{node.tag} name={name!r}>" if name is not None else f"<{node.tag}>"


def _check_numbers(path: str, root, seen: set) -> None:
    """Every number of the file finite, every effort within ``MAX_JOINT_EFFORT``; the same for each
    ``<include file>`` (relative to ``path``'s folder, as MuJoCo resolves it)."""
    for node in root.iter():
        for attr, text in node.attrib.items():
            if attr in _NAME_ATTRIBUTES:
                continue
            try:
                values = [float(v) for v in text.split()]
            except ValueError:
                continue  # a word (type="hinge", ...): no number
            if not all(math.isfinite(v) for v in values):
                if node.tag == "joint" and attr == "range":  # in the words of joint_range's rules
                    joint = node.get("name")
                    _fail(path, f"joint {joint!r} range: not finite (range={text!r} is not finite; a hinge "
                                "needs finite limits)")  # fmt: skip
                _fail(path, f"{_element(node)} {attr}={text!r} is not finite")
            if attr in ("forcerange", "actuatorfrcrange") and any(abs(v) > MAX_JOINT_EFFORT for v in values):
                _fail(path, f"{_element(node)} {attr}={text!r} is past MAX_JOINT_EFFORT = "
                            f"{MAX_JOINT_EFFORT:g} N m")  # fmt: skip
        if node.tag == "include":
            name = node.get("file")
            if not name:
                _fail(path, "<include> without a file")
            included = os.path.join(os.path.dirname(path), name)
            if not os.path.isfile(included):
                _fail(path, f"<include file={name!r}>: {included} does not exist")
            if included not in seen:
                seen.add(included)
                try:
                    _check_numbers(included, ET.parse(included).getroot(), seen)
                except ET.ParseError as e:
                    _fail(included, f"not valid XML: {e}")


def _compiles(path: str, joint_names: tuple[str, ...]) -> None:
    """MuJoCo compiles the file (when MuJoCo is installed), its refusal as one line, and applies the
    limits the file states (`_check_limits_on`)."""
    try:
        import mujoco
    except ImportError:
        return
    try:
        model = mujoco.MjModel.from_xml_path(path)
    except ValueError as e:
        _fail(path, f"MuJoCo refuses it: {' '.join(str(e).split())}")
    _check_limits_on(path, model, joint_names)


def _check_limits_on(path: str, model, joint_names: tuple[str, ...]) -> None:
    """The compiled model applies every limit of the arm: each arm joint's range is a hard limit
    (not switched off by ``limited="false"``, on the joint or its default class, nor by ``<option><flag
    limit="disable"/>``) and each arm joint's torque is bounded (the ``forcerange`` of every actuator
    driving it in force, not ``forcelimited="false"``, or the joint's ``actuatorfrcrange``)."""
    import mujoco

    if model.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_LIMIT:
        _fail(path, '<option><flag limit="disable"/> switches every joint limit off')
    for name in joint_names:
        j = model.joint(name).id
        if not model.jnt_limited[j]:
            _fail(path, f"joint {name!r}: limited='false' switches its range off in MuJoCo (an arm joint's "
                        "range must be a hard limit)")  # fmt: skip
        if model.jnt_actfrclimited[j]:
            continue
        for a in range(model.nu):
            on_joint = model.actuator_trntype[a] == mujoco.mjtTrn.mjTRN_JOINT
            if on_joint and model.actuator_trnid[a, 0] == j and not model.actuator_forcelimited[a]:
                actuator = f"<actuator name={model.actuator(a).name!r}> on joint {name!r}"
                why = "forcelimited='false', or no forcerange"
                _fail(path, f"{actuator} has no torque limit ({why}): give it a forcerange (or the joint an "
                            "actuatorfrcrange)")  # fmt: skip


def _read(path: str) -> Arm:
    """Parses an MJCF file by the conventions of the module docstring."""
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as e:
        _fail(path, f"not valid XML: {e}")
    except OSError as e:
        _fail(path, f"cannot be read: {e.strerror or e}")
    if root.tag == "robot":
        _fail(path, "a URDF; URDF has no sites, sensors or actuators for the tool: compile it to MJCF "
                    "(mujoco.MjModel.from_xml_path, then mujoco.mj_saveLastXML) and add the tool, "
                    "the actuators and the custom numerics")  # fmt: skip
    if root.tag != "mujoco":
        _fail(path, f"not an MJCF file (root element <{root.tag}>, expected <mujoco>)")
    _check_numbers(path, root, {path})
    compiler = root.find("compiler")
    angle = compiler.get("angle", "degree") if compiler is not None else "degree"
    if angle not in ("degree", "radian"):
        _fail(path, f"unknown <compiler angle={angle!r}>")
    scale = math.pi / 180.0 if angle == "degree" else 1.0
    parent = {child: node for node in root.iter() for child in node}
    bodies = {b.get("name"): b for b in root.iter("body")}
    for name in ("base", "tool"):
        if name not in bodies:
            _fail(path, f"no <body name={name!r}>")
    path_bodies, node = [], bodies["tool"]
    while node is not bodies["base"]:
        path_bodies.append(node)
        node = parent.get(node)
        if node is None or node.tag != "body":
            _fail(path, "body 'tool' is not below body 'base'")
    names, lower, upper = [], [], []
    for body in reversed(path_bodies):
        joints = [j for j in body if j.tag == "joint"] + [j for j in body if j.tag == "freejoint"]
        if len(joints) > 1:
            _fail(path, f"body {body.get('name')!r} has {len(joints)} joints (at most one per body)")
        if not joints:
            continue
        j = joints[0]
        if j.tag != "joint" or j.get("type", "hinge") != "hinge":
            _fail(path, f"joint {j.get('name')!r} is not a hinge (only hinge joints are supported)")
        if j.get("name") is None or j.get("range") is None:
            _fail(path, f"every arm joint needs a name and an explicit range (body {body.get('name')!r})")
        axis = _numbers(path, j.get("axis", "0 0 1"), f"joint {j.get('name')!r} axis")
        if len(axis) != 3 or math.hypot(*axis) < 1e-9:
            _fail(path, f"joint {j.get('name')!r} axis={j.get('axis')!r}: not a direction "
                        "(3 numbers, not all 0)")  # fmt: skip
        lo, hi = joint_range(path, j.get("name"), j.get("range"), scale)
        names.append(j.get("name"))
        lower.append(lo)
        upper.append(hi)
    if not names:
        _fail(path, "no hinge joint between body 'base' and body 'tool'")
    if len(set(names)) != len(names):
        _fail(path, f"arm joint names repeat: {names}")
    numeric = {n.get("name"): n.get("data") for n in root.iter("numeric")}
    arrays = {}
    for key, unit in ((SPEED_KEY, "rad/s"), (REST_KEY, "rad")):
        if key not in numeric:
            _fail(path, f"no <custom><numeric name={key!r}> ({len(names)} values, {unit})")
        arrays[key] = np.array(_numbers(path, numeric[key], key))
        if arrays[key].shape != (len(names),):
            _fail(path, f"{key} has {arrays[key].size} values for {len(names)} joints")
        if not np.all(np.isfinite(arrays[key])):
            _fail(path, f"{key} is not finite")
    lower, upper = np.array(lower), np.array(upper)
    speed, rest = arrays[SPEED_KEY], arrays[REST_KEY]  # held to the bounds by Arm itself
    sites = {s.get("name") for s in root.iter("site")}
    missing = [s for s in SITES if s not in sites]
    if missing:
        _fail(path, f"no site(s) {missing}")
    name = os.path.splitext(os.path.basename(path))[0]
    return Arm(
        name=name,
        asset=path,
        joint_names=tuple(names),
        lower=lower,
        upper=upper,
        speed_limits=speed,
        rest_posture=rest,
    )


_CACHE: dict[str, Arm] = {}


def load(name_or_path: str | Arm | os.PathLike) -> Arm:
    """The description of a known arm (`KNOWN`: ``"pa10"``, ``"ur5e"``, ``"panda"``) or of an MJCF file.

    An `Arm` is returned as it is. Raises ``ValueError`` naming the known arms for an unknown
    name or a missing file, and saying what is wrong with a file that breaks the conventions.
    """
    if isinstance(name_or_path, Arm):
        return name_or_path
    if not isinstance(name_or_path, str | os.PathLike):
        raise ValueError(
            f"an arm is a name ({', '.join(KNOWN)}) or a path to an MJCF file; got {name_or_path!r}"
        )
    text = os.fspath(name_or_path)
    key = text.lower()
    path = KNOWN.get(key)
    if path is None:
        if not (os.sep in text or text.endswith((".xml", ".mjcf", ".urdf"))):
            raise ValueError(f"unknown arm {text!r}; known: {', '.join(KNOWN)} (or a path to an MJCF file)")
        path = os.path.abspath(text)
        if os.path.isdir(path):
            raise ValueError(
                f"arm file {text!r} is a folder, not an MJCF file; known arms: {', '.join(KNOWN)}"
            )
        if not os.path.isfile(path):
            raise ValueError(f"arm file {text!r} does not exist; known arms: {', '.join(KNOWN)}")
    if path not in _CACHE:
        arm = _read(path)
        if path != KNOWN.get(key):  # the known assets are compiled by the tests; a user's file now
            _compiles(path, arm.joint_names)
        if path == KNOWN.get(key):
            arm = Arm(key, *(getattr(arm, f) for f in ("asset", "joint_names", "lower", "upper",
                                                        "speed_limits", "rest_posture")))  # fmt: skip
        _CACHE[path] = arm
    return _CACHE[path]


# The PA-10's description, and its numbers as module constants (what existed before arms were loaded
# by name; tests check that they equal pa10.xml's).
PA10 = load("pa10")
ASSET = PA10.asset
NUM_JOINTS = PA10.num_joints
JOINT_NAMES = PA10.joint_names
# Published PA-10 joint speed limits (rad/s); the trajectory generator scales motions to respect them.
SPEED_LIMITS = np.array([1.0, 1.0, 2.0, 2.0, 2.0, 6.28, 6.28])
# A posture with the rod pointing down in front of the robot (q2 + q4 + q6 = pi); IK starts here
# and its null-space term pulls towards it, which keeps the elbow up.
REST_POSTURE = np.array([0.0, 0.45, 0.0, 1.45, 0.0, 1.2416, 0.0])


def load_arm_model(arm: str | Arm = "pa10"):
    """Compiles an arm's MJCF (the arm alone; default the PA-10) as a `mujoco.MjModel`."""
    return load(arm).model()


class ArmIndex(NamedTuple):
    """Static indices of the arm in a compiled model (plain Python ints / numpy arrays); J joints."""

    qpos: np.ndarray  # (J,) qpos addresses of the arm's joints
    dof: np.ndarray  # (J,) dof addresses
    lower: np.ndarray  # (J,) joint lower limits, rad
    upper: np.ndarray  # (J,) joint upper limits, rad
    flange: int  # site ids
    rod_tip: int
    camera: int
    tool_body: int  # body carrying rod, F/T site and camera
    force_adr: int  # sensordata address of the 3 force components
    rod_geom: int
    rest: np.ndarray = np.zeros(0)  # (J,) rest posture, rad (custom numeric arm_rest_posture)
    speed_limits: np.ndarray = np.zeros(0)  # (J,) rad/s (custom numeric arm_speed_limits)

    @property
    def num_joints(self) -> int:
        """J, the arm's joints in the compiled model."""
        return len(self.qpos)


def _path_bodies(model) -> list[int]:
    """Body ids from below ``base`` down to ``tool`` (the chain's bodies), in order."""
    base, body = model.body("base").id, model.body("tool").id
    out = []
    while body != base:
        if body == 0:
            raise ValueError("body 'tool' is not below body 'base'")
        out.append(body)
        body = int(model.body_parentid[body])
    return out[::-1]


def _arm_joints(model) -> list[int]:
    """Joint ids of the arm: the hinge of every body of the chain that has one, in order."""
    import mujoco

    joints = []
    for b in _path_bodies(model):
        n, adr = int(model.body_jntnum[b]), int(model.body_jntadr[b])
        if n > 1:
            raise ValueError(f"body {model.body(b).name!r} has {n} joints (at most one per body)")
        if n == 1:
            if int(model.jnt_type[adr]) != int(mujoco.mjtJoint.mjJNT_HINGE):
                raise ValueError(f"joint {model.joint(adr).name!r} is not a hinge")
            if np.any(model.jnt_pos[adr] != 0):
                raise ValueError(f"joint {model.joint(adr).name!r} is not at its body's origin")
            joints.append(adr)
    return joints


def _numeric(model, key, n):
    try:
        data = np.array(model.numeric(key).data, float)
    except KeyError as e:
        raise ValueError(f"the model has no custom numeric {key!r} (robots/description.py)") from e
    if data.shape != (n,):
        raise ValueError(f"custom numeric {key!r} has {data.size} values for {n} joints")
    return data


def arm_index(model) -> ArmIndex:
    """Looks up the arm's joints, sites and sensors in a compiled MuJoCo model (the arm's or a scene's)."""
    joints = [model.joint(j) for j in _arm_joints(model)]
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
        rest=_numeric(model, REST_KEY, len(joints)),
        speed_limits=_numeric(model, SPEED_KEY, len(joints)),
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
    """The arm's kinematic chain read from a compiled model (numpy constants); J joints.

    Body k (k = 0..J-1: the body of joint k, then k = J: the tool) sits at `offsets[k]` with
    rotation `rotations[k]` in its parent's frame and turns about `axes[k]` by joint k (the tool
    has no joint). Bodies without a joint on the way are folded into the next entry.
    """

    base_pos: np.ndarray  # (3,)
    base_rot: np.ndarray  # (3, 3)
    offsets: np.ndarray  # (J + 1, 3)
    rotations: np.ndarray  # (J + 1, 3, 3)
    axes: np.ndarray  # (J, 3)
    sites: dict  # name -> (3,) position in the tool frame

    @property
    def num_joints(self) -> int:
        """J, the joints of the chain."""
        return len(self.axes)


def arm_chain(model) -> Chain:
    """Reads the arm's chain (link offsets, joint axes, tool sites) from a compiled MuJoCo model."""
    base = model.body("base")
    base_pos, base_rot = np.array(base.pos), quat_to_mat(np.array(base.quat))
    parent = int(model.body_parentid[base.id])
    while parent != 0:  # base below other bodies: fold them in
        b = model.body(parent)
        base_pos, base_rot = np.array(b.pos) + quat_to_mat(np.array(b.quat)) @ base_pos, (
            quat_to_mat(np.array(b.quat)) @ base_rot
        )
        parent = int(model.body_parentid[parent])
    joint_set = set(_arm_joints(model))
    offsets, rotations, axes = [], [], []
    pos, rot = None, None  # a pending fixed transform (bodies without a joint)
    path = _path_bodies(model)
    frames = {}  # body id -> (pos, rot) relative to the last jointed body's frame, for the sites
    for b in path:
        p, r = np.array(model.body_pos[b]), quat_to_mat(np.array(model.body_quat[b]))
        if pos is not None:
            p, r = pos + rot @ p, rot @ r
        n, adr = int(model.body_jntnum[b]), int(model.body_jntadr[b])
        if n == 1 and adr in joint_set:
            offsets.append(p)
            rotations.append(r)
            axes.append(np.array(model.jnt_axis[adr]))
            pos, rot = None, None
            frames = {b: (np.zeros(3), np.eye(3))}
        elif b == path[-1]:
            offsets.append(p)
            rotations.append(r)
            frames[b] = (p, r)
        else:
            pos, rot = p, r
            frames[b] = (p, r)
    tool_p, tool_r = frames[path[-1]]
    sites = {}
    for site in SITES:
        s = model.site(site)
        body = int(s.bodyid[0])
        if body not in frames:
            raise ValueError(f"site {site!r} is not on the tool or a body after the arm's last joint")
        bp, br = frames[body]
        # In the tool frame: R_tool^T (p - p_tool), with p the site in the last jointed body's frame.
        if body == path[-1]:
            pos_tool = np.array(s.pos)
        else:
            pos_tool = tool_r.T @ (bp + br @ np.array(s.pos) - tool_p)
        sites[site.removesuffix("_site")] = pos_tool
    return Chain(
        base_pos=base_pos,
        base_rot=base_rot,
        offsets=np.array(offsets),
        rotations=np.array(rotations),
        axes=np.array(axes),
        sites=sites,
    )
