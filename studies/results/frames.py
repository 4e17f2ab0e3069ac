"""Top-down PNG frames of one trial: segment centres coloured by segment, ringed by true object, and
the push."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from studies.results import outputs

__all__ = ["write_frames"]


def write_frames(out: Path, frames, count: int) -> list[str]:
    """Top-down PNGs of segment centres (coloured by segment, ringed by true object) and the push."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = []
    cmap = plt.get_cmap("tab20")
    for a, f in enumerate(frames[: count + 1]):
        fig, ax = plt.subplots(figsize=(4, 4))
        c, ok = f["centers"], f["valid"]
        ax.scatter(
            c[ok, 1],
            c[ok, 0],
            c=[cmap(i % 20) for i in np.where(ok)[0]],
            s=60,
            edgecolors=[plt.get_cmap("Set1")(g % 9) for g in f["g"][ok]],
            linewidths=2,
        )
        if f["moved"] is not None:
            m = f["moved"] & ok
            ax.scatter(c[m, 1], c[m, 0], marker="x", c="k", s=30, label="moved")
            if m.any():
                ax.legend(loc="lower left", fontsize=7)
        if f["action"] is not None:
            p, u = f["action"][:3], f["action"][3:]
            head = (p[1] + 0.08 * u[1], p[0] + 0.08 * u[0])
            tail = (p[1] - 0.05 * u[1], p[0] - 0.05 * u[0])
            # Not clipped (an annotation whose head is outside the axes is not drawn) and inside
            # the limits.
            ax.annotate(
                "", xy=head, xytext=tail, annotation_clip=False,
                arrowprops={"arrowstyle": "->", "lw": 2, "color": "k"},
            )  # fmt: skip
            ax.update_datalim([head, tail])
            ax.autoscale_view()
        ax.set_xlabel("y (m)")
        ax.set_ylabel("x (m)")
        ax.set_aspect("equal")
        ax.invert_xaxis()
        ax.set_title(f"after {a} actions" if a else "initial segments", fontsize=9)
        name = f"frame_{a:02d}.png"
        fig.tight_layout()
        with outputs.atomic_path(Path(out) / name) as tmp:
            fig.savefig(tmp)
        plt.close(fig)
        names.append(name)
    return names
