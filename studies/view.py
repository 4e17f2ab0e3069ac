"""Writes PNGs of a simulated scene: camera colour and depth, segments and true objects per view.

`miil view --objects 4 --segments 30 --seed 0 --out results/view` renders every viewpoint of the
study's loop from the end-effector camera (no viewer or OpenGL needed: ray casting), over-segments
the merged cloud and writes one row of images per viewpoint to `scene.png`.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import jax
import numpy as np

from miil_jax import episode
from sims.physics import camera, env, loop
from studies import options
from studies.results import outputs

__all__ = ["add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """``miil view``'s options on ``parser``."""
    parser.add_argument("--objects", type=int, default=4, help="objects in the scene")
    parser.add_argument("--segments", type=int, default=30, help="segments (K)")
    parser.add_argument("--seed", type=int, default=0, help="scene seed")
    parser.add_argument("--width", type=int, default=96, help="image width (pixels)")
    parser.add_argument("--height", type=int, default=72, help="image height (pixels)")
    options.add_out(parser, "results/view")


def run(args: argparse.Namespace) -> dict:
    """Renders one simulated scene and its segmentation to ``--out``/scene.png; returns the picture's
    path and the segment counts."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if args.width < 4 or args.height < 4:
        raise ValueError("--width and --height must be at least 4")
    if args.segments < 2 or args.objects < 1:
        raise ValueError("--segments must be at least 2 and --objects at least 1")
    env_cfg = env.default_config(objects=args.objects)  # checks the options before any work
    with outputs.output_dir(args.out, getattr(args, "overwrite", False)) as work:
        return _render(args, env_cfg, work, plt)


def _render(args, env_cfg, out: Path, plt) -> dict:
    env_obj = env.PushEnv(env_cfg)
    cfg = loop.LoopConfig(
        episode=episode.EpisodeConfig(segments=args.segments),
        camera=camera.CameraConfig(width=args.width, height=args.height),
    )
    init, _, _ = loop.make_loop(env_obj, cfg)
    outputs.phase("compile")
    carry, images, obs = jax.jit(lambda key: init(key, with_observation=True))(jax.random.key(args.seed))
    labels = np.asarray(carry.episode.segmentation.labels)
    row = np.asarray(obs.index).reshape(images.valid.shape)
    seg = np.where(row >= 0, labels[np.maximum(row, 0)], -1)
    shape = (args.height, args.width)
    views = images.valid.shape[0]
    fig, axes = plt.subplots(views, 4, figsize=(12, 2.6 * views), squeeze=False)
    cmap = plt.get_cmap("tab20")
    for v in range(views):
        rgb = np.asarray(images.colors[v]).reshape(*shape, 3)
        depth = np.asarray(images.depth[v])
        s = seg[v].reshape(shape)
        seg_rgb = np.where((s >= 0)[..., None], cmap(np.maximum(s, 0) % 20)[..., :3], 0.0)
        obj = np.asarray(images.object[v]).reshape(shape)
        panels = [(rgb, "colour"), (depth, "depth (m)"), (seg_rgb, "segments"), (obj, "true object")]
        for ax, (img, title) in zip(axes[v], panels, strict=True):
            ax.imshow(img, interpolation="nearest")
            ax.set_title(f"view {v}: {title}", fontsize=8)
            ax.axis("off")
    outputs.phase("write")
    fig.tight_layout()
    with outputs.atomic_path(out / "scene.png") as tmp:
        fig.savefig(tmp, dpi=100)
    plt.close(fig)
    info = {
        "png": str(Path(args.out) / "scene.png"),
        "segments_valid": int(np.asarray(carry.episode.segmentation.valid).sum()),
        "segments_evaluated": int(np.asarray(carry.evaluated).sum()),
    }
    print(info)
    return info
