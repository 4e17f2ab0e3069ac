"""The abstract study end to end from the CLI, and its statistics."""

import json
import re
import subprocess
import sys

import numpy as np
import pytest

from miil_jax.learning import ML_RESTART, Learning
from sims import abstract
from studies import abstract_study, cli
from studies.results import report


def test_sample_scene_gives_every_object_a_segment():
    import jax

    for seed in range(5):
        labels = np.asarray(abstract.sample_scene(jax.random.PRNGKey(seed), 8, 20))
        assert sorted(set(labels.tolist())) == list(range(8))


def test_simulate_push_without_noise_moves_the_object():
    import jax
    import jax.numpy as jnp

    labels = jnp.array([0, 1, 1, 2, 1])
    moved = abstract.simulate_push(jax.random.PRNGKey(0), labels, 2, 0.0)
    assert np.asarray(moved).tolist() == [False, True, True, False, True]


def test_simulate_push_of_a_stuck_segment_moves_nothing():
    import jax
    import jax.numpy as jnp

    labels = jnp.array([0, 1, 1, 2, 1])
    stuck = jnp.array([False, False, True, False, False])
    assert not np.asarray(abstract.simulate_push(jax.random.PRNGKey(0), labels, 2, 0.0, stuck)).any()
    moved = abstract.simulate_push(jax.random.PRNGKey(0), labels, 1, 0.0, stuck)
    assert np.asarray(moved).tolist() == [False, True, True, False, True]


def test_stuck_by_object_sticks_whole_objects():
    import jax

    labels = abstract.sample_scene(jax.random.PRNGKey(3), 6, 40)
    for seed in range(4):
        stuck = np.asarray(abstract.sample_stuck(jax.random.PRNGKey(seed), 40, 0.5, labels))
        for obj in range(6):
            assert len(set(stuck[np.asarray(labels) == obj].tolist())) == 1  # all or none
    with pytest.raises(ValueError, match="stuck_by"):
        abstract.validate_config(abstract.StudyConfig(stuck=0.3, stuck_by="part"))


def test_a_cells_draws_compile_once_and_are_the_functions_draws():
    """`_cell_inputs` draws every trial's scene and stuck segments in one compiled call, once for
    any seed or stuck fraction of a size, with the numbers `sample_scene` and `sample_stuck` give."""
    import jax

    before = abstract._draws._cache_size()
    for seed, stuck in ((5, 0.0), (6, 0.3), (2**31 + 5, 0.3)):
        cfg = abstract.StudyConfig(seed=seed, trials=3, objects=4, segments=9, stuck=stuck, stuck_by="object")
        cell = abstract._cell_inputs(cfg)
        key_scenes, key_actions = jax.random.split(jax.random.PRNGKey(seed))
        for t, k in enumerate(jax.random.split(key_scenes, 3)):
            labels = np.asarray(abstract.sample_scene(k, 4, 9))
            np.testing.assert_array_equal(cell.labels[t], labels)
            k_stuck = jax.random.split(jax.random.fold_in(jax.random.PRNGKey(seed), 1), 3)[t]
            np.testing.assert_array_equal(
                cell.stuck[t], np.asarray(abstract.sample_stuck(k_stuck, 9, stuck, labels))
            )
        np.testing.assert_array_equal(cell.key_actions, np.asarray(key_actions))
    assert abstract._draws._cache_size() == before + 1


def test_success_weighting_stops_the_planner_pushing_stuck_segments():
    """With 30 % of segments stuck, plain informed pushes them far more often than chance (their
    gain never drops); weighted by the estimated push success it pushes them about as often as
    random does. Fixed seed (here 0.475 plain, 0.245 weighted, 0.26 random); in the default-size
    study the rates are 68 % vs 16 % (random 30 %)."""
    base = abstract.StudyConfig(
        trials=20, actions=10, objects=4, segments=16, stuck=0.3, learning=ML_RESTART._replace(iterations=30)
    )
    rates = {}
    for weighted in (False, True):
        out = abstract.run_study(base._replace(success_weighted=weighted), progress=False)
        for policy in ("informed", "random"):
            hit = np.take_along_axis(out["stuck"], out[f"pushed_{policy}"], 1)
            rates[(weighted, policy)] = hit.mean()
    assert rates[(False, "informed")] > rates[(False, "random")] + 0.1, rates
    assert rates[(True, "informed")] < rates[(False, "informed")] - 0.1, rates
    assert rates[(True, "informed")] < rates[(True, "random")] + 0.05, rates


def test_study_cli_writes_every_output(tmp_path, capsys):
    out = tmp_path / "study"
    code = cli.main(
        [
            "study",
            "--trials",
            "4",
            "--actions",
            "9",
            "--objects",
            "3",
            "--segments",
            "8",
            "--out",
            str(out),
            "--no-progress",
        ]
    )
    assert code == 0
    for name in ("curves.csv", "curves.npz", "summary.json", "errors.png"):
        assert (out / name).stat().st_size > 0, name
    summary = json.loads((out / "summary.json").read_text())
    assert len(summary["mean_error"]["informed"]) == 10 and len(summary["mean_error"]["random"]) == 10
    assert summary["mean_error"]["informed"][0] == pytest.approx(summary["mean_error"]["random"][0])
    assert set(summary["paired_ttest"]) >= {"t", "p", "df"} and summary["paired_ttest"]["df"] == 3
    curves = np.load(out / "curves.npz")
    assert curves["informed"].shape == (4, 10) and curves["pushed_random"].shape == (4, 9)
    rows = (out / "curves.csv").read_text().strip().splitlines()
    assert rows[0].startswith("actions,informed_mean") and len(rows) == 11
    assert "paired t-test" in capsys.readouterr().out
    # the default learning (docs/model.md, section 4) is recorded whole, and its refits converge
    assert summary["config"]["learning"] == Learning().as_dict()
    for policy in ("informed", "random"):
        assert summary["learning"][policy]["share_at_cap"] == 0, summary["learning"]


