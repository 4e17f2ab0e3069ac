"""Figures of a sweep, read from its DuckDB file and written next to it (matplotlib, Agg).

- ``heatmap.png``: informed's advantage over two axes: the error ratio informed / random after
  ``action`` actions (below 1: informed is better), and the random actions needed to reach the
  error of ``informed`` informed actions (more is better for informed). Cells that share the two
  axes' values (other axes) are averaged, and the title says over what. In a replicated sweep
  (``[sweep] seeds``) each square is pooled over the seeds: the mean over seeds of each seed's
  value, with the standard deviation between seeds under it; a hatched square is one whose sign
  differs between seeds (the ratio above 1 on some seeds and below on others; random needing more
  than ``informed`` actions on some and fewer on others), said in the figure's legend.
- ``curves.png`` (``curves-2.png``, ... beyond 36 panels): every cell's mean error per edge
  against actions, both policies, with the standard error; in a replicated sweep one panel per
  setting, the mean over its seeds with the standard deviation between them.

The ``[figures]`` table of the configuration may set ``x``, ``y`` (axes; default the first two),
``action`` (default 15, or the last action if fewer) and ``informed`` (default 13, likewise).
"""

from __future__ import annotations

import json
import math
import textwrap
from collections import Counter
from pathlib import Path

import duckdb
import numpy as np

__all__ = ["CURVES_PER_PAGE", "make_figures", "pool_square"]

CURVES_PER_PAGE = 36


def _label(value) -> str:
    if isinstance(value, list | tuple):
        return ",".join(f"{v:g}" for v in value)
    if isinstance(value, float):
        return f"{value:g}"
    return str(value)


def _order(value):
    return (
        (0, value) if isinstance(value, int | float) and not isinstance(value, bool) else (1, _label(value))
    )


def _quote(name: str) -> str:
    return '"' + name.replace('"', '""') + '"'


def _values(rows, axis) -> list[str]:
    """The labels of an axis's values, in the values' order."""
    first = {}
    for r in rows:
        first.setdefault(_label(r[axis]), r[axis])
    return sorted(first, key=lambda label: _order(first[label]))


def _sd(values) -> float:
    return float(np.std(values, ddof=1)) if len(values) > 1 else np.nan


def pool_square(here: list[dict], informed: int) -> dict:
    """One heatmap square from its cells (``ratio``, ``match``, ``replicate`` each): per seed
    (replicate) the mean over its cells, then the mean and standard deviation over seeds, whether
    some cell never matched, and whether the sign differs between seeds (of ``ratio - 1``; of
    ``match - informed``, a seed with a cell that never matched counting as above)."""
    seeds: dict = {}
    for r in here:
        seeds.setdefault(r.get("replicate", 0), []).append(r)
    ratios, matches, above = [], [], []
    never = False
    for cells in seeds.values():
        finite = [r["ratio"] for r in cells if r["ratio"] is not None and np.isfinite(r["ratio"])]
        if finite:
            ratios.append(float(np.mean(finite)))
        found = [r["match"] for r in cells if r["match"] is not None]
        missed = len(found) < len(cells)
        never |= missed
        if found:
            matches.append(float(np.mean(found)))
        above.append(math.inf if missed or not found else float(np.mean(found)) - informed)
    return {
        "ratio": float(np.mean(ratios)) if ratios else np.nan,
        "ratio_sd": _sd(ratios),
        "match": float(np.mean(matches)) if matches else np.nan,
        "match_sd": _sd(matches),
        "never": never,
        "ratio_flips": any(v > 1 for v in ratios) and any(v < 1 for v in ratios),
        "match_flips": any(v > 0 for v in above) and any(v < 0 for v in above),
        "seeds": len(seeds),
    }


