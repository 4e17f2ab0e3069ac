"""The end-effector RGB-D camera, by ray casting (`mjx.ray`, vmapped over pixels).

Camera frame: OpenCV convention (x right, y down, z along the optical axis). The camera sits on
the tool (`camera_site` in `robots/assets/pa10.xml`); its optical axis is the tool axis, its image
x axis the tool y axis. Only geom group 0 (the table and the objects) is visible: the arm's own
geoms are in groups 1 and 2, so a viewpoint needs only the camera pose (from the arm's forward
kinematics at an IK solution), not the arm moved inside the physics state.

Noise: depth noise grows with the square of the depth (structured-light sensors), random holes,
and no return beyond `max_depth` or where no geom is hit. Every ray's hit geom gives the
ground-truth object of its point (`sims.physics.scene.SceneInfo.geom_object`).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from robots import kinematics
from sims.physics._mjx import mjx

__all__ = [
    "VISIBLE_GROUPS",
    "CameraConfig",
    "Image",
    "image_from_hits",
    "pixel_rays",
    "render",
    "render_views",
    "views_from_hits",
    "world_rays",
]

VISIBLE_GROUPS = (1, 0, 0, 0, 0, 0)  # table and objects only


class CameraConfig(NamedTuple):
    """The simulated RGB-D camera: image size, field of view and sensor noise (static numbers)."""

    width: int = 160  # docs/perception.md, "The camera": chosen by the perception benchmark
    height: int = 120
    fovy: float = 58.0  # degrees (vertical field of view, as the MJCF camera)
    depth_noise: float = 0.003  # m of depth standard deviation at 1 m (scales with depth^2)
    hole_fraction: float = 0.03  # fraction of pixels with no return
    color_noise: float = 0.02  # standard deviation of each colour channel
    max_depth: float = 2.0  # m


class Image(NamedTuple):
    """One RGB-D frame; P = height * width pixels, row-major."""

    points: jax.Array  # (P, 3) camera-frame points, metres (NaN where invalid)
    colors: jax.Array  # (P, 3) sRGB in [0, 1]
    valid: jax.Array  # (P,) bool: a depth return
    depth: jax.Array  # (H, W) depth along the optical axis, metres (0 where invalid)
    geom: jax.Array  # (P,) hit geom id, -1 for none
    object: jax.Array  # (P,) ground-truth object: 0 table, 1.. objects, -1 none or invalid


def pixel_rays(config: CameraConfig) -> np.ndarray:
    """(H * W, 3) unit ray directions in the camera frame, row-major from the top-left pixel."""
    if config.width < 1 or config.height < 1:
        raise ValueError(f"image size must be positive, got {config.width}x{config.height}")
    f = 0.5 * config.height / np.tan(np.deg2rad(config.fovy) / 2)
    u = np.arange(config.width) + 0.5 - config.width / 2
    v = np.arange(config.height) + 0.5 - config.height / 2
    uu, vv = np.meshgrid(u, v)
    rays = np.stack([uu / f, vv / f, np.ones_like(uu)], -1).reshape(-1, 3)
    return rays / np.linalg.norm(rays, axis=1, keepdims=True)


@kinematics.full_precision
def render(
    model: mjx.Model, data: mjx.Data, pose: jax.Array, key: jax.Array, geom_object, config: CameraConfig
):
    """Ray-casts one noisy RGB-D frame (`mjx.ray`, then `image_from_hits`).

    Args:
      model, data: MJX model and data with current geom poses (`data.geom_xpos`, `geom_xmat`).
      pose: (4, 4) world-from-camera transform (`camera_pose`).
      key: PRNG key for the noise.
      geom_object: (ngeom,) int, object of each geom (`SceneInfo.geom_object`).
      config: CameraConfig (static).

    Returns:
      Image.
    """
    rays_world = world_rays(pose, config)
    origin = pose[:3, 3]
    dist, geom = jax.vmap(lambda v: mjx.ray(model, data, origin, v, geomgroup=VISIBLE_GROUPS))(rays_world)
    return image_from_hits(
        dist=dist, geom=geom, geom_rgba=model.geom_rgba, key=key, geom_object=geom_object, config=config
    )


def world_rays(pose: jax.Array, config: CameraConfig):
    """(P, 3) world directions of every pixel's ray from the camera at `pose` (4, 4)."""
    return jnp.asarray(pixel_rays(config), pose.dtype) @ pose[:3, :3].T


def image_from_hits(dist, geom, geom_rgba, key, geom_object, config: CameraConfig) -> Image:
    """The noisy RGB-D frame of ray hits: `dist` (P,) along each pixel's unit ray and `geom` (P,)
    the geom hit (-1: none). The sensor model of both engines (MJX's `mjx.ray`, native MuJoCo's
    `mj_multiRay`): depth noise growing with depth squared, holes, colour noise, a range limit."""
    rays_cam = jnp.asarray(pixel_rays(config), dist.dtype)
    k_depth, k_hole, k_color = jax.random.split(key, 3)
    hit = geom >= 0
    depth = dist * rays_cam[:, 2]
    noisy = depth + config.depth_noise * depth**2 * jax.random.normal(k_depth, depth.shape, depth.dtype)
    holes = jax.random.uniform(k_hole, depth.shape) < config.hole_fraction
    valid = hit & ~holes & (depth > 0) & (depth < config.max_depth)
    points = rays_cam * (noisy / rays_cam[:, 2])[:, None]
    points = jnp.where(valid[:, None], points, jnp.nan)
    rgb = jnp.asarray(geom_rgba)[jnp.maximum(geom, 0), :3]
    rgb = jnp.clip(rgb + config.color_noise * jax.random.normal(k_color, rgb.shape, rgb.dtype), 0.0, 1.0)
    rgb = jnp.where(valid[:, None], rgb, 0.0)
    obj = jnp.where(valid, jnp.asarray(geom_object)[jnp.maximum(geom, 0)], -1)
    return Image(
        points=points,
        colors=rgb,
        valid=valid,
        depth=jnp.where(valid, noisy, 0.0).reshape(config.height, config.width),
        geom=jnp.where(hit, geom, -1),
        object=obj,
    )


@kinematics.full_precision
def render_views(model, data, poses, key, geom_object, config: CameraConfig) -> Image:
    """`render` for each of V poses (V, 4, 4); every field gets a leading V axis."""
    keys = jax.random.split(key, poses.shape[0])
    return jax.vmap(
        lambda p, k: render(model=model, data=data, pose=p, key=k, geom_object=geom_object, config=config)
    )(poses, keys)


def views_from_hits(dist, geom, geom_rgba, key, geom_object, config: CameraConfig) -> Image:
    """`image_from_hits` for each of V views' hits `dist`, `geom` (V, P), the key split per view as
    `render_views` splits it; every field gets a leading V axis."""
    keys = jax.random.split(key, dist.shape[0])
    return jax.vmap(
        lambda d, g, k: image_from_hits(
            dist=d, geom=g, geom_rgba=geom_rgba, key=k, geom_object=geom_object, config=config
        )
    )(dist, geom, keys)
