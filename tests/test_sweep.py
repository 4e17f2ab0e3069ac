"""``miil sweep``: configuration checks, the DuckDB file (queried with SQL), equality with ``miil
study``, crash and resume, and Ray (a real local cluster on 127.0.0.1)."""

from __future__ import annotations

import json
import os
import shlex
import subprocess
import sys
import time
import warnings
from pathlib import Path

import duckdb
import numpy as np
import pytest

from miil_jax.learning import Learning
from sims import abstract
from studies import cli, sweep
from studies.results import sweep_figures, sweep_summary

# Six tiny cells. The grid's four cells and the last explicit cell (default learning) run in two
# batches of three (batch_trials = 12, four trials a cell), so the explicit cell (other seed, stuck
# objects, warm-up, EM iterations and first start) shares a batch with a cell of another flip and
# stuck fraction; the cell of another prior (Laplace, strength 2) compiles on its own.
CONFIG = """
study = "abstract"

[base]
trials = 4
actions = 5
objects = 3
segments = 8

[axes]
stuck = [0.0, 0.3]
flip = [0.05, 0.2]

[[cells]]
prior = "laplace"
prior-strength = 2.0

[[cells]]
init_theta = [0.1, 0.2, 0.8, 0.9]
init_pi = 0.3
seed = 4
warmup = 1
em_iters = 30
stuck = 0.2
stuck_by = "object"

[sweep]
batch_trials = 12
"""
ROOT = Path(__file__).resolve().parent.parent
CELLS = 6
ACTIONS = 5
TRIALS = 4


def _sweep(*args) -> int:
    return cli.main(["sweep", *map(str, args), "--no-progress"])


def _arrays(path: Path) -> dict:
    """The arrays of an .npz file, the file closed (an NpzFile left to the garbage collector can
    close its file late, a ResourceWarning that the suite's filterwarnings turns into an error)."""
    with np.load(path) as data:
        return {name: data[name] for name in data.files}


def _query(db: Path, sql: str, params=()):
    con = duckdb.connect(str(db), read_only=True)
    try:
        return con.execute(sql, list(params)).fetchall()
    finally:
        con.close()


def _trials(db: Path):
    return _query(db, "SELECT cell_id, policy, trial, action, error, pushed FROM trials ORDER BY ALL")


def _same_to_rounding(rows, other, tol=1e-5):
    """Rows equal, their floats to within ``tol``. A cell's numbers do not depend on the other cells
    of its batch beyond float32's last bits: under the default learning's SQUAREM a batch of other
    size moved a cell's errors by up to 5e-6 on this CPU, with the same pushes (under plain EM they
    were equal bit for bit until EM's sums became matrix-vector products, whose CPU code depends on
    the batch's width: docs/sweeps.md)."""
    assert len(rows) == len(other)
    for a, b in zip(rows, other, strict=True):
        assert len(a) == len(b), (a, b)
        for x, y in zip(a, b, strict=True):
            if isinstance(x, float) and isinstance(y, float):
                assert x == pytest.approx(y, abs=tol, nan_ok=True), (a, b)
            else:
                assert x == y, (a, b)


def _per_trial(db: Path, cell_id: int, policy: str, column: str, first_action: int = 0) -> np.ndarray:
    """``(trials, actions)`` of one column of a cell's trials table, from ``first_action`` on."""
    rows = _query(
        db,
        f"SELECT trial, action, {column} FROM trials WHERE cell_id = ? AND policy = ? AND action >= ?",
        (cell_id, policy, first_action),
    )
    out = np.full((1 + max(r[0] for r in rows), 1 + max(r[1] for r in rows) - first_action), np.nan)
    for trial, action, value in rows:
        out[trial, action - first_action] = value
    return out


def _curve(db: Path, cell_id: int, policy: str) -> np.ndarray:
    """A cell's per-trial error curves ``(trials, actions + 1)``."""
    return _per_trial(db, cell_id, policy, "error")


def _pushes(db: Path, cell_id: int, policy: str) -> np.ndarray:
    """A cell's pushed segments ``(trials, actions)`` (action 0, before any push, has none)."""
    return _per_trial(db, cell_id, policy, "pushed", first_action=1)


