"""Per-cell summary of a sweep's DB, as used in docs/sweeps.md ("What the sweeps say").

    python sweeps/summary.py results/sweep-q3-noise-stuck/sweep.duckdb "cell_id, flip, stuck"

Columns: the cell's own columns named in the second argument, then
  early_i_minus_r: informed minus random mean error, averaged over actions 1-3 (> 0: random ahead);
  t_8v6, p_8v6: the paper's paired t-test of 6 informed vs 8 random actions (t < 0: informed lower);
  d15, t15: informed minus random mean error after 15 actions and its paired t;
  r_match_13: random actions needed to reach the mean error of 13 informed ones (empty: never).
"""

import sys

import duckdb

QUERY = """
with early as (select cell_id, avg(mean_difference) as early_diff from tests
               where kind = 'equal' and informed_actions between 1 and 3 group by cell_id),
late as (select cell_id, mean_difference as d15, t as t15 from tests
         where kind = 'equal' and informed_actions = 15),
head as (select cell_id, t, p from tests where kind = 'headline'),
m as (select cell_id, random_to_match from tests where kind = 'equal' and informed_actions = 13)
select {cols}, round(early.early_diff, 4) as early_i_minus_r, round(head.t, 2) as t_8v6,
       round(head.p, 4) as p_8v6, round(late.d15, 4) as d15, round(late.t15, 2) as t15,
       m.random_to_match as r_match_13
from cells join early using (cell_id) join head using (cell_id) join late using (cell_id)
     left join m using (cell_id)
order by cell_id
"""


def main(db: str, cols: str) -> None:
    con = duckdb.connect(db, read_only=True)
    result = con.execute(QUERY.format(cols=cols))
    print(" | ".join(d[0] for d in result.description))
    for row in result.fetchall():
        print(" | ".join("" if x is None else str(x) for x in row))


if __name__ == "__main__":
    main(*sys.argv[1:3])
