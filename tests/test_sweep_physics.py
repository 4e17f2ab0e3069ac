"""``miil sweep`` with ``study = "physics"``: a tiny sweep of two cells of one shape (one compile),
its tables, a cell against ``miil study --sim physics`` alone (bit for bit), resume, refusals.

CI time: the module compiles the native engine's loop once (about 60-130 s on a 2-core CPU); the
sweep's two cells, the lone study and the resume reuse it (``physics.push_env`` and
``sims.physics.batch`` cache it per configuration), since everything runs in this process through
``studies.cli.main``. The sweep is run interrupted after its first commit and then resumed, so
that one run of two cells checks both the results and ``--resume``.
"""

from __future__ import annotations

import json
import shlex
from pathlib import Path

import duckdb
import numpy as np
import pytest

pytest.importorskip("mujoco")

from studies import cli, sweep  # noqa: E402
from studies.results import sweep_figures, sweep_summary  # noqa: E402
from studies.sweep import physics_cells  # noqa: E402

# The physics loop broadcasts implicitly (conftest.mjx_rank_promotion): every test here runs under
# 'allow', and so does the module's sweep (its fixture asks for it too, to be set up after it).
pytestmark = pytest.mark.usefixtures("mjx_rank_promotion")

CONFIG = """
study = "physics"

[base]
engine = "mujoco"
trials = 2
actions = 2
segments = 8
width = 24
height = 18
objects = 3
ttest = [2, 1]

[axes]
seed = [0, 3]
"""
TRIALS, ACTIONS = 2, 2
ROOT = Path(__file__).resolve().parent.parent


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