@pytest.fixture(scope="module")
def config_file(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("sweep-config") / "tiny.toml"
    path.write_text(CONFIG)
    return path


@pytest.fixture(scope="module")
def reference(config_file, tmp_path_factory) -> Path:
    """The sweep run in this process, with a CSV export: its DB is the reference for the others."""
    out = tmp_path_factory.mktemp("sweep-reference")
    assert _sweep(config_file, "--out", out, "--export", "csv") == 0
    return out / "sweep.duckdb"


def test_sweep_tables_hold_every_cell(reference):
    db = reference
    assert _query(db, "SELECT study, cells FROM sweep") == [("abstract", CELLS)]
    columns = [
        r[0]
        for r in _query(db, "SELECT column_name FROM information_schema.columns WHERE table_name = 'cells'")
    ]
    axes = ("stuck", "flip", "prior", "prior_strength", "init_theta", "init_pi", "seed", "warmup", "em_iters")
    for axis in axes:
        assert axis in columns, columns
    grid = _query(db, "SELECT stuck, flip FROM cells WHERE cell_id < 4 ORDER BY cell_id")
    assert grid == [(0.0, 0.05), (0.0, 0.2), (0.3, 0.05), (0.3, 0.2)]  # last axis fastest
    assert _query(db, "SELECT prior, prior_strength, shape_key FROM cells WHERE cell_id = 4") == [
        ("laplace", 2.0, "T4-K8-A5-laplace2-restart")
    ]
    assert _query(db, "SELECT init_theta, init_pi, stuck_by FROM cells WHERE cell_id = 5")[0][:2] == (
        [0.1, 0.2, 0.8, 0.9],
        0.3,
    )
    # every table, every cell: curves per policy and action, tests at each count, per-trial curves
    assert _query(db, "SELECT count(*) FROM curves") == [(CELLS * 2 * (ACTIONS + 1),)]
    assert _query(db, "SELECT count(*) FROM tests WHERE kind = 'equal'") == [(CELLS * ACTIONS,)]
    assert _query(db, "SELECT count(*) FROM tests WHERE kind = 'headline' AND random_actions = 8") == [
        (CELLS,)
    ]
    assert _query(db, "SELECT count(*) FROM trials") == [(CELLS * 2 * TRIALS * (ACTIONS + 1),)]
    assert _query(db, "SELECT count(*) FROM trials WHERE action = 0 AND pushed IS NOT NULL") == [(0,)]
    # before any action both policies have the same error (paired scenes)
    assert _query(
        db,
        """SELECT count(*) FROM curves i JOIN curves r USING (cell_id, action)
        WHERE i.policy = 'informed' AND r.policy = 'random' AND action = 0 AND i.mean <> r.mean""",
    ) == [(0,)]
    # two batches of three default-learning cells (the second padded with a copy) and one Laplace batch
    batches = _query(db, "SELECT shape_key, cells, padded_cells FROM batches ORDER BY batch_id")
    default = "T4-K8-A5-directional1-restart"
    assert sorted(batches) == [(default, 2, 3), (default, 3, 3), ("T4-K8-A5-laplace2-restart", 1, 1)]
    assert _query(db, "SELECT count(DISTINCT batch_id) FROM cells WHERE cell_id IN (3, 5)") == [(1,)]
    out = db.parent
    for name in ("heatmap.png", "curves.png", "cells.csv", "curves.csv", "tests.csv", "trials.csv"):
        assert (out / name).stat().st_size > 0, name


def test_a_cell_equals_miil_study_alone(reference, tmp_path):
    """Cell 5 ran in a batch with cell 3 (other flip, stuck fraction, seed and starting point);
    its numbers are those of `miil study` with the command stored for it: the same pushes, the
    errors to float32 rounding (``_same_to_rounding``)."""
    db = reference
    (argv,) = _query(db, "SELECT argv FROM cells WHERE cell_id = 5")[0]
    words = shlex.split(argv)
    assert words[:2] == ["miil", "study"]
    out = tmp_path / "alone"
    assert cli.main([*words[1:], "--out", str(out), "--no-progress"]) == 0
    alone = _arrays(out / "curves.npz")
    summary = json.loads((out / "summary.json").read_text())
    for policy in ("informed", "random"):
        np.testing.assert_allclose(_curve(db, 5, policy), alone[policy], rtol=0, atol=1e-5, err_msg=policy)
        assert np.array_equal(_pushes(db, 5, policy), alone[f"pushed_{policy}"])
        means = _query(
            db, "SELECT mean FROM curves WHERE cell_id = 5 AND policy = ? ORDER BY action", (policy,)
        )
        assert [m for (m,) in means] == pytest.approx(summary["mean_error"][policy], abs=1e-5)
    t = _query(db, "SELECT t FROM tests WHERE cell_id = 5 AND kind = 'equal' ORDER BY informed_actions")
    _same_to_rounding(t, [(e["t"],) for e in summary["paired_ttest_equal_actions"]], tol=1e-3)
    match = _query(
        db, "SELECT random_to_match FROM tests WHERE cell_id = 5 AND kind = 'equal' ORDER BY 1 NULLS LAST"
    )
    assert sorted(m for (m,) in match if m is not None) == sorted(
        m for m in summary["random_actions_to_match_informed"][1:] if m is not None
    )


def test_an_interrupt_loses_no_committed_cell_and_resume_finishes(reference, config_file, tmp_path, capsys):
    """Ctrl-C (a KeyboardInterrupt raised in the driver after two commits) exits 130 with the two
    cells in the DB; without --resume the sweep refuses the DB; --resume computes the rest, equal to
    the reference; a second --resume computes nothing; a changed configuration is refused."""
    out = tmp_path / "interrupted"
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv(sweep.FAULT_ENV, "interrupt-after:2")
        assert _sweep(config_file, "--out", out) == 130
    assert "--resume finishes the sweep" in capsys.readouterr().err
    db = out / "sweep.duckdb"
    committed = _query(db, "SELECT cell_id, committed_at FROM cells ORDER BY cell_id")
    assert [c for c, _ in committed] == [0, 1]
    assert _query(db, "SELECT DISTINCT cell_id FROM trials ORDER BY 1") == [(0,), (1,)]  # nothing of cell 2

    with pytest.raises(SystemExit) as e:
        _sweep(config_file, "--out", out)
    assert e.value.code == 2 and "exists: pass --resume" in capsys.readouterr().err

    assert _sweep(config_file, "--out", out, "--resume", "--no-figures") == 0
    assert "4 computed, 2 already there" in capsys.readouterr().out
    # The resumed cells ran in other batches than the reference's: the same pushes, the errors to
    # float32 rounding, the t-tests of four trials to 1e-3.
    _same_to_rounding(_trials(db), _trials(reference))
    for table, tol in (("curves", 1e-5), ("tests", 1e-3)):
        sql = f"SELECT * FROM {table} ORDER BY ALL"
        _same_to_rounding(_query(db, sql), _query(reference, sql), tol=tol)

    assert _sweep(config_file, "--out", out, "--resume", "--no-figures") == 0
    assert "0 computed, 6 already there" in capsys.readouterr().out
    assert _query(db, "SELECT cell_id, committed_at FROM cells WHERE cell_id < 2 ORDER BY 1") == committed

    changed = tmp_path / "changed.toml"
    changed.write_text(CONFIG.replace("actions = 5", "actions = 6"))
    with pytest.raises(SystemExit) as e:
        _sweep(changed, "--out", out, "--resume")
    err = capsys.readouterr().err
    assert e.value.code == 2 and "another configuration" in err and "base" in err, err


@pytest.mark.slow
def test_a_hard_crash_loses_no_committed_cell(reference, config_file, tmp_path):
    """A real `miil sweep` process that dies (os._exit, no clean-up) after two commits: the DB
    holds exactly those two cells, and --resume finishes it equal to the reference."""
    out = tmp_path / "crashed"
    env = dict(os.environ, **{sweep.FAULT_ENV: "exit-after:2"})
    res = subprocess.run(
        [sys.executable, "-m", "studies.cli", "sweep", str(config_file), "--out", str(out), "--no-progress"],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert res.returncode == 1, res.stderr
    db = out / "sweep.duckdb"
    assert _query(db, "SELECT cell_id FROM cells ORDER BY 1") == [(0,), (1,)]
    assert _query(db, "SELECT DISTINCT cell_id FROM trials ORDER BY 1") == [(0,), (1,)]
    assert _sweep(config_file, "--out", out, "--resume", "--no-figures") == 0
    assert _trials(db) == _trials(reference)


def test_a_db_held_by_another_process_is_refused(config_file, tmp_path, capsys):
    out = tmp_path / "held"
    out.mkdir()
    holder = subprocess.Popen(
        [sys.executable, "-c", f"import duckdb, time; c = duckdb.connect({str(out / 'sweep.duckdb')!r}); "
         "print('ready', flush=True); time.sleep(60)"],
        stdout=subprocess.PIPE,
        text=True,
    )  # fmt: skip
    try:
        assert holder.stdout.readline().strip() == "ready"
        with pytest.raises(SystemExit) as e:
            _sweep(config_file, "--out", out, "--resume")
        assert e.value.code == 2 and "another process is using it" in capsys.readouterr().err
    finally:
        holder.kill()
        holder.wait()
        holder.stdout.close()


BAD = {
    "unknown option": ("[base]\nflips = 0.1\n", "'flips' is not a study option"),
    "not settable": ("[base]\nout = 'x'\n", "'out' is not a study option a sweep can set"),
    "bad value": ("[axes]\nflip = [0.1, 0.7]\n", "cell 1 (flip=0.7)"),
    "value rule of the study": (
        "[base]\nobjects = 9\nsegments = 4\n",
        "objects (9) cannot exceed segments (4)",
    ),
    "wrong type": ("[base]\ntrials = 2.5\n", "invalid int value"),
    "flag not boolean": ("[base]\nsuccess_weighted = 1\n", "success_weighted is an on/off option"),
    "list in base": ("[base]\nflip = [0.1, 0.2]\n", "put the values to sweep in [axes]"),
    "strength without a prior": ("[base]\nprior = 'ml'\nprior_strength = 2.0\n", "has no prior to scale"),
    "unknown prior": ("[base]\nprior = 'beta'\n", "invalid choice: 'beta'"),
    "init theta": ("[base]\ninit_theta = [0.8, 0.2, 0.1, 0.9]\n", "theta[1,0] must exceed theta[0,0]"),
    "empty axis": ("[axes]\nseed = []\n", "non-empty list"),
    "same cell twice": ("[axes]\nseed = [0, 0]\n", "cells 0 and 1 are the same study"),
    "unknown table": ("[sweeps]\nbatch_trials = 3\n", "unknown top-level key"),
    # issue 23: replicates
    "seeds and replicates": ("[sweep]\nseeds = [0, 1]\nreplicates = 2\n", "seeds and replicates both given"),
    "seed axis with seeds": (
        "[axes]\nseed = [0, 1]\n[sweep]\nseeds = [2, 3]\n",
        "[axes]: seed is set here and [sweep] seeds runs every cell once per seed",
    ),
    "seed in base with replicates": (
        "[base]\nseed = 1\n[sweep]\nreplicates = 2\n",
        "[base]: seed is set here and [sweep] replicates runs every cell once per seed",
    ),
    "seed in a cell with seeds": ("[[cells]]\nseed = 1\n[sweep]\nseeds = [2]\n", "[[cells]] #1: seed is set"),
    "negative seed": ("[sweep]\nseeds = [0, -1]\n", "[sweep]: seeds: -1 is outside [0, 4294967295]"),
    "seed that would wrap": (
        "[sweep]\nseeds = [4294967296]\n",
        "seeds: 4294967296 is outside [0, 4294967295]",
    ),
    "fractional seed": ("[sweep]\nseeds = [1.5]\n", "seeds: 1.5 is not an integer"),
    "seed as text": ("[sweep]\nseeds = ['1']\n", "seeds: '1' is not an integer"),
    "seed as a boolean": ("[sweep]\nseeds = [true]\n", "seeds: True is not an integer"),
    "duplicate seeds": ("[sweep]\nseeds = [3, 1, 3]\n", "seeds: [3] given more than once"),
    "empty seeds": ("[sweep]\nseeds = []\n", "seeds must be a non-empty list of distinct integers"),
    "seeds not a list": ("[sweep]\nseeds = 3\n", "seeds must be a non-empty list"),
    "no replicates": ("[sweep]\nreplicates = 0\n", "replicates must be a positive integer"),
    "fractional replicates": ("[sweep]\nreplicates = 2.5\n", "replicates must be a positive integer"),
    "replicates beyond the seeds": ("[sweep]\nreplicates = 4294967297\n", "needs seeds beyond 4294967295"),
    "too many replicated cells": (
        "[axes]\nflip = [0.1, 0.2]\n[sweep]\nreplicates = 6000\n",
        "the sweep has 12,000 cells (a grid of 2 flip, and 0 [[cells]], each on 6,000 seeds)",
    ),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_configs_are_clear_errors(case, tmp_path, capsys):
    body, message = BAD[case]
    path = tmp_path / "bad.toml"
    path.write_text('study = "abstract"\n' + body)
    with pytest.raises(SystemExit) as e:
        _sweep(path, "--out", tmp_path / "out")
    err = capsys.readouterr().err
    assert e.value.code == 2 and message in err, err
    assert not (tmp_path / "out").exists()  # refused before anything ran or was written


@pytest.mark.parametrize("study", ["validate"])  # physics: tests/test_sweep_physics.py
def test_other_studies_are_not_yet_supported(study, tmp_path, capsys):
    path = tmp_path / "other.toml"
    path.write_text(f'study = "{study}"\n')
    with pytest.raises(SystemExit):
        _sweep(path, "--out", tmp_path / "out")
    assert "not yet supported" in capsys.readouterr().err


def test_cli_refuses_a_bad_config_with_exit_2(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text('study = "abstract"\n[base]\ntrials = 4\n[axes]\nstuck = [0.0, 1.5]\n')
    res = subprocess.run(
        [sys.executable, "-m", "studies.cli", "sweep", str(path), "--out", str(tmp_path / "out")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert res.returncode == 2
    assert (
        "miil sweep: error:" in res.stderr
        and "cell 1 (stuck=1.5)" in res.stderr
        and "stuck must lie" in res.stderr
    )
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("example", sorted(p.name for p in (ROOT / "sweeps").glob("*.toml")))
def test_example_configs_are_valid(example, capsys):
    assert _sweep(ROOT / "sweeps" / example, "--dry-run") == 0
    assert " cells over axes " in capsys.readouterr().out


def test_plan_batches_balances_chunks_and_slots():
    base = abstract.StudyConfig(trials=4, actions=5, objects=3, segments=8)
    configs = [base._replace(seed=i) for i in range(5)] + [base._replace(learning=Learning(prior="ml"))]
    cells = [sweep.Cell(i, {}, [], cfg) for i, cfg in enumerate(configs)]
    sizes = [len(b) for b in sweep.plan_batches(cells, slots=1, batch_trials=12)]
    assert sizes == [3, 2, 1]  # five default cells as 3 + 2 (padded to 3), then the ML cell alone
    assert [len(b) for b in sweep.plan_batches(cells, slots=4, batch_trials=1000)] == [2, 1, 1, 1, 1]
    assert [len(b) for b in sweep.plan_batches(cells, slots=1, batch_trials=1000)] == [5, 1]
    assert [len(b) for b in sweep.plan_batches(cells[:1] * 3, slots=1, batch_trials=4)] == [1, 1, 1]


@pytest.fixture(scope="module")
def ray_local():
    """A local Ray of two CPUs bound to 127.0.0.1, shut down after the module."""
    ray = pytest.importorskip("ray")
    with pytest.MonkeyPatch.context() as mp, warnings.catch_warnings():
        mp.setenv("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
        # Ray starts its processes with a preexec_fn (a fork then exec); once this process has used
        # JAX, JAX warns at every fork. The child only execs Ray's binaries: no JAX runs in it.
        warnings.filterwarnings("ignore", "os.fork\\(\\) was called", RuntimeWarning)
        ray.init(num_cpus=2, include_dashboard=False, _node_ip_address="127.0.0.1", log_to_driver=False)
        try:
            yield ray
        finally:
            ray.shutdown()


@pytest.mark.slow  # ~8 of CI's 25 minutes on 2 cores; CI meets a real local Ray in tests/test_physics_ray.py
def test_ray_sweep_equals_in_process_and_survives_a_killed_worker(
    ray_local, reference, config_file, tmp_path
):
    """Batches as Ray tasks on two workers; the first batch's worker dies (os._exit) once and Ray
    retries it: every cell is committed, cell for cell equal to the in-process sweep."""
    marker = tmp_path / "worker-died"
    out = tmp_path / "ray"
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv(sweep.FAULT_ENV, f"exit-worker-once:{marker}")
        assert _sweep(config_file, "--out", out, "--ray", "auto", "--no-figures") == 0
    assert marker.exists()  # a worker did die
    db = out / "sweep.duckdb"
    assert _trials(db) == _trials(reference)
    workers = {w for (w,) in _query(db, "SELECT DISTINCT worker FROM cells")}
    assert all(not w.endswith(f":{os.getpid()}") for w in workers), workers
    assert int(marker.read_text()) not in {int(w.rpartition(":")[2]) for w in workers}


@pytest.mark.slow
@pytest.mark.slow  # ~8 of CI's 25 minutes on 2 cores; CI meets a real local Ray in tests/test_physics_ray.py
def test_ray_sweep_resumes_after_an_interrupt(ray_local, reference, config_file, tmp_path, capsys):
    """Ctrl-C in the driver (raised after the first commit) keeps the committed cell; --resume with
    Ray finishes the sweep, equal to the in-process one."""
    out = tmp_path / "ray-resume"
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv(sweep.FAULT_ENV, "interrupt-after:1")
        assert _sweep(config_file, "--out", out, "--ray", "auto", "--no-figures") == 130
    db = out / "sweep.duckdb"
    assert _query(db, "SELECT count(*) FROM cells") == [(1,)]
    assert _sweep(config_file, "--out", out, "--ray", "auto", "--resume", "--no-figures") == 0
    assert "5 computed, 1 already there" in capsys.readouterr().out
    assert _trials(db) == _trials(reference)


# ------------------------------------------------------------------------------------ issue 21
TINY = (
    'study = "abstract"\n[base]\ntrials = 2\nactions = 2\nobjects = 2\nsegments = 4\n'
    "[axes]\nflip = [0.1, 0.2]\n"
)


@pytest.fixture
def tiny(tmp_path) -> Path:
    path = tmp_path / "tiny.toml"
    path.write_text(TINY)
    return path


def _limited(limit: int, *argv) -> list[str]:
    """``miil ARGV`` under a real file-size limit (standing in for a full disk; SIGXFSZ ignored, as
    Python does anyway, so a write past it fails with EFBIG), set in a launcher that then execs."""
    launcher = (
        "import os, resource, signal, sys; signal.signal(signal.SIGXFSZ, signal.SIG_IGN); "
        f"resource.setrlimit(resource.RLIMIT_FSIZE, ({limit}, {limit})); "
        # The limit stands for the results' disk: the test run's compilation cache (run.py) is left out.
        "os.environ.pop('JAX_COMPILATION_CACHE_DIR', None); "
        "os.execv(sys.executable, [sys.executable, *sys.argv[1:]])"
    )
    return [sys.executable, "-c", launcher, "-m", "studies.cli", *map(str, argv)]


def _refused(capsys, *args) -> str:
    with pytest.raises(SystemExit) as e:
        _sweep(*args)
    err = capsys.readouterr().err
    assert e.value.code == 2, err
    return err


def test_out_that_is_not_this_sweeps_is_refused_unless_overwrite(tiny, tmp_path, capsys):
    """A study's folder was filled with the sweep's files (its curves.csv replaced): now refused,
    also with --resume; --overwrite replaces the folder whole."""
    out = tmp_path / "study"
    out.mkdir()
    (out / "curves.csv").write_text("the study's curves")
    assert "is not empty and holds no sweep: pass --overwrite" in _refused(capsys, tiny, "--out", out)
    assert "holds no sweep.duckdb" in _refused(capsys, tiny, "--out", out, "--resume")
    assert "choose one" in _refused(capsys, tiny, "--out", out, "--resume", "--overwrite")
    assert (
        sorted(os.listdir(out)) == ["curves.csv"] and (out / "curves.csv").read_text() == "the study's curves"
    )
    assert _sweep(tiny, "--out", out, "--overwrite", "--no-figures", "--export", "csv") == 0
    assert "sweep.duckdb" in os.listdir(out) and "the study's" not in (out / "curves.csv").read_text()
    capsys.readouterr()
    assert "exists: pass --resume" in _refused(capsys, tiny, "--out", out)
    assert _sweep(tiny, "--out", out, "--resume", "--no-figures") == 0
    assert "0 computed, 2 already there" in capsys.readouterr().out
    afile = tmp_path / "afile"
    afile.write_text("x")
    assert "is a file" in _refused(capsys, tiny, "--out", afile, "--overwrite")


def _foreign_db(path: Path, sql: str) -> None:
    con = duckdb.connect(str(path))
    con.execute(sql)
    con.close()


FOREIGN = {
    "only unrelated tables": "CREATE TABLE measurements (x INTEGER); INSERT INTO measurements VALUES (1)",
    "an unrelated sweep table": "CREATE TABLE sweep (name VARCHAR, value DOUBLE)",
}


@pytest.mark.parametrize("case", sorted(FOREIGN))
def test_resume_refuses_another_programs_duckdb_file(tiny, tmp_path, capsys, case):
    """One with only unrelated tables was adopted silently; one with an unrelated sweep table ended
    in a BinderException traceback. Both are named as not a sweep's DB, and left as they were."""
    out = tmp_path / "out"
    out.mkdir()
    db = out / "sweep.duckdb"
    _foreign_db(db, FOREIGN[case])
    before = _query(db, "SELECT table_name FROM information_schema.tables ORDER BY 1")
    err = _refused(capsys, tiny, "--out", out, "--resume")
    assert f"{db} is not a miil sweep's DB" in err and "another process" not in err, err
    assert _query(db, "SELECT table_name FROM information_schema.tables ORDER BY 1") == before


@pytest.mark.parametrize("cut", ["half", "garbage"])
def test_a_damaged_db_is_named_damaged_not_in_use(tiny, tmp_path, capsys, cut):
    """A half-truncated sweep.duckdb ended in an IOException traceback, or was called "in use"."""
    out = tmp_path / "out"
    assert _sweep(tiny, "--out", out, "--no-figures") == 0
    db = out / "sweep.duckdb"
    data = db.read_bytes()
    db.write_bytes(data[: len(data) // 2] if cut == "half" else b"not a database" * 100)
    err = _refused(capsys, tiny, "--out", out, "--resume")
    assert f"{db} is damaged" in err and "another process" not in err and "Traceback" not in err, err


def test_a_full_disk_while_writing_cells_is_one_line_and_keeps_the_committed_cells(tmp_path):
    """Under a real file-size limit the rollback raised "no transaction is active" and hid the real
    error (the WAL could not be written): now one line naming the DB and the cause, exit 1, and the
    cells committed before the failure are in the DB for --resume."""
    config = tmp_path / "wide.toml"
    config.write_text(
        TINY.replace("trials = 2", "trials = 40").replace("actions = 2", "actions = 20")
        .replace("flip = [0.1, 0.2]", "seed = [0, 1, 2, 3, 4, 5]")
    )  # fmt: skip
    out = tmp_path / "out"
    # 100 kB: the schema and the first cells' WAL fit, not all six cells' (about 380 kB of WAL).
    res = subprocess.run(
        _limited(100_000, "sweep", config, "--out", out, "--no-progress", "--no-figures"),
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    lines = [line for line in res.stderr.splitlines() if line.strip()]
    assert res.returncode == 1 and len(lines) == 1, res.stderr
    assert lines[0].startswith("miil sweep: error: ") and "File too large" in lines[0], res.stderr
    assert "no transaction" not in res.stderr and "Traceback" not in res.stderr
    assert f"{out / 'sweep.duckdb'}" in lines[0]
    committed = [c for (c,) in _query(out / "sweep.duckdb", "SELECT cell_id FROM cells ORDER BY 1")]
    assert committed == list(range(len(committed))) and len(committed) < 6
    assert _query(out / "sweep.duckdb", "SELECT DISTINCT cell_id FROM trials ORDER BY 1") == [
        (c,) for c in committed
    ]


def test_seeds_that_would_wrap_are_refused_in_a_sweep(tmp_path, capsys):
    """seed = [0, 4294967296, -1, 4294967295] made two identical pairs that the duplicate check
    missed; 2**63 failed after --dry-run passed, leaving an empty sweep.duckdb."""
    for seed in (2**32, -1, 2**63):
        path = tmp_path / "seeds.toml"
        path.write_text(TINY.replace("flip = [0.1, 0.2]", f"seed = [0, {seed}]"))
        err = _refused(capsys, path, "--dry-run")
        assert f"cell 1 (seed={seed})" in err and "outside [0, 4294967295]" in err, err
        _refused(capsys, path, "--out", tmp_path / "out")
        assert not (tmp_path / "out").exists()


def test_a_grid_too_large_is_refused_from_the_axes_lengths(tmp_path, capsys):
    """A 10**6-cell grid was accepted (--dry-run took 143 s and 1.4 GB to print the count); now the
    count from the axes' lengths is checked before any cell is built, and max_cells raises it."""
    values = {
        "seed": map(str, range(100)),
        "flip": (f"{i / 1000}" for i in range(100)),
        "stuck": (f"{i / 1000}" for i in range(100)),
    }
    axes = "[axes]\n" + "".join(f"{k} = [{', '.join(v)}]\n" for k, v in values.items())
    path = tmp_path / "huge.toml"
    path.write_text('study = "abstract"\n' + axes)
    clock = time.perf_counter()
    err = _refused(capsys, path, "--dry-run")
    assert time.perf_counter() - clock < 5
    assert "1,000,000 cells" in err and "100 seed x 100 flip x 100 stuck" in err and "max_cells" in err, err
    path.write_text('study = "abstract"\n[sweep]\nmax_cells = 3\n' + TINY.split("\n", 1)[1])
    assert _sweep(path, "--dry-run") == 0  # 2 cells: under the raised (here lowered) limit
    path.write_text('study = "abstract"\n[sweep]\nmax_cells = 1\n' + TINY.split("\n", 1)[1])
    assert "the sweep has 2 cells" in _refused(capsys, path, "--dry-run")


def test_a_sweep_that_cannot_fit_in_memory_is_refused_before_the_db(tmp_path, capsys):
    path = tmp_path / "big.toml"
    path.write_text(TINY.replace("segments = 4", "segments = 200000"))
    err = _refused(capsys, path, "--out", tmp_path / "out")
    assert "200000 segments" in err and "what fits is segments <=" in err, err
    assert not (tmp_path / "out").exists()


# ------------------------------------------------------------------------------------ issue 23
# Two settings (flip) on three seeds, listed out of order: six cells of one shape in one batch.
# Eight actions, so that the paper's 6-vs-8 test is defined; three trials a cell.
REPLICATED = """
study = "abstract"

[base]
trials = 3
actions = 8
objects = 2
segments = 6

[axes]
flip = [0.05, 0.2]

[sweep]
seeds = [5, 0, 9]
"""
SEEDS = [5, 0, 9]
AT, INFORMED = 5, 4  # the equal count of d and t, and the informed actions random must match


@pytest.fixture(scope="module")
def replicated_config(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("sweep-replicated") / "replicated.toml"
    path.write_text(REPLICATED)
    return path


@pytest.fixture(scope="module")
def replicated(replicated_config, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("sweep-replicated-out")
    assert _sweep(replicated_config, "--out", out) == 0
    return out / "sweep.duckdb"


def test_replicated_cells_are_stored_with_their_seeds(replicated):
    """Every setting once per seed, seeds fastest; the seed is a column of `cells` (an axis), in the
    cell's configuration and its command; the six cells ran as one batch of one shape."""
    db = replicated
    assert _query(db, "SELECT schema_version, cells, settings, seeds, axes FROM sweep") == [
        (3, 6, 2, "[5,0,9]", '["flip","seed"]')
    ]
    rows = _query(db, "SELECT cell_id, setting_id, replicate, seed, flip, config, argv FROM cells ORDER BY 1")
    expected = [
        (s * 3 + r, s, r, seed, flip) for s, flip in enumerate([0.05, 0.2]) for r, seed in enumerate(SEEDS)
    ]
    assert [r[:5] for r in rows] == expected
    for *_, seed, _, config, argv in rows:
        assert json.loads(config)["seed"] == seed
        assert shlex.split(argv)[-1] == f"--seed={seed}"
    assert _query(db, "SELECT shape_key, cells, padded_cells FROM batches") == [
        ("T3-K6-A8-directional1-restart", 6, 6)
    ]
    assert _query(db, "SELECT count(DISTINCT cell_id) FROM trials") == [(6,)]
    # the seeds differ: no two replicates of a setting have the same trials
    errors = _query(
        db, "SELECT cell_id, list(error ORDER BY policy, trial, action) FROM trials GROUP BY 1 ORDER BY 1"
    )
    assert len({tuple(e) for _, e in errors}) == 6
    for name in ("heatmap.png", "curves.png"):
        assert (db.parent / name).stat().st_size > 0, name


def test_the_ablation_table_reads_a_replicated_sweep(replicated, tmp_path):
    """sweeps/ablation.py (the learning ablation's table, docs/model.md) on a real sweep DB, as a
    subprocess: one row per setting over its three seeds, each seed's t the paired test of 6
    informed against 8 random actions of the DB's own trials."""
    from scipy import stats

    out = tmp_path / "ablation"
    run = subprocess.run(
        [sys.executable, str(ROOT / "sweeps" / "ablation.py"), str(replicated), "--out", str(out)],
        capture_output=True, text=True, timeout=300, cwd=ROOT,
    )  # fmt: skip
    assert run.returncode == 0, run.stderr
    rows = json.loads((out / "ablation.json").read_text())
    assert [(r["seeds"], sorted(r["per_seed"])) for r in rows] == [(3, ["0", "5", "9"])] * 2
    for setting_id, row in enumerate(rows):
        for seed, metrics in row["per_seed"].items():
            cell = setting_id * 3 + SEEDS.index(int(seed))
            pick = "SELECT error FROM trials WHERE cell_id = ? AND policy = ? AND action = ? ORDER BY trial"
            informed = [e for (e,) in _query(replicated, pick, [cell, "informed", 6])]
            random = [e for (e,) in _query(replicated, pick, [cell, "random", 8])]
            assert len(informed) == len(random) == 3
            t = stats.ttest_rel(informed, random).statistic
            assert metrics["t_8v6"] == (pytest.approx(t) if np.isfinite(t) else None)
        assert 0 <= row["holds_8v6"] <= 3
    assert len((out / "ablation.md").read_text().splitlines()) == 4  # head, rule, two settings
    assert (out / "ablation.png").stat().st_size > 0


def test_a_replicated_cell_equals_miil_study_with_its_seed(replicated, tmp_path):
    """Cell 5 (flip 0.2, seed 9) ran beside the other seeds and flip; its numbers are those of
    `miil study --seed 9` alone: the same pushes, the errors to float32 rounding (a batch of another
    width; ``_same_to_rounding``), the t-tests to 1e-3."""
    db = replicated
    (argv,) = _query(db, "SELECT argv FROM cells WHERE cell_id = 5")[0]
    words = shlex.split(argv)
    assert words[:2] == ["miil", "study"] and "--seed=9" in words and "--flip=0.2" in words
    out = tmp_path / "alone"
    assert cli.main([*words[1:], "--out", str(out), "--no-progress"]) == 0
    alone = _arrays(out / "curves.npz")
    summary = json.loads((out / "summary.json").read_text())
    for policy in ("informed", "random"):
        np.testing.assert_allclose(_curve(db, 5, policy), alone[policy], rtol=0, atol=1e-5, err_msg=policy)
        assert np.array_equal(_pushes(db, 5, policy), alone[f"pushed_{policy}"]), policy
    head = _query(db, "SELECT t, p, mean_difference FROM tests WHERE cell_id = 5 AND kind = 'headline'")
    lone = summary["paired_ttest"]
    _same_to_rounding(head, [(lone["t"], lone["p"], lone["mean_difference"])], tol=1e-3)
    t = _query(db, "SELECT t FROM tests WHERE cell_id = 5 AND kind = 'equal' ORDER BY informed_actions")
    _same_to_rounding(t, [(e["t"],) for e in summary["paired_ttest_equal_actions"]], tol=1e-3)


def _by_hand(db: Path, sql: str) -> dict:
    """setting -> [value of each replicate] from a query of (setting_id, replicate, value)."""
    out: dict = {}
    for setting, _, value in _query(db, sql):
        out.setdefault(setting, []).append(value)
    return out


def _mean_sd(values) -> tuple:
    x = np.array([v for v in values if v is not None], float)
    return float(np.mean(x)), float(np.std(x, ddof=1))


def test_the_pooled_summary_equals_a_hand_computation(replicated):
    """Mean and sd over seeds of t (6 vs 8), of the difference and t at AT actions, of the random
    actions to match INFORMED, and the seeds a test holds on, against numpy on the stored rows."""
    db = replicated
    axes, rows = sweep_summary.per_cell(db, at=AT, informed=INFORMED)
    assert axes == ["flip"] and [r["seed"] for r in rows] == SEEDS * 2
    pooled = sweep_summary.pool(rows, axes, informed=INFORMED)
    assert [(p["setting_id"], p["flip"], p["seeds"], p["seed_list"]) for p in pooled] == [
        (0, 0.05, 3, SEEDS),
        (1, 0.2, 3, SEEDS),
    ]
    join = "FROM tests JOIN cells USING (cell_id) WHERE kind = "
    order = " ORDER BY setting_id, replicate"
    hand = {
        "t_8v6": _by_hand(db, f"SELECT setting_id, replicate, t {join} 'headline'" + order),
        "d_at": _by_hand(
            db,
            f"SELECT setting_id, replicate, mean_difference {join} 'equal' AND informed_actions = {AT}"
            + order,
        ),
        "t_at": _by_hand(
            db, f"SELECT setting_id, replicate, t {join} 'equal' AND informed_actions = {AT}" + order
        ),
        "r_match": _by_hand(
            db,
            f"SELECT setting_id, replicate, random_to_match {join} 'equal' AND informed_actions = {INFORMED}"
            + order,
        ),
        "early": _by_hand(
            db,
            "SELECT setting_id, replicate, avg(mean_difference) FROM tests JOIN cells USING (cell_id) "
            "WHERE kind = 'equal' AND informed_actions BETWEEN 1 AND 3 GROUP BY ALL" + order,
        ),
    }
    holds = _by_hand(db, f"SELECT setting_id, replicate, t < 0 AND p < 0.05 {join} 'headline'" + order)
    holds_at = _by_hand(
        db,
        f"SELECT setting_id, replicate, t < 0 AND p < 0.05 {join} 'equal' AND informed_actions = {AT}"
        + order,
    )
    checked = 0
    for p in pooled:
        s = p["setting_id"]
        for name, values in hand.items():
            assert len(values[s]) == 3
            if sum(v is not None for v in values[s]) < 2:
                continue  # (never on two seeds: no sd)
            mean, sd = _mean_sd(values[s])
            assert p[f"{name}_mean"] == pytest.approx(mean, rel=1e-12, abs=1e-15), (s, name)
            assert p[f"{name}_sd"] == pytest.approx(sd, rel=1e-12, abs=1e-15), (s, name)
            checked += 1
        assert p["holds_8v6"] == sum(bool(h) for h in holds[s])
        assert p["holds_at"] == sum(bool(h) for h in holds_at[s])
        assert p["r_match_never"] == sum(v is None for v in hand["r_match"][s])
        t = hand["t_8v6"][s]
        assert ("t_8v6" in p["sign_flips"]) == (min(t) < 0 < max(t))
    assert checked >= 8  # t, d and t at AT, and the early difference of both settings at least


def test_pooling_counts_the_seeds_a_test_holds_on_and_sign_changes(replicated, tmp_path):
    """Setting 0's headline tests set to the issue's seeds 0, 1 and 3 (t = -5.16, -0.58, +1.06):
    pooled t = -1.56 +- 3.224, the test holds on 1 of 3 seeds, and its sign changes between seeds;
    setting 1 set to t = -3 (p = 0.01) on every seed holds on 3 of 3, with no sign change. The
    summary script prints the same, and the heatmap's squares pool and flag likewise."""
    db = tmp_path / "sweep.duckdb"
    db.write_bytes(replicated.read_bytes())
    con = duckdb.connect(str(db))
    for cell_id, t, p in [
        (0, -5.16, 1e-5),
        (1, -0.58, 0.56),
        (2, 1.06, 0.29),
        (3, -3, 0.01),
        (4, -3, 0.01),
        (5, -3, 0.01),
    ]:
        con.execute("UPDATE tests SET t = ?, p = ? WHERE cell_id = ? AND kind = 'headline'", [t, p, cell_id])
    con.close()
    axes, rows = sweep_summary.per_cell(db)
    first, second = sweep_summary.pool(rows, axes)
    spread = np.sqrt(((-5.16 + 1.56) ** 2 + (-0.58 + 1.56) ** 2 + (1.06 + 1.56) ** 2) / 2)
    assert first["t_8v6_mean"] == pytest.approx(-1.56) and first["t_8v6_sd"] == pytest.approx(spread)
    assert first["holds_8v6"] == 1 and "t_8v6" in first["sign_flips"]
    assert second["t_8v6_mean"] == pytest.approx(-3) and second["t_8v6_sd"] == pytest.approx(0)
    assert second["holds_8v6"] == 3 and "t_8v6" not in second["sign_flips"]

    res = subprocess.run(
        [sys.executable, str(ROOT / "sweeps" / "summary.py"), str(db), "setting_id, flip", "--at", str(AT)],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    header, *lines = res.stdout.splitlines()
    fields = header.split(" | ")
    assert fields[:4] == ["setting_id", "flip", "seeds", "early_i_minus_r"] and len(lines) == 2
    table = [dict(zip(fields, line.split(" | "), strict=True)) for line in lines]
    assert table[0]["t_8v6"] == f"-1.56 ± {round(spread, 2)}" and table[0]["holds_8v6"] == "1/3"
    assert table[1]["t_8v6"] == "-3.0 ± 0.0" and table[1]["holds_8v6"] == "3/3"
    assert "t_8v6" in table[0]["sign_flips"].split(",")
    res = subprocess.run(
        [sys.executable, str(ROOT / "sweeps" / "summary.py"), str(db), "cell_id, flip"],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert res.returncode == 2 and "one seed's, not a setting's" in res.stderr, res.stderr

    # the heatmap's squares: per seed a mean, then the mean and sd over seeds; a hatch where the
    # sign differs between seeds (a seed that never matches counts as above)
    square = sweep_figures.pool_square(
        [
            {"replicate": 0, "ratio": 0.8, "match": 6},
            {"replicate": 0, "ratio": 1.0, "match": 8},
            {"replicate": 1, "ratio": 1.3, "match": None},
        ],
        informed=INFORMED,
    )
    assert square["ratio"] == pytest.approx((0.9 + 1.3) / 2) and square["ratio_sd"] == pytest.approx(
        np.std([0.9, 1.3], ddof=1)
    )
    assert square["ratio_flips"] and not square["match_flips"] and square["never"] and square["match"] == 7
    square = sweep_figures.pool_square(
        [{"replicate": 0, "ratio": 0.8, "match": 3}, {"replicate": 1, "ratio": 0.9, "match": 6}], informed=4
    )
    assert not square["ratio_flips"] and square["match_flips"] and not square["never"]


def test_resume_of_a_replicated_sweep_skips_the_committed_cell_seed_pairs(
    replicated, replicated_config, tmp_path, capsys
):
    """Interrupted after two commits (setting 0 on seeds 5 and 0, not 9): --resume computes the
    four others, and the DB equals the uninterrupted one."""
    out = tmp_path / "interrupted"
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv(sweep.FAULT_ENV, "interrupt-after:2")
        assert _sweep(replicated_config, "--out", out, "--no-figures") == 130
    db = out / "sweep.duckdb"
    committed = _query(db, "SELECT setting_id, seed, committed_at FROM cells ORDER BY cell_id")
    assert [c[:2] for c in committed] == [(0, 5), (0, 0)]
    assert _sweep(replicated_config, "--out", out, "--resume", "--no-figures") == 0
    assert "4 computed, 2 already there" in capsys.readouterr().out
    assert _query(db, "SELECT setting_id, seed, committed_at FROM cells ORDER BY cell_id")[:2] == committed
    _same_to_rounding(_trials(db), _trials(replicated))  # the resumed batch holds 4 cells, not 6
    for table in ("curves", "tests"):
        sql = f"SELECT * FROM {table} ORDER BY ALL"
        _same_to_rounding(_query(db, sql), _query(replicated, sql), tol=1e-3 if table == "tests" else 1e-5)
    sql = "SELECT cell_id, setting_id, replicate, flip, seed, config, argv FROM cells ORDER BY ALL"
    assert _query(db, sql) == _query(replicated, sql)
    changed = tmp_path / "changed.toml"
    changed.write_text(REPLICATED.replace("seeds = [5, 0, 9]", "seeds = [5, 0, 9, 2]"))
    err = _refused(capsys, changed, "--out", out, "--resume")
    assert "another configuration" in err and "sweep" in err, err


def test_replicated_dry_run_and_the_largest_seed(tmp_path, capsys):
    path = tmp_path / "edge.toml"
    path.write_text(TINY + "[sweep]\nseeds = [0, 4294967295]\n")
    assert _sweep(path, "--dry-run") == 0
    out = capsys.readouterr().out
    assert "4 cells over axes flip, seed" in out and "2 settings, each on 2 seeds (0, 4294967295)" in out
    path.write_text(TINY + "[sweep]\nreplicates = 3\n")
    assert _sweep(path, "--dry-run") == 0
    assert "2 settings, each on 3 seeds (0, 1, 2)" in capsys.readouterr().out


def test_a_db_of_schema_version_1_is_refused_on_resume_and_still_summarised(tiny, tmp_path, capsys):
    """A DB as the miil before replicates wrote it (no setting_id, replicate, settings, seeds;
    version 1) is refused on --resume with the reason; the summary and the figures read it, every
    cell its own setting. A version this miil does not know is refused as another miil's."""
    out = tmp_path / "old"
    assert _sweep(tiny, "--out", out, "--no-figures") == 0
    db = out / "sweep.duckdb"
    before = sweep_summary.per_cell(db)
    con = duckdb.connect(str(db))
    for table, column in [
        ("cells", "setting_id"),
        ("cells", "replicate"),
        ("sweep", "settings"),
        ("sweep", "seeds"),
    ]:
        con.execute(f"ALTER TABLE {table} DROP COLUMN {column}")
    con.execute("UPDATE sweep SET schema_version = 1")
    con.close()
    err = _refused(capsys, tiny, "--out", out, "--resume")
    assert "written by an older miil sweep (schema version 1, before replicates" in err, err
    assert "cannot resume it" in err and "--overwrite" in err and "Traceback" not in err, err
    assert sweep_summary.per_cell(db) == before
    assert [p.name for p in sweep_figures.make_figures(db, out)] == ["heatmap.png", "curves.png"]
    con = duckdb.connect(str(db))
    con.execute("UPDATE sweep SET schema_version = 2")
    con.close()
    err = _refused(capsys, tiny, "--out", out, "--resume")
    assert "(schema version 2, before the learning configuration" in err, err
    con = duckdb.connect(str(db))
    con.execute("UPDATE sweep SET schema_version = 4")
    con.close()
    err = _refused(capsys, tiny, "--out", out, "--resume")
    assert "schema version 4; this miil writes 3 (a newer miil's DB?)" in err, err
