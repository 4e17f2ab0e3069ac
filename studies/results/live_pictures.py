"""What ``miil live`` shows: the error curve, a PNG per step, and a Rerun recording of the session."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from miil_jax import planner

__all__ = ["PALETTE", "Recorder", "most_likely_objects", "segment_colors", "write_curve", "write_step_png"]

PALETTE = np.array(  # matplotlib's tab10, for the recording
    [[31, 119, 180], [255, 127, 14], [44, 160, 44], [214, 39, 40], [148, 103, 189],
     [140, 86, 75], [227, 119, 194], [127, 127, 127], [188, 189, 34], [23, 190, 207]], np.uint8,
)  # fmt: skip


def most_likely_objects(q: np.ndarray) -> np.ndarray:
    """Objects as connected components of the edges with ``q > 0.5``."""
    k = q.shape[0]
    parent = list(range(k))

    def find(i):
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for i, j in zip(*np.nonzero(np.triu(q > 0.5, 1)), strict=True):
        parent[find(i)] = find(j)
    roots = [find(i) for i in range(k)]
    return np.unique(roots, return_inverse=True)[1]


def write_curve(out: Path, errors) -> None:
    """Writes ``OUT/errors.png``: the session's segmentation error after each step."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with open(out / "curves.csv", "w") as f:
        f.write("actions,error\n" + "".join(f"{a},{e:.8g}\n" for a, e in enumerate(errors)))
    fig, ax = plt.subplots(figsize=(5, 3.5))
    ax.plot(range(len(errors)), errors, "o-")
    ax.set_xlabel("actions")
    ax.set_ylabel("average error per edge")
    fig.tight_layout()
    fig.savefig(out / "errors.png", dpi=110)
    plt.close(fig)


def segment_colors(k: int) -> np.ndarray:
    """(k, 3) RGB in [0, 1], all different for k <= 60 (tab20, tab20b, tab20c), else evenly spaced hues."""
    import matplotlib

    if k <= 60:
        names = ("tab20", "tab20b", "tab20c")
        table = np.concatenate([matplotlib.colormaps[n](np.arange(20))[:, :3] for n in names])
        return table[:k]
    return matplotlib.colormaps["hsv"](np.arange(k) / k)[:, :3]


def write_step_png(path: Path, obs, ep, command, report, v, *, step=None, error=None, workspace=None) -> None:
    """The cloud by segment (each its own colour; the pushed one highlighted, the others faded),
    the push as an arrow, and the posterior; the title says the step, the push's outcome and the
    error. ``workspace`` ((x, y, z) lower, upper) fixes the axes, so steps compare at a glance.
    Without a ``command`` it is the first observation (step 0)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path.parent.mkdir(parents=True, exist_ok=True)
    pts = np.asarray(obs.cloud.points)
    ok = np.asarray(obs.cloud.valid)
    labels = np.asarray(ep.segmentation.labels)
    q = np.asarray(planner.posterior(ep.planner))
    colors = segment_colors(q.shape[0])
    fig, (a, b) = plt.subplots(1, 2, figsize=(9, 4))
    seen = ok & (labels >= 0)
    rgb = colors[np.maximum(labels, 0)]
    pushed = seen & (labels == v) if command is not None else np.zeros_like(seen)
    rest = seen & ~pushed
    a.scatter(pts[rest, 1], pts[rest, 0], c=rgb[rest], s=4, alpha=0.35 if pushed.any() else 1.0, linewidths=0)
    if pushed.any():
        a.scatter(pts[pushed, 1], pts[pushed, 0], c=rgb[pushed], s=10, edgecolors="black", linewidths=0.3)
    title = "step 0: first look" if step in (None, 0) and command is None else f"step {step}"
    if command is not None:
        c, u = np.asarray(command.contact), np.asarray(command.direction)
        head, tail = c + command.length * u, c - command.approach * u
        a.annotate("", xy=(head[1], head[0]), xytext=(tail[1], tail[0]),
                   arrowprops={"arrowstyle": "->", "lw": 2})  # fmt: skip
        title += f": pushed segment {v}, {report.status.value}" if report is not None else f": segment {v}"
    if error is not None:
        title += f"; error {error:.3f}"
    a.set_title(title, fontsize=9)
    a.set_xlabel("y (m)")
    a.set_ylabel("x (m)")
    if workspace is not None:
        lower, upper = workspace
        a.set_xlim(upper[1], lower[1])  # y to the left, as seen from the robot
        a.set_ylim(lower[0], upper[0])
    else:
        a.invert_xaxis()
    a.set_aspect("equal")
    im = b.imshow(q, vmin=0, vmax=1, cmap="viridis")
    b.set_title("p(same object)", fontsize=9)
    fig.colorbar(im, ax=b, fraction=0.046)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


class Recorder:
    """The session as a Rerun recording (``session.rrd``; a resumed session writes another file)."""

    def __init__(self, out: Path, resumed: int):
        import rerun as rr

        self.rr = rr
        name = "session.rrd" if not resumed else f"session-from-step-{resumed}.rrd"
        self.stream = rr.RecordingStream("miil_live")
        self.stream.save(str(out / name))

    def step(self, step, obs, ep, command, report, v):
        """Logs one step to the Rerun recording: the cloud, the segments, the push and its report."""
        rr, s = self.rr, self.stream
        s.set_time("step", sequence=step)
        pts = np.asarray(obs.cloud.points)
        ok = np.asarray(obs.cloud.valid)
        labels = np.asarray(ep.segmentation.labels)[ok]
        q = np.asarray(planner.posterior(ep.planner))
        objects = most_likely_objects(q)
        palette = PALETTE
        s.log("world/cloud/segments", rr.Points3D(pts[ok], colors=palette[labels % 10], radii=0.003))
        s.log(
            "world/cloud/objects",
            rr.Points3D(pts[ok], colors=palette[objects[np.maximum(labels, 0)] % 10], radii=0.003),
        )
        s.log("posterior", rr.Tensor(q))
        if command is not None:
            s.log("world/push", rr.Arrows3D(origins=[command.contact - 0.05 * command.direction],
                                            vectors=[0.11 * command.direction]))  # fmt: skip
            s.log("push/status", rr.TextLog(f"segment {v}: {report.status.value} {report.reason}"))
            for t, f in zip(report.times[: len(report.forces)], report.forces, strict=False):
                s.set_time("push_time", duration=float(t))
                s.log("push/force", rr.Scalars(float(f)))

    def close(self):
        """Flushes and closes the recording."""
        self.stream.flush()