def _heatmap(rows, x, y, others, at, informed, actions, path: Path, seeds: int = 1):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import TwoSlopeNorm
    from matplotlib.patches import Patch, Rectangle

    xs, ys = _values(rows, x), _values(rows, y)
    grid = {k: np.full((len(ys), len(xs)), np.nan) for k in ("ratio", "ratio_sd", "match", "match_sd")}
    flags = {k: np.zeros((len(ys), len(xs)), bool) for k in ("never", "ratio_flips", "match_flips")}
    for j, yv in enumerate(ys):
        for i, xv in enumerate(xs):
            here = [r for r in rows if _label(r[x]) == xv and _label(r[y]) == yv]
            if not here:
                continue
            square = pool_square(here, informed)
            for k in grid:
                grid[k][j, i] = square[k]
            for k in flags:
                flags[k][j, i] = square[k]
    ratio, match, never = grid["ratio"], grid["match"], flags["never"]
    size = (max(8.0, 2.2 * len(xs) + 3), max(3.2, 0.6 * len(ys) + 2))
    fig, axes = plt.subplots(1, 2, figsize=size, dpi=120)
    finite = ratio[np.isfinite(ratio)]
    with np.errstate(divide="ignore"):  # a ratio of 0 (informed error 0) saturates the colours
        span = max(1e-3, float(np.max(np.abs(np.log(finite)))) if finite.size else 0.1)
    span = min(span, math.log(4.0))  # ratios beyond 1/4 and 4 share the end colours
    norm = TwoSlopeNorm(vcenter=1.0, vmin=math.exp(-span), vmax=math.exp(span))
    panels = [
        (
            axes[0],
            ratio,
            "RdBu_r",
            norm,
            f"error ratio informed / random after {at} actions",
            "{:.2f}",
            "ratio",
        ),
        (axes[1], match, "viridis", None, f"random actions to reach {informed} informed", "{:.1f}", "match"),
    ]
    for ax, data, cmap, nrm, title, fmt, name in panels:
        image = ax.imshow(np.ma.masked_invalid(data), cmap=cmap, norm=nrm, aspect="auto", origin="lower")
        ax.set_facecolor("0.85")
        fig.colorbar(image, ax=ax, shrink=0.85)
        ax.set_xticks(range(len(xs)), xs, rotation=45 if max(map(len, xs)) > 5 else 0, fontsize=8)
        ax.set_yticks(range(len(ys)), ys, fontsize=8)
        ax.set_xlabel(x)
        ax.set_ylabel(y)
        ax.set_title(title, fontsize=9)
        for j in range(len(ys)):
            for i in range(len(xs)):
                if flags[f"{name}_flips"][j, i]:
                    ax.add_patch(
                        Rectangle((i - 0.5, j - 0.5), 1, 1, fill=False, hatch="///", edgecolor="0.35", lw=0)
                    )
                if np.isfinite(data[j, i]):
                    text = fmt.format(data[j, i]) + ("+" if data is match and never[j, i] else "")
                    spread = grid[f"{name}_sd"][j, i]
                    if np.isfinite(spread):
                        text += "\n±" + fmt.format(spread)
                elif data is match and never[j, i]:
                    text = f">{actions}"
                else:
                    continue
                shade = image.cmap(image.norm(data[j, i])) if np.isfinite(data[j, i]) else (1, 1, 1, 1)
                dark = 0.299 * shade[0] + 0.587 * shade[1] + 0.114 * shade[2] < 0.5
                ax.text(i, j, text, ha="center", va="center", fontsize=7, color="w" if dark else "k")
    over = ([f"{seeds} seeds"] if seeds > 1 else []) + list(others)
    note = f"; mean over {', '.join(over)}" if over else ""
    fig.suptitle(f"informed vs random over {x} and {y}{note}", fontsize=10)
    if seeds > 1:
        label = (
            f"hatched: the sign differs between seeds (ratio above 1 on some, below on others; random\n"
            f"needs more than {informed} on some, fewer on others); under each value, ± the sd between seeds"
        )
        hatch = Patch(facecolor="none", edgecolor="0.35", hatch="///", label=label)
        fig.legend(handles=[hatch], loc="lower center", fontsize=7, frameon=False)
        fig.tight_layout(rect=(0, 0.1, 1, 1))
    else:
        fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def _varying(cells, axes) -> list[str]:
    """The axes whose values differ between the cells."""
    return [a for a in axes if len({_label(c[a]) for c in cells}) > 1]


