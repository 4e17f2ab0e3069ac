"""Scenes: an arm (the PA-10 unless told otherwise), a table and `objects` multi-part objects,
randomised per scene from a key.

The model structure (which bodies, geoms and joints exist) depends only on the number of objects,
so every scene of a batch shares one compiled model. Randomisation changes positions, yaw,
sizes, colours, friction and masses: fields of `mjx.Model` / `mjx.Data` that batch under `vmap`
(`SceneParams`, applied with `apply_params`). Sizes change by one uniform scale per object: part
sizes, part offsets, the hinge body's offset, centres of mass and bounding radii scale by s, masses
by s^3 and inertias by s^5 (times the mass factor), so the scaled object is the nominal one
magnified, still resting on the table with its parts touching. MJX builds box collision
geometry from `geom_size` at run time, so a batched `geom_size` is exact, not approximate.

Object kinds (cycled over the objects): a two-part stack, a three-part rigid object (box, lying
capsule, sphere on top), a single box, and a two-part object whose parts are joined by a soft
hinge (spring and damper about the vertical axis): the non-rigid kind.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from robots import description

__all__ = [
    "KINDS",
    "KIND_ORDER",
    "SLOT_SPACING",
    "TABLE_COLOR",
    "WORKSPACE_CENTER",
    "SceneInfo",
    "SceneParams",
    "apply_params",
    "make_scene",
    "randomize",
    "scene_xml",
    "slot_positions",
]

# Part: (geom type, size, position in the object frame, colour slot, child-of-hinge flag).
KINDS = {
    "stack": [
        ("box", (0.04, 0.03, 0.025), (0.0, 0.0, 0.025), 0),
        ("box", (0.025, 0.022, 0.022), (0.0, 0.0, 0.072), 1),
    ],
    "triple": [
        ("box", (0.032, 0.035, 0.03), (0.0, 0.0, 0.03), 0),
        ("capsule", (0.015, 0.028), (0.047, 0.0, 0.015), 1),  # lying along y, touching the box
        ("sphere", (0.022,), (0.0, 0.0, 0.082), 2),
    ],
    "single": [("box", (0.03, 0.045, 0.04), (0.0, 0.0, 0.04), 0)],
    "hinged": [
        ("box", (0.04, 0.025, 0.02), (-0.042, 0.0, 0.02), 0),
        ("box", (0.04, 0.025, 0.02), (0.042, 0.0, 0.02), 1),  # on a child body, hinged at x = 0
    ],
}
KIND_ORDER = ("stack", "triple", "single", "hinged")
SLOT_SPACING = (0.16, 0.18)
WORKSPACE_CENTER = (0.6, 0.0)
TABLE_COLOR = (0.55, 0.52, 0.48, 1.0)


class SceneInfo(NamedTuple):
    """Static (numpy) facts about a compiled scene model."""

    num_objects: int
    kinds: tuple  # (objects,) kind names
    geom_object: np.ndarray  # (ngeom,) 0 table, 1..objects, -1 arm
    geom_part: np.ndarray  # (ngeom,) part index over the scene, -1 for table and arm
    part_body: np.ndarray  # (parts,) body id of each part
    part_object: np.ndarray  # (parts,) object (1-based) of each part
    object_qpos: np.ndarray  # (objects,) qpos address of each object's free joint
    object_dof: np.ndarray  # (objects,) dof address of each object's free joint
    object_bodies: np.ndarray  # (bodies,) ids of all object bodies (for mass randomisation)
    body_object: np.ndarray  # (bodies,) object (1-based) of each of `object_bodies`
    object_geoms: np.ndarray  # (geoms,) ids of all object geoms
    hinge_qpos: np.ndarray  # (hinges,) qpos addresses of the soft hinges
    hinge_dof: np.ndarray  # (hinges,) their dof addresses
    slots: np.ndarray  # (objects, 2) nominal xy of each placement slot
    table_geom: int
    arm: description.ArmIndex


def slot_positions(num_objects: int) -> np.ndarray:
    """Nominal xy positions of the objects: a tight grid in front of the arm, (objects, 2)."""
    cols = math.ceil(math.sqrt(num_objects))
    rows = math.ceil(num_objects / cols)
    xs = WORKSPACE_CENTER[0] + SLOT_SPACING[0] * (np.arange(rows) - (rows - 1) / 2)
    ys = WORKSPACE_CENTER[1] + SLOT_SPACING[1] * (np.arange(cols) - (cols - 1) / 2)
    grid = np.array([(x, y) for x in xs for y in ys])
    return grid[:num_objects]


def _geom_xml(name, kind, size, pos, extra=""):
    if kind == "capsule":
        r, half = size
        x, y, z = pos
        return (
            f'<geom name="{name}" type="capsule" size="{r}" fromto="{x} {y - half} {z} {x} {y + half} {z}"'
            f' class="object"{extra}/>'
        )
    size_s = " ".join(str(s) for s in size)
    pos_s = " ".join(str(p) for p in pos)
    return f'<geom name="{name}" type="{kind}" size="{size_s}" pos="{pos_s}" class="object"{extra}/>'


def scene_xml(num_objects: int, arm=None) -> str:
    """MJCF of the arm, the table and `num_objects` objects (structure only; see `randomize`).

    `arm`: a `robots.description.Arm`, a known name or a path to an arm's MJCF (default the PA-10);
    its MJCF needs `<asset>`, `<default>` and `<worldbody>` sections (the scene goes there)."""
    if not isinstance(num_objects, int) or num_objects < 1 or num_objects > 16:
        raise ValueError(f"objects must be an int in [1, 16], got {num_objects!r}")
    bodies = []
    for o in range(num_objects):
        kind = KIND_ORDER[o % len(KIND_ORDER)]
        parts = KINDS[kind]
        name = f"object{o + 1}"
        geoms = [_geom_xml(f"{name}_part{p + 1}", *part[:3]) for p, part in enumerate(parts)]
        if kind == "hinged":
            child = (
                f'<body name="{name}_b"><joint name="{name}_hinge" type="hinge" axis="0 0 1" range="-70 70"'
                f' stiffness="0.3" damping="0.02"/>{geoms[1]}</body>'
            )
            inner = geoms[0] + child
        else:
            inner = "".join(geoms)
        bodies.append(f'<body name="{name}" pos="0 0 0"><freejoint name="{name}_free"/>{inner}</body>')
    arm = description.load(arm if arm is not None else "pa10")
    xml = arm.xml()
    for tag in ("<default>", "</asset>", "<worldbody>", "</worldbody>"):
        if tag not in xml:
            raise ValueError(f"arm {arm.name} ({arm.asset}): no {tag} in its MJCF; the scene needs "
                             "<asset>, <default> and <worldbody> sections")  # fmt: skip
    defaults = (
        '<default class="object"><geom contype="1" conaffinity="1" group="0" condim="3"'
        ' friction="0.6 0.005 0.0001" material="object" solref="0.005 1"/></default>'
    )
    xml = xml.replace("<default>", "<default>" + defaults, 1)
    xml = xml.replace(
        "</asset>",
        '<material name="object" rgba="1 1 1 1"/><material name="table" rgba="1 1 1 1"/></asset>',
        1,
    )
    table = (
        '<light pos="0.6 0 2.0" dir="0 0 -1" directional="true"/>'
        '<geom name="table" type="plane" size="1.2 1.2 0.05" contype="1" conaffinity="0" group="0"'
        ' material="table" friction="0.5 0.005 0.0001"/>'
    )
    xml = xml.replace("<worldbody>", "<worldbody>" + table, 1)
    xml = xml.replace("</worldbody>", "".join(bodies) + "</worldbody>", 1)
    return xml


def make_scene(num_objects: int = 4, arm=None) -> tuple[mujoco.MjModel, SceneInfo]:
    """Compiles the scene model (with `arm`, default the PA-10: `scene_xml`) and its static `SceneInfo`."""
    model = mujoco.MjModel.from_xml_string(scene_xml(num_objects, arm))
    kinds = tuple(KIND_ORDER[o % len(KIND_ORDER)] for o in range(num_objects))
    geom_object = np.full(model.ngeom, -1, np.int32)
    geom_part = np.full(model.ngeom, -1, np.int32)
    table = model.geom("table").id
    geom_object[table] = 0
    part_body, part_object, object_geoms, object_bodies, body_object, hinges = [], [], [], [], [], []
    for o in range(num_objects):
        name = f"object{o + 1}"
        for p in range(len(KINDS[kinds[o]])):
            g = model.geom(f"{name}_part{p + 1}").id
            geom_object[g] = o + 1
            geom_part[g] = len(part_body)
            part_body.append(int(model.geom_bodyid[g]))
            part_object.append(o + 1)
            object_geoms.append(g)
        object_bodies.append(model.body(name).id)
        body_object.append(o + 1)
        if kinds[o] == "hinged":
            object_bodies.append(model.body(f"{name}_b").id)
            body_object.append(o + 1)
            hinge = model.joint(f"{name}_hinge")
            hinges.append((int(hinge.qposadr[0]), int(hinge.dofadr[0])))
    info = SceneInfo(
        num_objects=num_objects,
        kinds=kinds,
        geom_object=geom_object,
        geom_part=geom_part,
        part_body=np.array(part_body),
        part_object=np.array(part_object),
        object_qpos=np.array(
            [int(model.joint(f"object{o + 1}_free").qposadr[0]) for o in range(num_objects)]
        ),
        object_dof=np.array([int(model.joint(f"object{o + 1}_free").dofadr[0]) for o in range(num_objects)]),
        object_bodies=np.array(object_bodies),
        body_object=np.array(body_object),
        object_geoms=np.array(object_geoms),
        hinge_qpos=np.array([q for q, _ in hinges], dtype=np.int64),
        hinge_dof=np.array([d for _, d in hinges], dtype=np.int64),
        slots=slot_positions(num_objects),
        table_geom=table,
        arm=description.arm_index(model),
    )
    return model, info


class SceneParams(NamedTuple):
    """Per-scene randomised fields (a pytree; batch with vmap)."""

    geom_rgba: jax.Array  # (ngeom, 4)
    geom_friction: jax.Array  # (ngeom, 3)
    body_mass: jax.Array  # (nbody,)
    body_inertia: jax.Array  # (nbody, 3)
    geom_size: jax.Array  # (ngeom, 3)
    geom_pos: jax.Array  # (ngeom, 3) in the body frame
    geom_rbound: jax.Array  # (ngeom,)
    body_pos: jax.Array  # (nbody, 3) in the parent frame
    body_ipos: jax.Array  # (nbody, 3) centre of mass in the body frame
    # Fields MuJoCo's compiler derives from sizes and masses (the constraint solver's reference
    # weights, bounding boxes), scaled as the object is: without them a randomised scene keeps
    # the nominal scene's values, and its contacts are softer or stiffer than the MJCF says.
    body_invweight0: jax.Array  # (nbody, 2) translational and rotational inverse weight
    dof_invweight0: jax.Array  # (nv,)
    dof_M0: jax.Array  # (nv,) diagonal of the mass matrix at qpos0
    body_subtreemass: jax.Array  # (nbody,)
    geom_aabb: jax.Array  # (ngeom, 6) centre and half-sizes in the geom frame
    scale: jax.Array  # (objects,) the size factor of each object
    qpos: jax.Array  # (nq,) initial configuration: arm at rest posture, objects placed


def _hsv_to_rgb(h, s, v):
    k = (jnp.array([5.0, 3.0, 1.0]) + h * 6.0) % 6.0
    return v - v * s * jnp.clip(jnp.minimum(k, 4.0 - k), 0.0, 1.0)


def _yaw_quat(yaw):
    return jnp.stack([jnp.cos(yaw / 2), 0.0 * yaw, 0.0 * yaw, jnp.sin(yaw / 2)], axis=-1)


def randomize(
    key: jax.Array,
    model,
    info: SceneInfo,
    *,
    jitter=0.008,
    yaw_range=0.25,
    mass_range=(0.6, 1.6),
    friction_range=(0.4, 0.9),
    size_range=(0.85, 1.15),
) -> SceneParams:
    """Draws one scene: slot permutation, position jitter and yaw, sizes, colours, friction, masses.

    Args:
      key: PRNG key. model: the `mjx.Model` (or `mujoco.MjModel`) of `make_scene`.
      jitter: half-width (m) of the uniform xy jitter around each slot; yaw_range: half-width (rad).
      mass_range, friction_range, size_range: uniform ranges of each object's mass factor,
        sliding friction and size factor (size_range=(1, 1) keeps the nominal sizes).

    Returns:
      SceneParams; every part gets a colour whose hue differs from its object's other parts,
      so that colour segmentation splits objects into several segments.
    """
    n = info.num_objects
    for name, (lo, hi) in (("mass_range", mass_range), ("size_range", size_range)):
        if not 0 < lo <= hi:
            raise ValueError(f"{name} must satisfy 0 < low <= high, got {(lo, hi)}")
    k_perm, k_xy, k_yaw, k_hue, k_sv, k_fric, k_mass, k_size = jax.random.split(key, 8)
    qpos = _placement(k_perm, k_xy, k_yaw, model, info, jitter=jitter, yaw_range=yaw_range)
    rgba = _colors(k_hue, k_sv, model, info)

    friction = jnp.asarray(model.geom_friction, jnp.float32)
    mu = jax.random.uniform(k_fric, (n,), minval=friction_range[0], maxval=friction_range[1])
    friction = friction.at[info.object_geoms, 0].set(mu[info.part_object - 1])

    size = jax.random.uniform(k_size, (n,), minval=size_range[0], maxval=size_range[1])
    body_object = np.asarray(info.body_object)  # (object bodies,) 1-based object of each
    s_geom = jnp.ones(model.ngeom).at[info.object_geoms].set(size[info.part_object - 1])
    s_body = jnp.ones(model.nbody).at[info.object_bodies].set(size[body_object - 1])
    # A root body's position is set by its free joint; only the hinge child's offset scales.
    geom_size = jnp.asarray(model.geom_size, jnp.float32) * s_geom[:, None]
    geom_pos = jnp.asarray(model.geom_pos, jnp.float32) * s_geom[:, None]
    rbound = jnp.asarray(model.geom_rbound, jnp.float32) * s_geom
    body_pos = jnp.asarray(model.body_pos, jnp.float32) * s_body[:, None]
    body_ipos = jnp.asarray(model.body_ipos, jnp.float32) * s_body[:, None]

    factor = jax.random.uniform(k_mass, (n,), minval=mass_range[0], maxval=mass_range[1])
    m_body = jnp.ones(model.nbody).at[info.object_bodies].set(factor[body_object - 1])
    linear, angular = m_body * s_body**3, m_body * s_body**5  # how masses and inertias scale
    mass = jnp.asarray(model.body_mass, jnp.float32) * linear
    inertia = jnp.asarray(model.body_inertia, jnp.float32) * angular[:, None]
    # An object magnified by s with its density times f has the mass matrix D M D, D = sqrt(f s^3)
    # on its translations and sqrt(f s^5) on its rotations, so the derived weights scale exactly.
    invweight = jnp.asarray(model.body_invweight0, jnp.float32) / jnp.stack([linear, angular], -1)
    dof_scale = _dof_scale(info, model.nv, factor, size)
    dof_invweight = jnp.asarray(model.dof_invweight0, jnp.float32) / dof_scale
    dof_m0 = jnp.asarray(model.dof_M0, jnp.float32) * dof_scale
    subtree = mass
    for b in range(model.nbody - 1, 0, -1):  # children have larger ids than their parents
        subtree = subtree.at[int(model.body_parentid[b])].add(subtree[b])
    aabb = jnp.asarray(model.geom_aabb, jnp.float32) * s_geom[:, None]
    return SceneParams(
        geom_rgba=rgba,
        geom_friction=friction,
        body_mass=mass,
        body_inertia=inertia,
        geom_size=geom_size,
        geom_pos=geom_pos,
        geom_rbound=rbound,
        body_pos=body_pos,
        body_ipos=body_ipos,
        body_invweight0=invweight,
        dof_invweight0=dof_invweight,
        dof_M0=dof_m0,
        body_subtreemass=subtree,
        geom_aabb=aabb,
        scale=size,
        qpos=qpos,
    )


def _placement(k_perm, k_xy, k_yaw, model, info: SceneInfo, *, jitter, yaw_range):
    """(nq,) the initial configuration of `randomize`: the arm at its rest posture, the objects
    in permuted slots, jittered by up to `jitter` (m) and turned by up to `yaw_range` (rad)."""
    n = info.num_objects
    slots = jnp.asarray(info.slots, jnp.float32)[jax.random.permutation(k_perm, n)]
    xy = slots + jax.random.uniform(k_xy, (n, 2), minval=-jitter, maxval=jitter)
    yaw = jax.random.uniform(k_yaw, (n,), minval=-yaw_range, maxval=yaw_range)
    qpos = (
        jnp.asarray(model.qpos0, jnp.float32)
        .at[info.arm.qpos]
        .set(jnp.asarray(info.arm.rest, jnp.float32))
    )
    for o in range(n):
        a = int(info.object_qpos[o])
        qpos = qpos.at[a : a + 3].set(jnp.array([xy[o, 0], xy[o, 1], 5e-4]))
        qpos = qpos.at[a + 3 : a + 7].set(_yaw_quat(yaw[o]))
    return qpos


def _colors(k_hue, k_sv, model, info: SceneInfo):
    """(ngeom, 4) the geoms' colours of `randomize`: every part a hue of its own, offset from its
    object's base hue by its slot in the object's kind, and the table's colour."""
    parts = len(info.part_body)
    base_hue = jax.random.uniform(k_hue, (info.num_objects,))
    slot = np.array(
        [KINDS[info.kinds[info.part_object[p] - 1]][p - _first_part(info, p)][3] for p in range(parts)]
    )
    hue = (base_hue[info.part_object - 1] + slot / 3.0) % 1.0
    sv = jax.random.uniform(k_sv, (parts, 2), minval=0.65, maxval=0.95)
    rgb = jax.vmap(_hsv_to_rgb)(hue, sv[:, 0], sv[:, 1])
    rgba = jnp.asarray(model.geom_rgba, jnp.float32)
    rgba = rgba.at[info.object_geoms].set(jnp.concatenate([rgb, jnp.ones((parts, 1))], axis=1))
    return rgba.at[info.table_geom].set(jnp.asarray(TABLE_COLOR))