@pytest.fixture(scope="module")
def config_file(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("physics-sweep-config") / "physics.toml"
    path.write_text(CONFIG)
    return path


@pytest.fixture(scope="module")
def swept(mjx_rank_promotion, config_file, tmp_path_factory) -> dict:
    """The sweep interrupted (Ctrl-C, raised in the driver) after its first commit, then resumed:
    what was committed before the resume, and what the resume and a second resume did."""
    out = tmp_path_factory.mktemp("physics-sweep") / "out"
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv(sweep.FAULT_ENV, "interrupt-after:1")
        assert _sweep(config_file, "--out", out) == 130
    db = out / "sweep.duckdb"
    before = _query(db, "SELECT cell_id, committed_at FROM cells ORDER BY 1")
    tables_before = {
        t: _query(db, f"SELECT DISTINCT cell_id FROM {t} ORDER BY 1")
        for t in ("curves", "tests", "trials", "push_outcomes", "physics")
    }
    resumed = sweep.run_sweep(config_file, out, cli._study_parser, resume=True, progress=False)
    again = sweep.run_sweep(config_file, out, cli._study_parser, resume=True, progress=False, figures=False)
    return {"db": db, "before": before, "tables_before": tables_before, "resumed": resumed, "again": again}


def test_an_interrupted_physics_sweep_resumes_skipping_its_committed_cell(swept):
    assert [c for c, _ in swept["before"]] == [0]
    assert all(ids == [(0,)] for ids in swept["tables_before"].values()), swept["tables_before"]
    assert (swept["resumed"]["computed"], swept["resumed"]["skipped"]) == (1, 1)
    assert swept["resumed"]["timings"]["compile"] is None  # not timed apart (docs/sweeps.md)
    assert (swept["again"]["computed"], swept["again"]["skipped"]) == (0, 2)
    after = _query(swept["db"], "SELECT cell_id, committed_at FROM cells ORDER BY 1")
    assert after[:1] == swept["before"] and [c for c, _ in after] == [0, 1]


def test_physics_cells_fill_the_sweep_tables_and_the_push_outcomes(swept):
    db = swept["db"]
    assert _query(db, "SELECT schema_version, study, cells, axes FROM sweep") == [
        (3, "physics", 2, '["seed"]')
    ]
    rows = _query(db, "SELECT cell_id, setting_id, seed, shape_key, argv, config FROM cells ORDER BY 1")
    assert [r[:3] for r in rows] == [(0, 0, 0), (1, 1, 3)]
    for _, _, seed, shape, argv, config in rows:
        assert shape == "T2-K8-A2-mujoco-side-perception-O3-24x18"
        words = shlex.split(argv)
        assert words[:3] == ["miil", "study", "--sim=physics"] and f"--seed={seed}" in words
        assert "--engine=mujoco" in words and words[words.index("--ttest") + 1 :][:2] == ["2", "1"]
        config = json.loads(config)
        assert config["seed"] == seed and config["engine"] == "mujoco" and config["ttest"] == [2, 1]
    counts = {t: _query(db, f"SELECT count(*) FROM {t}")[0][0] for t in sweep_db_tables()}
    assert counts == {
        "sweep": 1, "cells": 2, "curves": 2 * 2 * (ACTIONS + 1), "tests": 2 * (1 + ACTIONS),
        "trials": 2 * 2 * TRIALS * (ACTIONS + 1), "batches": 1, "push_outcomes": 2 * 2, "physics": 2,
    }  # fmt: skip
    # the batches row of cell 0 was not written: the interrupt came right after its commit
    assert _query(db, "SELECT shape_key, cells, padded_cells, trials_per_cell FROM batches") == [
        ("T2-K8-A2-mujoco-side-perception-O3-24x18", 1, 1, TRIALS)
    ]
    head = _query(db, "SELECT random_actions, informed_actions FROM tests WHERE kind = 'headline'")
    assert head == [(2, 1), (2, 1)]
    assert _query(db, "SELECT DISTINCT policy FROM push_outcomes ORDER BY 1") == [("informed",), ("random",)]
    assert (
        _query(db, "SELECT engine, trials_used, pairs_dropped, unstable_scenes FROM physics")
        == [("mujoco", TRIALS, 0, "[]")] * 2
    )
    for name in ("heatmap.png", "curves.png"):
        assert (db.parent / name).stat().st_size > 0, name


def sweep_db_tables():
    from studies.results import sweep_db

    return sweep_db.tables_of("physics")


def test_a_physics_cell_equals_miil_study_alone(swept, tmp_path):
    """Cell 1 (seed 3, the one the resume computed) against `miil study --sim physics` with the
    command stored for it, in this process: the per-trial curves and pushes, the means, the t-tests
    and the push outcomes and physics facts of physics.json, with `==`."""
    db = swept["db"]
    (argv,) = _query(db, "SELECT argv FROM cells WHERE cell_id = 1")[0]
    out = tmp_path / "alone"
    assert cli.main([*shlex.split(argv)[1:], "--out", str(out), "--no-progress", "--frames", "0"]) == 0
    alone = _arrays(out / "curves.npz")
    summary = json.loads((out / "summary.json").read_text())
    physics = json.loads((out / "physics.json").read_text())
    for half, policy in enumerate(("informed", "random")):
        rows = _query(
            db,
            "SELECT trial, action, error, pushed FROM trials WHERE cell_id = 1 AND policy = ? "
            "ORDER BY trial, action",
            (policy,),
        )
        curve = np.full((TRIALS, ACTIONS + 1), np.nan)
        pushed = np.full((TRIALS, ACTIONS), -1)
        for trial, action, error, push in rows:
            curve[trial, action] = error
            if action:
                pushed[trial, action - 1] = push
        assert np.array_equal(curve, alone[policy]), policy
        assert np.array_equal(pushed, np.split(alone["pushed"], 2)[half]), policy
        means = _query(
            db, "SELECT mean FROM curves WHERE cell_id = 1 AND policy = ? ORDER BY action", (policy,)
        )
        assert [m for (m,) in means] == summary["mean_error"][policy]
        outcome = _query(
            db,
            "SELECT stopped, pushed_segment_moved, pushed_segment_moved_truth, same_segment_as_before "
            "FROM push_outcomes WHERE cell_id = 1 AND policy = ?",
            (policy,),
        )[0]
        lone = physics["push_outcomes"][policy]
        assert outcome == tuple(lone[k] for k in sweep_physics_outcomes()), policy
    assert np.isfinite(alone["informed"]).all() and len(np.unique(alone["informed"])) > 1  # not all equal
    head = _query(db, "SELECT t, p, mean_difference, n FROM tests WHERE cell_id = 1 AND kind = 'headline'")
    lone = summary["paired_ttest"]
    assert head == [(lone["t"], lone["p"], lone["mean_difference"], lone["n"])]
    equal = _query(
        db,
        "SELECT t, mean_difference FROM tests WHERE cell_id = 1 AND kind = 'equal' ORDER BY informed_actions",
    )
    assert equal == [(e["t"], e["mean_difference"]) for e in summary["paired_ttest_equal_actions"]]
    facts = _query(
        db,
        "SELECT pairs_dropped, stopped_fraction, feasible_mean, segments_evaluated_mean, movement_vs_truth "
        "FROM physics WHERE cell_id = 1",
    )[0]
    assert facts[:4] == (
        physics["pairs_dropped"], physics["stopped_fraction"], physics["feasible_mean"],
        physics["segments_evaluated_mean"],
    )  # fmt: skip
    assert json.loads(facts[4]) == physics["movement_vs_truth"]


def sweep_physics_outcomes():
    return ("stopped", "pushed_segment_moved", "pushed_segment_moved_truth", "same_segment_as_before")


def test_the_summary_and_the_figures_read_a_physics_sweep(swept, tmp_path):
    db = swept["db"]
    text = sweep_summary.summary(db, ["cell_id", "seed"], at=2, informed=1)
    header, *lines = text.splitlines()
    assert header.split(" | ")[:2] == ["cell_id", "seed"] and len(lines) == 2
    assert [line.split(" | ")[:2] for line in lines] == [["0", "0"], ["1", "3"]]
    made = sweep_figures.make_figures(db, tmp_path, {"action": 2, "informed": 1})
    assert [p.name for p in made] == ["heatmap.png", "curves.png"]


def test_cell_tables_drop_unstable_pairs_as_the_study_does():
    """A scene whose physics went unstable drops its pair (both policies) from the curves and
    tests, as `miil study --sim physics` does; the kept trial keeps its number; `physics` says so."""
    parser = cli._study_parser("physics")
    args = parser.parse_args("--sim=physics --engine=mujoco --trials=2 --actions=2 --segments=8".split())
    cell = physics_cells.make_cell(args)
    rng = np.random.default_rng(0)
    scenes, k = 4, 8
    result = {
        "errors": rng.random((scenes, ACTIONS + 1)).astype(np.float32),
        "unstable": np.array([False, False, False, True]),  # the random run of trial 1
        "pushed": rng.integers(0, k, (scenes, ACTIONS)),
        "stopped": rng.random((scenes, ACTIONS)) < 0.5,
        "feasible": rng.integers(0, k, (scenes, ACTIONS)),
        "moved": rng.random((scenes, ACTIONS, k)) < 0.5,
        "moved_truth": rng.random((scenes, ACTIONS, k)) < 0.5,
        "reliable": np.ones((scenes, ACTIONS, k), bool),
        "displacement": rng.random((scenes, ACTIONS, k)),
        "displacement_truth": rng.random((scenes, ACTIONS, k)),
        "evaluated": np.ones((scenes, k), bool),
        "segments_evaluated": np.full(scenes, k),
    }
    rows, extra = physics_cells.cell_tables(cell, result, {"init_s": [1.0], "action_s": [2.0, 3.0]})
    trials = rows["trials"]
    assert set(trials["trial"]) == {0}  # trial 1's pair is dropped
    informed = trials["error"][trials["policy"] == "informed"]
    assert np.array_equal(informed, result["errors"][0].astype(np.float64))
    assert extra["physics"]["trials_used"] == [1] and extra["physics"]["pairs_dropped"] == [1]
    assert extra["physics"]["unstable_scenes"] == ["[3]"]
    assert extra["push_outcomes"]["unstable_trials"] == [0, 1]
    assert extra["push_outcomes"]["feasible_mean"] == [
        result["feasible"][:2].mean(),
        result["feasible"][2:].mean(),
    ]
    result["unstable"][:] = True
    with pytest.raises(sweep.SweepError, match="every trial produced an unstable physics state"):
        physics_cells.cell_tables(cell, result, {})


BAD = {
    "unknown option": ("[base]\nflips = 0.1\n", "'flips' is not a study option"),
    "a value the physics study refuses": (
        "[base]\nwidth = 2\n",
        "cell 0: --width and --height must be at least 4",
    ),
    "a bad value on an axis": ("[axes]\npush = ['side', 'sideways']\n", "cell 1 (push='sideways')"),
    "not settable: time limit": ("[base]\ntime_limit = 10.0\n", "a cell runs all its actions"),
    "not settable: frames": ("[base]\nframes = 1\n", "'frames' is not a study option a sweep can set"),
    "an abstract-only key": ("[sweep]\nbatch_trials = 4\n", "batch_trials is of abstract sweeps"),
    "flip without truth movement": (
        "[axes]\nflip = [0.1, 0.2]\n",
        'they differ only in flip, which changes nothing here (flip is used only with movement = "truth")',
    ),
    "ttest beyond the actions": ("[base]\nactions = 3\nttest = [8, 6]\n", "--ttest 8 6 outside 0..3"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_physics_configs_are_refused_before_anything_runs(case, tmp_path, capsys):
    body, message = BAD[case]
    path = tmp_path / "bad.toml"
    path.write_text('study = "physics"\n' + body)
    with pytest.raises(SystemExit) as e:
        _sweep(path, "--out", tmp_path / "out")
    err = capsys.readouterr().err
    assert e.value.code == 2 and message in err, err
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("extra", ['engine = "mjx"\n', "batch = 2\n"])
def test_ray_refuses_what_its_chunks_cannot_run(extra, tmp_path, capsys):
    """--ray sends a cell's pairs to the native engine's chunks: the MJX engine and an in-process
    chunk size are refused with the reason, before Ray is started or anything is written."""
    path = tmp_path / "ray.toml"
    path.write_text('study = "physics"\n[base]\ntrials = 2\n' + extra)
    with pytest.raises(SystemExit) as e:
        _sweep(path, "--out", tmp_path / "out", "--ray", "auto")
    err = capsys.readouterr().err
    why = "runs physics cells on the native engine" if "mjx" in extra else "drop batch"
    assert e.value.code == 2 and why in err, err
    assert not (tmp_path / "out").exists()
    assert _sweep(path, "--dry-run") == 0  # without --ray the same cells are fine


def test_replicated_physics_cells_and_the_dry_run(tmp_path, capsys):
    path = tmp_path / "seeds.toml"
    path.write_text(
        CONFIG.replace(
            "[axes]\nseed = [0, 3]\n", "[axes]\npush = ['side', 'careful']\n[sweep]\nseeds = [4, 1]\n"
        )
    )
    config = sweep.load_config(path, cli._study_parser)
    cells = [
        (c.cell_id, c.setting_id, c.replicate, c.config.options.seed, c.config.options.push)
        for c in config.cells
    ]
    assert cells == [
        (0, 0, 0, 4, "side"), (1, 0, 1, 1, "side"), (2, 1, 0, 4, "careful"), (3, 1, 1, 1, "careful"),
    ]  # fmt: skip
    assert config.axes == ["push", "seed"] and config.cells[3].argv[-1] == "--seed=1"
    assert _sweep(path, "--dry-run") == 0
    out = capsys.readouterr().out
    assert "4 cells over axes push, seed" in out and "2 settings, each on 2 seeds (4, 1)" in out
    assert "T2-K8-A2-mujoco-careful-perception-O3-24x18: 2 cells" in out


def test_resume_with_a_changed_physics_config_is_refused(swept, config_file, tmp_path, capsys):
    changed = tmp_path / "changed.toml"
    changed.write_text(CONFIG.replace("objects = 3", "objects = 2"))
    with pytest.raises(SystemExit) as e:
        _sweep(changed, "--out", swept["db"].parent, "--resume")
    err = capsys.readouterr().err
    assert e.value.code == 2 and "another configuration" in err and "base" in err, err


@pytest.mark.slow
def test_a_ray_physics_sweep_equals_the_in_process_one(swept, config_file, tmp_path):
    """Slow: the Ray workers compile the loop again (minutes on a 2-core CPU). Each cell's pairs go
    out as Ray chunks (one per task slot of a local two-CPU cluster); the cells equal the
    in-process sweep's, row for row."""
    ray = pytest.importorskip("ray")
    import warnings

    out = tmp_path / "ray"
    with pytest.MonkeyPatch.context() as mp, warnings.catch_warnings():
        mp.setenv("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
        warnings.filterwarnings("ignore", "os.fork\\(\\) was called", RuntimeWarning)
        ray.init(num_cpus=2, include_dashboard=False, _node_ip_address="127.0.0.1", log_to_driver=False)
        try:
            assert _sweep(config_file, "--out", out, "--ray", "auto", "--no-figures") == 0
        finally:
            ray.shutdown()
    db, reference = out / "sweep.duckdb", swept["db"]
    for table in ("curves", "tests", "trials", "push_outcomes"):
        sql = f"SELECT * FROM {table} ORDER BY ALL"
        assert _query(db, sql) == _query(reference, sql), table
    sql = "SELECT cell_id, pairs_dropped, stopped_fraction, feasible_mean, movement_vs_truth FROM physics"
    sql += " ORDER BY 1"
    assert _query(db, sql) == _query(reference, sql)
    assert _query(db, "SELECT ray_chunks FROM physics") == [(2,), (2,)]
    assert all(w.startswith("ray (2 chunks)") for (w,) in _query(db, "SELECT worker FROM cells"))


@pytest.mark.slow
def test_an_mjx_cell_equals_miil_study_alone(tmp_path):
    """Slow: MJX compiles for minutes on a CPU. A one-cell sweep on the MJX engine (2 trials, 1
    action) against `miil study --sim physics --engine=mjx` alone, in this process (the compiled
    loop reused): the per-trial curves and pushes with `==`."""
    path = tmp_path / "mjx.toml"
    path.write_text(
        CONFIG.replace('engine = "mujoco"', 'engine = "mjx"').replace("actions = 2", "actions = 1")
        .replace("ttest = [2, 1]\n", "").replace("seed = [0, 3]", "seed = [2]")
    )  # fmt: skip
    out = tmp_path / "sweep"
    assert _sweep(path, "--out", out, "--no-figures") == 0
    db = out / "sweep.duckdb"
    (argv, shape), (engine, devices) = (
        _query(db, "SELECT argv, shape_key FROM cells")[0],
        _query(
            db, "SELECT engine, json_extract(config, '$.devices') FROM physics JOIN cells USING (cell_id)"
        )[0],
    )
    assert "--engine=mjx" in shlex.split(argv) and "-mjx-" in shape and engine == "mjx" and int(devices) >= 1
    alone = tmp_path / "alone"
    assert cli.main([*shlex.split(argv)[1:], "--out", str(alone), "--no-progress", "--frames", "0"]) == 0
    curves = _arrays(alone / "curves.npz")
    for half, policy in enumerate(("informed", "random")):
        rows = _query(
            db,
            "SELECT trial, action, error, pushed FROM trials WHERE policy = ? ORDER BY trial, action",
            (policy,),
        )
        curve = np.array([e for _, _, e, _ in rows]).reshape(2, 2)
        pushed = np.array([p for _, a, _, p in rows if a]).reshape(2, 1)
        assert np.array_equal(curve, curves[policy]), policy
        assert np.array_equal(pushed, np.split(curves["pushed"], 2)[half]), policy