def _curves(con, cells, axes, out: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import LogFormatter

    class _Short(LogFormatter):
        """matplotlib's choice of which log ticks to label, written as 0.04 rather than 4e-02."""

        def __call__(self, x, pos=None):
            return f"{x:.2g}" if super().__call__(x, pos) else ""

    seeds = max(Counter(c["setting_id"] for c in cells).values())
    axes = _varying(cells, [a for a in axes if a != "seed"] if seeds > 1 else axes)
    panels: dict = {}  # one per setting (a cell where the sweep is not replicated)
    for cell in cells:
        panels.setdefault(cell["setting_id"] if seeds > 1 else cell["cell_id"], []).append(cell)

    data = {}
    for cell_id, policy, action, mean, stderr in con.execute(
        "SELECT cell_id, policy, action, mean, stderr FROM curves ORDER BY cell_id, policy, action"
    ).fetchall():
        data.setdefault((cell_id, policy), []).append((action, mean, stderr))
    paths = []
    styles = {"informed": "tab:blue", "random": "tab:red"}
    panels = list(panels.items())
    pages = [panels[i : i + CURVES_PER_PAGE] for i in range(0, len(panels), CURVES_PER_PAGE)]
    for page_index, page in enumerate(pages):
        ncols = min(6, math.ceil(math.sqrt(len(page))))
        nrows = math.ceil(len(page) / ncols)
        fig, grid = plt.subplots(nrows, ncols, figsize=(2.6 * ncols, 2.2 * nrows), dpi=110, squeeze=False)
        for ax in grid.flat[len(page) :]:
            ax.axis("off")
        for ax, (panel_id, members) in zip(grid.flat, page, strict=False):
            cell = members[0]
            lowest = []  # the lines' smallest positive value: a band reaching zero is cut below it
            for policy, color in styles.items():
                tables = []
                for member in members:
                    points = data.get((member["cell_id"], policy), [])
                    if points:
                        tables.append(
                            np.array([[np.nan if v is None else v for v in point] for point in points], float)
                        )
                if not tables or len({t.shape for t in tables}) != 1:
                    continue
                a, m, s = tables[0].T
                if len(members) > 1:  # the mean over seeds, and the sd between them
                    means = np.stack([t[:, 1] for t in tables])
                    m = means.mean(axis=0)
                    s = means.std(axis=0, ddof=1) if len(tables) > 1 else np.zeros_like(m)
                ax.plot(a, m, color=color, lw=1, label=policy)
                ax.fill_between(a, np.maximum(m - s, 1e-12), m + s, color=color, alpha=0.25, lw=0)
                lowest += [float(np.min(m[m > 0]))] if np.any(m > 0) else []
            ax.set_yscale("log")
            if lowest:
                ax.set_ylim(bottom=min(lowest) / 3)
            ax.yaxis.set_major_formatter(_Short(labelOnlyBase=False))
            ax.yaxis.set_minor_formatter(_Short(labelOnlyBase=False, minor_thresholds=(1, 0.4)))
            ax.grid(True, which="both", alpha=0.3)
            label = ", ".join(f"{name}={_label(cell[name])}" for name in axes)
            name = f"setting {panel_id} ({len(members)} seeds)" if seeds > 1 else f"#{panel_id}"
            ax.set_title(textwrap.fill(f"{name} {label}", 48), fontsize=6)
            ax.tick_params(which="both", labelsize=6)
        grid.flat[0].legend(fontsize=6)
        fig.supxlabel("number of actions", fontsize=8)
        spread = "mean over seeds ± sd between seeds" if seeds > 1 else "mean ± standard error"
        fig.supylabel(f"average error per edge ({spread})", fontsize=8)
        fig.tight_layout()
        path = out / ("curves.png" if page_index == 0 else f"curves-{page_index + 1}.png")
        fig.savefig(path)
        plt.close(fig)
        paths.append(path)
    return paths


def make_figures(db_path, out, options: dict | None = None) -> list[Path]:
    """Writes the heatmap and the curves of the DB's committed cells to ``out``; returns the paths
    (none while no cell is committed)."""
    options = dict(options or {})
    out = Path(out)
    con = duckdb.connect(str(db_path), read_only=True)
    try:
        axes = json.loads(con.execute("SELECT axes FROM sweep").fetchone()[0])
        own = [r[0] for r in con.execute("DESCRIBE cells").fetchall()]
        # Schema version 1 (before replicates): every cell is its own setting.
        ids = "setting_id, replicate" if "setting_id" in own else "cell_id AS setting_id, 0 AS replicate"
        columns = ", ".join(["cell_id", ids, *map(_quote, axes)])
        names = ["cell_id", "setting_id", "replicate", *axes]
        query = f"SELECT {columns} FROM cells ORDER BY cell_id"
        cells = [dict(zip(names, r, strict=True)) for r in con.execute(query).fetchall()]
        if not cells:
            return []
        seeds = max(Counter(c["setting_id"] for c in cells).values())
        pooled = [a for a in axes if a != "seed"] if seeds > 1 else axes  # a setting's axes
        fallback = "setting_id" if seeds > 1 else "cell_id"
        actions = con.execute("SELECT max(action) FROM curves").fetchone()[0]
        at = min(int(options.get("action", 15)), actions)
        informed = min(int(options.get("informed", 13)), actions)
        x = options.get("x", pooled[0] if pooled else fallback)
        y = options.get("y", next((a for a in pooled if a != x), fallback if x != fallback else None))
        paths = []
        if at >= 1 and y is not None:
            stats = con.execute(
                """SELECT c.cell_id, i.mean / nullif(r.mean, 0), m.random_to_match
                FROM cells c
                JOIN curves i ON i.cell_id = c.cell_id AND i.policy = 'informed' AND i.action = ?
                JOIN curves r ON r.cell_id = c.cell_id AND r.policy = 'random' AND r.action = ?
                LEFT JOIN tests m ON m.cell_id = c.cell_id AND m.kind = 'equal' AND m.informed_actions = ?
                ORDER BY c.cell_id""",
                [at, at, informed],
            ).fetchall()
            by_id = {cell_id: (ratio, match) for cell_id, ratio, match in stats}
            rows = [{**c, "ratio": by_id[c["cell_id"]][0], "match": by_id[c["cell_id"]][1]} for c in cells]
            bins = {}
            for r in rows:
                bins.setdefault((_label(r[x]), _label(r[y])), []).append(r)
            others = [a for a in pooled if a not in (x, y) and any(_varying(b, [a]) for b in bins.values())]
            path = out / "heatmap.png"
            _heatmap(rows, x, y, others, at, informed, actions, path, seeds=seeds)
            paths.append(path)
        paths += _curves(con, cells, axes, out)
        return paths
    finally:
        con.close()