def test_study_rejects_bad_options(tmp_path):
    with pytest.raises(SystemExit):
        cli.main(["study", "--objects", "9", "--segments", "4", "--out", str(tmp_path), "--no-progress"])
    with pytest.raises(ValueError, match="flip"):
        abstract.validate_config(abstract.StudyConfig(flip=0.7))


def test_paired_ttest_matches_hand_computation():
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=30), rng.normal(size=30) + 0.5
    d = a - b
    t = d.mean() / (d.std(ddof=1) / np.sqrt(d.size))
    res = report.paired_ttest(a, b)
    assert res["t"] == pytest.approx(t) and res["df"] == 29 and 0 < res["p"] < 1
    assert report.paired_ttest(np.ones(5), np.ones(5))["t"] is None


def test_actions_to_match():
    informed = np.array([0.5, 0.3, 0.2, 0.1])
    random = np.array([0.5, 0.4, 0.3, 0.2])
    assert report.actions_to_match(informed, random) == [0, 2, 3, None]


def test_help_explains_itself():
    res = subprocess.run(
        [sys.executable, "-m", "studies.cli", "study", "--help"], capture_output=True, text=True, check=True
    )
    assert "--trials" in res.stdout and "--flip" in res.stdout and "informative" in res.stdout


# ------------------------------------------------------------------------ issue 21: memory
def _xla_bytes(trials: int, segments: int) -> int:
    """XLA's own count of the compiled study step's memory (arguments, outputs, temporaries)."""
    import jax

    from sims import abstract as sim

    cfg = sim.StudyConfig(trials=trials, segments=segments, actions=1, objects=3)
    labels, stuck, key_actions, state, _ = sim._cell_inputs(cfg)
    states = jax.tree_util.tree_map(lambda x: np.broadcast_to(np.asarray(x), (trials, *np.shape(x))), state)
    values = sim.CellValues(
        flip=np.full(trials, 0.1, np.float32), warmup=np.zeros(trials, np.int32),
        em_iters=np.full(trials, 100, np.int32),
    )  # fmt: skip
    keys = sim._action_keys(jax.numpy.asarray(key_actions[None]), 0, trials, trials)
    step = sim._batched_step(*sim.batch_key(cfg)[3:])
    m = step.lower(values, {p: states for p in ("informed", "random")}, labels, stuck, keys).compile()
    m = m.memory_analysis()
    return m.temp_size_in_bytes + m.argument_size_in_bytes + m.output_size_in_bytes


@pytest.mark.parametrize(("trials", "segments"), [(2, 48), (3, 96)])
def test_the_memory_estimate_covers_what_xla_allocates(trials, segments):
    """The estimate that the study checks before compiling is at least XLA's count of the step's
    memory and not wildly above it."""
    measured = _xla_bytes(trials, segments)
    estimate = abstract_study.memory_needed(segments, trials)
    assert measured <= estimate <= 1.5 * measured, (measured, estimate)


def test_a_study_too_large_for_memory_is_refused_before_compiling(tmp_path, capsys, monkeypatch):
    """--segments 100000 ended in a RESOURCE_EXHAUSTED traceback after compiling; now refused at
    once, saying what fits (and what fits does fit)."""
    monkeypatch.setattr(abstract, "run_cells", _fail_if_started)
    with pytest.raises(SystemExit) as e:
        cli.main(["study", "--segments", "100000", "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert e.value.code == 2 and "100000 segments x 100 trials need about" in err, err
    fit = int(re.search(r"segments <= (\d+) at 100 trials", err).group(1))
    abstract_study.check_memory(fit, 100)  # no error
    assert not (tmp_path / "out").exists()


def _fail_if_started(*args, **kwargs):
    raise AssertionError("the study started")


def test_paper_observations_read_from_the_summary():
    """Observation 1 holds only with random lower on average over actions 1-3 and significantly at
    one of them; observation 2 only with t < 0 and p < 0.05 for 6 informed against 8 random."""
    from studies.results import report

    rng = np.random.default_rng(3)
    n, actions = 40, 10
    base = np.linspace(0.5, 0.05, actions + 1)
    random = base + rng.normal(0, 0.01, (n, actions + 1))
    informed = base + rng.normal(0, 0.01, (n, actions + 1))
    informed[:, 1:4] += 0.05  # random ahead early, clearly
    informed[:, 6] = random[:, 8] - 0.02 + rng.normal(0, 0.005, n)  # 6 informed below 8 random
    obs = report.summarise({"informed": informed, "random": random}, {})["paper_observations"]
    assert obs["random_ahead_early"]["holds"] and obs["random_ahead_early"]["mean_difference"] > 0.04
    assert obs["informed_beats_more_random"]["holds"] and obs["informed_beats_more_random"]["t"] < 0
    flipped = report.summarise({"informed": random, "random": informed}, {})["paper_observations"]
    assert flipped["random_ahead_early"]["holds"] is False
    assert flipped["informed_beats_more_random"]["holds"] is False
    short = report.summarise({"informed": informed[:, :3], "random": random[:, :3]}, {})["paper_observations"]
    assert short["informed_beats_more_random"]["holds"] is None  # fewer than 8 actions: not testable
    assert short["random_ahead_early"]["actions"] == [1, 2]