def _dof_scale(info: SceneInfo, nv: int, factor, size):
    """(nv,) how each degree of freedom's mass scales: f s^3 for an object's translations, f s^5
    for its rotations and its hinge, 1 for the arm."""
    out = jnp.ones(nv)
    for o in range(info.num_objects):
        a = int(info.object_dof[o])
        out = out.at[a : a + 3].set(factor[o] * size[o] ** 3)
        out = out.at[a + 3 : a + 6].set(factor[o] * size[o] ** 5)
    hinged = [o for o in range(info.num_objects) if info.kinds[o] == "hinged"]
    for o, dof in zip(hinged, info.hinge_dof, strict=True):
        out = out.at[int(dof)].set(factor[o] * size[o] ** 5)
    return out


def _first_part(info: SceneInfo, p: int) -> int:
    """Index of the first part of part p's object."""
    return int(np.argmax(info.part_object == info.part_object[p]))


def apply_params(model, params: SceneParams):
    """Returns the `mjx.Model` with the scene's randomised fields."""
    return model.replace(
        geom_rgba=params.geom_rgba,
        geom_friction=params.geom_friction,
        body_mass=params.body_mass,
        body_inertia=params.body_inertia,
        geom_size=params.geom_size,
        geom_pos=params.geom_pos,
        geom_rbound=params.geom_rbound,
        body_pos=params.body_pos,
        body_ipos=params.body_ipos,
        body_invweight0=params.body_invweight0,
        dof_invweight0=params.dof_invweight0,
        dof_M0=params.dof_M0,
        body_subtreemass=params.body_subtreemass,
        geom_aabb=params.geom_aabb,
    )
