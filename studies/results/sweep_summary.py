"""Per-cell and pooled summaries of a sweep's DB (``DIR/sweep.duckdb``, docs/sweeps.md).

A cell's t-test over its own trials understates how much its answer moves between seeds (issue 23:
rerun with other seeds, the paper's 6-vs-8 test of one study went from t = -5.16 on seed 0 to
-0.58, +0.07 and +1.06 on seeds 1-3), so a claim about the method stands on several seeds. A
replicated sweep (``[sweep] seeds`` or ``replicates``) runs every setting once per seed; ``pool``
gives each setting's numbers as the mean and the standard deviation between its seeds, and on how
many seeds a test holds.

Per cell (one seed of one setting; ``per_cell``):

- ``early``: informed minus random mean error, averaged over actions 1-3 (> 0: random ahead);
- ``t_8v6``, ``p_8v6``: the paper's paired t-test of 6 informed vs 8 random actions (t < 0: informed
  lower); it *holds* where t < 0 and p < 0.05;
- ``d_at``, ``t_at``, ``p_at``: informed minus random mean error after ``at`` actions (default 15),
  its paired t and p (holds likewise: t < 0, p < 0.05);
- ``r_match``: random actions needed to reach the mean error of ``informed`` informed ones
  (default 13; None: never within the actions run).

Pooled (one row per setting; ``pool``): for each of these, ``<name>_mean`` and ``<name>_sd`` (the
sample standard deviation between seeds, ddof = 1; None with fewer than two seeds), over the seeds
where the value is defined; ``seeds`` (replicates of the setting), ``holds_8v6`` and ``holds_at``
(seeds where the test holds), ``r_match_never`` (seeds where random never reaches it) and
``sign_flips`` (the quantities whose sign differs between seeds: ``t_8v6``, ``d_at``, and ``r_match``
for the sign of ``r_match - informed``, a seed that never matches counting as above).

DBs of schema version 1 (before replicates) are read too: every cell is its own setting. A physics
sweep's DB is read the same way; its headline test is each cell's ``ttest`` pair (the paper's 8 vs
6, scaled down below 8 actions: ``tests.random_actions`` says which), which ``t_8v6`` then is.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import duckdb

__all__ = [
    "METRICS",
    "SummaryError",
    "check_columns",
    "format_table",
    "mean_sd",
    "per_cell",
    "pool",
    "pooled_columns",
    "replicated",
    "sign_differs",
    "summary",
]

METRICS = ("early", "t_8v6", "d_at", "t_at", "r_match")
PER_CELL = ("cell_id", "setting_id", "replicate", "seed")  # a cell's own columns beyond the axes


class SummaryError(ValueError):
    """A DB or a request the summary cannot answer (not a sweep's DB, an unknown column)."""


def _quote(name: str) -> str:
    return '"' + name.replace('"', '""') + '"'


def mean_sd(values) -> tuple[float | None, float | None]:
    """Mean and sample standard deviation (ddof = 1) of the values that are not None; None where
    there are none (mean) or fewer than two (sd)."""
    xs = [float(v) for v in values if v is not None]
    if not xs:
        return None, None
    mean = math.fsum(xs) / len(xs)
    if len(xs) < 2:
        return mean, None
    return mean, math.sqrt(math.fsum((x - mean) ** 2 for x in xs) / (len(xs) - 1))


def sign_differs(values) -> bool:
    """Whether some values are above zero and others below (None and zero count as neither)."""
    xs = [v for v in values if v is not None]
    return any(v > 0 for v in xs) and any(v < 0 for v in xs)


def _holds(t, p) -> bool:
    return t is not None and p is not None and t < 0 and p < 0.05


def per_cell(db_path, *, at: int = 15, informed: int = 13, early=(1, 3)) -> tuple[list[str], list[dict]]:
    """The sweep's setting axes (its axis columns without ``seed`` where the sweep is replicated)
    and one dict per committed cell: ``PER_CELL`` ids, every axis column, and the metrics of the
    module docstring (None where a test is undefined or the count was not run)."""
    try:
        con = duckdb.connect(str(db_path), read_only=True)
    except duckdb.Error as e:
        raise SummaryError(f"cannot open {db_path}: {' '.join(str(e).split())}") from None
    try:
        tables = {r[0] for r in con.execute("SELECT table_name FROM information_schema.tables").fetchall()}
        if not {"sweep", "cells", "tests"} <= tables:
            raise SummaryError(
                f"{db_path} is not a miil sweep's DB (its tables: {', '.join(sorted(tables))})"
            )
        axes = json.loads(con.execute("SELECT axes FROM sweep").fetchone()[0])
        columns = [
            r[0]
            for r in con.execute(
                "SELECT column_name FROM information_schema.columns WHERE table_name = 'cells'"
            ).fetchall()
        ]
        # Schema version 1 has no replicates: every cell is its own setting.
        ids = "setting_id, replicate" if "setting_id" in columns else "cell_id AS setting_id, 0 AS replicate"
        names = ["cell_id", "setting_id", "replicate", "config", *axes]
        query = f"""
        WITH early AS (SELECT cell_id, avg(mean_difference) AS early FROM tests
                       WHERE kind = 'equal' AND informed_actions BETWEEN ? AND ? GROUP BY cell_id),
        late AS (SELECT cell_id, mean_difference AS d_at, t AS t_at, p AS p_at FROM tests
                 WHERE kind = 'equal' AND informed_actions = ?),
        head AS (SELECT cell_id, t AS t_8v6, p AS p_8v6 FROM tests WHERE kind = 'headline'),
        m AS (SELECT cell_id, random_to_match AS r_match FROM tests
              WHERE kind = 'equal' AND informed_actions = ?)
        SELECT {", ".join(["cell_id", ids, "config", *map(_quote, axes)])},
               early.early, head.t_8v6, head.p_8v6, late.d_at, late.t_at, late.p_at, m.r_match
        FROM cells LEFT JOIN early USING (cell_id) LEFT JOIN head USING (cell_id)
             LEFT JOIN late USING (cell_id) LEFT JOIN m USING (cell_id)
        ORDER BY cell_id"""
        metrics = ["early", "t_8v6", "p_8v6", "d_at", "t_at", "p_at", "r_match"]
        result = con.execute(query, [early[0], early[1], at, informed]).fetchall()
    except (duckdb.Error, TypeError, ValueError) as e:
        if isinstance(e, SummaryError):
            raise
        raise SummaryError(f"{db_path} is not a miil sweep's DB ({' '.join(str(e).split())})") from None
    finally:
        con.close()
    rows = []
    for values in result:
        row = dict(zip(names + metrics, values, strict=True))
        row["seed"] = json.loads(row.pop("config")).get("seed")
        rows.append(row)
    setting_axes = [a for a in axes if a != "seed"] if replicated(rows) else list(axes)
    return setting_axes, rows


def replicated(rows: list[dict]) -> bool:
    """Whether some setting has more than one cell (replicate) among the rows."""
    settings = [r["setting_id"] for r in rows]
    return len(set(settings)) < len(settings)


def pool(rows: list[dict], axes: list[str], *, informed: int = 13) -> list[dict]:
    """One dict per setting (in order of ``setting_id``) from ``per_cell``'s rows: the setting's
    ``axes`` values (those of its first replicate), ``seeds``, ``seed_list``, and the pooled numbers
    of the module docstring; ``informed`` is the count ``r_match`` was asked for."""
    by_setting: dict[int, list[dict]] = {}
    for row in sorted(rows, key=lambda r: (r["setting_id"], r["replicate"])):
        by_setting.setdefault(row["setting_id"], []).append(row)
    out = []
    for setting_id, cells in sorted(by_setting.items()):
        pooled = {"setting_id": setting_id, **{a: cells[0][a] for a in axes}}
        pooled["seeds"] = len(cells)
        pooled["seed_list"] = [c["seed"] for c in cells]
        for name in METRICS:
            pooled[f"{name}_mean"], pooled[f"{name}_sd"] = mean_sd(c[name] for c in cells)
        pooled["holds_8v6"] = sum(_holds(c["t_8v6"], c["p_8v6"]) for c in cells)
        pooled["holds_at"] = sum(_holds(c["t_at"], c["p_at"]) for c in cells)
        pooled["r_match_never"] = sum(c["r_match"] is None for c in cells)
        above = [math.inf if c["r_match"] is None else c["r_match"] - informed for c in cells]
        flips = {
            "t_8v6": sign_differs(c["t_8v6"] for c in cells),
            "d_at": sign_differs(c["d_at"] for c in cells),
            "r_match": sign_differs(above),
        }
        pooled["sign_flips"] = [name for name, flipped in flips.items() if flipped]
        out.append(pooled)
    return out


def pooled_columns(at: int, informed: int) -> list[str]:
    """The metric columns ``format_table`` prints for pooled rows, named with the counts."""
    return [
        "seeds",
        "early_i_minus_r",
        "t_8v6",
        "holds_8v6",
        f"d{at}",
        f"t{at}",
        f"holds_{at}",
        f"r_match_{informed}",
        "sign_flips",
    ]


def _number(value, digits: int) -> str:
    return "" if value is None else str(round(float(value), digits))


def _spread(mean, sd, digits: int) -> str:
    if mean is None:
        return ""
    return _number(mean, digits) + ("" if sd is None else f" ± {_number(sd, digits)}")


def format_table(
    rows: list[dict], columns: list[str], *, pooled: bool, at: int = 15, informed: int = 13
) -> str:
    """The summary as text, one line per row, fields separated by `` | `` (a header first): the
    named ``columns`` of each row, then per cell ``early_i_minus_r, t_8v6, p_8v6, d15, t15,
    r_match_13`` (as sweeps/summary.py always printed), or pooled ``mean ± sd`` of each with the
    seeds a test holds on (``k/n``), the seeds that never match, and the signs that differ."""
    if pooled:
        header = columns + pooled_columns(at, informed)
    else:
        header = columns + ["early_i_minus_r", "t_8v6", "p_8v6", f"d{at}", f"t{at}", f"r_match_{informed}"]
    names = {"d_at": f"d{at}", "r_match": f"r_match_{informed}"}  # as the header names them
    lines = [" | ".join(header)]
    for r in rows:
        own = ["" if r[c] is None else str(r[c]) for c in columns]
        if pooled:
            never = f" (never on {r['r_match_never']})" if r["r_match_never"] else ""
            r_match = _spread(r["r_match_mean"], r["r_match_sd"], 1)
            fields = [
                str(r["seeds"]),
                _spread(r["early_mean"], r["early_sd"], 4),
                _spread(r["t_8v6_mean"], r["t_8v6_sd"], 2),
                f"{r['holds_8v6']}/{r['seeds']}",
                _spread(r["d_at_mean"], r["d_at_sd"], 4),
                _spread(r["t_at_mean"], r["t_at_sd"], 2),
                f"{r['holds_at']}/{r['seeds']}",
                (r_match or "never") + (never if r_match else ""),
                ",".join(names.get(f, f) for f in r["sign_flips"]),
            ]
        else:
            fields = [
                _number(r["early"], 4),
                _number(r["t_8v6"], 2),
                _number(r["p_8v6"], 4),
                _number(r["d_at"], 4),
                _number(r["t_at"], 2),
                "" if r["r_match"] is None else str(r["r_match"]),
            ]
        lines.append(" | ".join(own + fields))
    return "\n".join(lines)


def check_columns(columns: list[str], axes: list[str], *, pooled: bool) -> None:
    """Raises ``SummaryError`` unless every name is a column of the rows: per cell the cell's ids
    and axes; pooled the setting's id and axes (a seed's own columns are not a setting's)."""
    allowed = list(dict.fromkeys((["setting_id"] if pooled else list(PER_CELL)) + list(axes)))
    for name in columns:
        if name not in allowed:
            why = " (one seed's, not a setting's: the pooled rows are settings)" if name in PER_CELL else ""
            raise SummaryError(f"{name!r} is not a column here{why}; columns: {', '.join(allowed)}")


def summary(
    db_path, columns: list[str], *, pooled: bool | None = None, at: int = 15, informed: int = 13
) -> str:
    """The table of ``format_table`` for a DB: pooled over seeds where ``pooled`` (default: where
    the sweep is replicated), else one line per cell."""
    axes, rows = per_cell(Path(db_path), at=at, informed=informed)
    if pooled is None:
        pooled = replicated(rows)
    check_columns(columns, axes, pooled=pooled)
    table = pool(rows, axes, informed=informed) if pooled else rows
    return format_table(table, columns, pooled=pooled, at=at, informed=informed)
