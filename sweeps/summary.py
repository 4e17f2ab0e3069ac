"""Summary of a sweep's DB, as used in docs/sweeps.md ("What the sweeps say").

    python sweeps/summary.py results/sweep-q3-noise-stuck/sweep.duckdb "cell_id, flip, stuck"
    python sweeps/summary.py results/sweep-q3-seeds/sweep.duckdb "setting_id, flip, stuck"

A replicated sweep ([sweep] seeds or replicates) is summarised per setting, pooled over its seeds:
each number as "mean ± sd" between seeds, the seeds on which a test holds (t < 0 and p < 0.05) as
k/n, the seeds where random never matches, and the quantities whose sign differs between seeds
(studies/results/sweep_summary.py). Any other sweep has one line per cell, as before:

  early_i_minus_r: informed minus random mean error, averaged over actions 1-3 (> 0: random ahead);
  t_8v6, p_8v6: the paper's paired t-test of 6 informed vs 8 random actions (t < 0: informed lower);
  d15, t15: informed minus random mean error after 15 actions and its paired t;
  r_match_13: random actions needed to reach the mean error of 13 informed ones (empty: never).

The second argument names the rows' own columns, comma-separated (a cell's: cell_id, setting_id,
replicate, seed and the axes; a setting's: setting_id and the axes). --per-cell prints one line per
cell of a replicated sweep too; --at and --informed change the counts 15 and 13.
"""

import argparse
import sys

from studies.results import sweep_summary


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="sweeps/summary.py", description=__doc__.splitlines()[0])
    parser.add_argument("db", help="the sweep's sweep.duckdb")
    parser.add_argument("columns", help='the rows\' own columns to print, e.g. "cell_id, flip, stuck"')
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument(
        "--pooled", action="store_true", default=None, help="pool over seeds (default if replicated)"
    )
    mode.add_argument(
        "--per-cell", dest="pooled", action="store_false", default=None, help="one line per cell (one seed)"
    )
    parser.add_argument("--at", type=int, default=15, help="the equal count of d and t")
    parser.add_argument("--informed", type=int, default=13, help="the informed actions random must match")
    args = parser.parse_args(argv)
    columns = [c.strip() for c in args.columns.split(",") if c.strip()]
    try:
        text = sweep_summary.summary(args.db, columns, pooled=args.pooled, at=args.at, informed=args.informed)
    except sweep_summary.SummaryError as e:
        parser.error(str(e))
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
