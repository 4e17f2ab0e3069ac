"""studies.diagnose on small hand-made study arrays (no physics, no compilation of the loop)."""

import json

import numpy as np
import pytest

from miil_jax import model, planner
from studies import diagnose

K, A = 4, 3


def _data():
    """2 trials per policy (rows 0-1 informed, 2-3 random); objects: segments {0, 1} | {2} | table."""
    objects = np.array([[1, 1, 2, 0]] * 4)
    evaluated = np.array([[True, True, True, False]] * 4)
    pushed = np.array([[0, 0, 3], [0, 2, 1], [1, 2, 0], [3, 3, 3]])
    moved = np.zeros((4, A, K), bool)
    moved[0, 0, [0, 1]] = True  # success; the other segment of its object moved
    moved[0, 1, [0, 1, 2]] = True  # success; a segment of another object moved too
    moved[1, 1, [2]] = True  # success
    moved[2, 0, [1, 0]] = True  # success
    moved[2, 2, [0]] = True  # success; its partner did not move
    reliable = np.ones((4, A, K), bool)
    reliable[3, :, 3] = False
    errors = np.array([[0.5, 0.4, 0.3, 0.3], [0.5, 0.5, 0.2, 0.2], [0.5, 0.3, 0.3, 0.1], [0.5] * 4])
    return {
        "pushed": pushed, "moved": moved, "moved_truth": moved.copy(), "reliable": reliable,
        "objects": objects, "evaluated": evaluated, "unstable": np.zeros(4, bool),
        "informed": errors[:2], "random": errors[2:],
    }  # fmt: skip
    # The simulator also moved segments 0 and 3 when trial 0 pushed 3 (action 2); perception saw
    # neither: the pushed segment missed in 1 of 6 informed pushes, 1 of 4 other movements missed.
    data = _data()
    data["moved_truth"][0, 2, [0, 3]] = True
    seen = diagnose.diagnose(data)["informed"]["perception_vs_simulator"]
    assert seen["pushed_segment_missed"] == pytest.approx(1 / 6)
    assert seen["miss_rate"] == pytest.approx(1 / 4) and seen["false_positive_rate"] == 0.0


def test_counts_and_rates_by_hand():
    report = diagnose.diagnose(_data())
    inf, rnd = report["informed"], report["random"]
    assert report["pairs"] == 2
    assert inf["successes_per_trial"] == 1.5 and rnd["successes_per_trial"] == 1.0
    # Informed: trial 0 succeeds at actions 1, 2 (errors 0.4, 0.3); trial 1 at action 2 (0.2).
    assert inf["error_after_successes"] == [
        {"successes": 0, "trials": 2, "error": 0.5},
        {"successes": 1, "trials": 2, "error": pytest.approx(0.3)},
        {"successes": 2, "trials": 1, "error": pytest.approx(0.3)},
    ]
    # Random: trial 2 succeeds at 1 and 3; trial 3 (always the table) never.
    assert [r["trials"] for r in rnd["error_after_successes"]] == [2, 1, 1]
    targets = inf["pushed_targets"]
    assert targets["evaluated"] == pytest.approx(5 / 6) and targets["table"] == pytest.approx(1 / 6)
    assert rnd["pushed_targets"]["table"] == 0.5 and rnd["pushed_targets"]["unreliable_at_push"] == 0.5
    # Informed successes on evaluated segments: (0 pushed: 1 same moved, 2 diff moved once of 2),
    # (2 pushed: 0 and 1 are different and did not move).
    seen = inf["co_motion"]["seen"]
    assert seen["same_object"] == 1.0 and seen["different_object"] == pytest.approx(1 / 4)
    assert seen["pairs"] == [2, 4]
    assert rnd["co_motion"]["seen"]["same_object"] == pytest.approx(1 / 2)
    # moved_truth = moved here: perception agrees with the simulator everywhere.
    assert inf["perception_vs_simulator"] == {
        "false_positive_rate": 0.0, "miss_rate": 0.0, "pushed_segment_missed": 0.0
    }  # fmt: skip
    # Informed pushes at evaluated segments: trial 0: obj 1 first (moved), obj 1 after a success
    # (moved); trial 1: obj 1 first (failed), obj 2 first (moved), obj 1 after only failures (failed).
    hist = inf["object_history"]
    assert hist["share_first_push_at_object"] == pytest.approx(3 / 5)
    assert hist["success_first_push_at_object"] == pytest.approx(2 / 3)
    assert hist["success_after_only_failures"] == 0.0 and hist["success_after_a_success"] == 1.0


def test_replay_matches_the_planner_and_final_error_splits():
    data = _data()
    q, theta = diagnose.replay(data["pushed"], data["moved"])
    state = planner.init(K)
    for a in range(A):
        state = planner.observe(state, data["pushed"][0, a], data["moved"][0, a])
    np.testing.assert_allclose(q[0], planner.posterior(state), atol=1e-5)
    np.testing.assert_allclose(theta[0], state.params.theta, atol=1e-5)
    report = diagnose.diagnose(data)
    final = report["informed"]["final_error"]
    g = model.same_object(data["objects"][0])
    want = float(model.average_edge_error(q[0], g, data["evaluated"][0]))
    want1 = float(model.average_edge_error(q[1], g, data["evaluated"][1]))
    assert final["all"] == pytest.approx((want + want1) / 2, abs=1e-6)
    assert final["same_object_edge_share"] == pytest.approx(1 / 3)  # (0, 1) of (0,1), (0,2), (1,2)


def test_cli_writes_json_and_rejects_old_files(tmp_path, capsys):
    np.savez(tmp_path / "curves.npz", **_data())
    assert diagnose.main([str(tmp_path)]) == 0
    report = json.loads((tmp_path / "diagnosis.json").read_text())
    assert set(report) == {"pairs", "informed", "random", "studies"}
    (tmp_path / "b").mkdir()
    np.savez(tmp_path / "b" / "curves.npz", **_data())
    assert diagnose.main([str(tmp_path), str(tmp_path / "b"), "--out", str(tmp_path / "both.json")]) == 0
    both = json.loads((tmp_path / "both.json").read_text())
    assert both["pairs"] == 4 and both["informed"]["successes_per_trial"] == 1.5
    assert both["informed"]["object_history"] == report["informed"]["object_history"]
    old = {k: v for k, v in _data().items() if k != "objects"}  # a study before the labels
    np.savez(tmp_path / "curves.npz", **old)
    assert diagnose.main([str(tmp_path)]) == 0
    partial = json.loads((tmp_path / "diagnosis.json").read_text())
    assert "objects" in partial["note"] and "object_history" not in partial["informed"]
    assert partial["informed"]["error_after_successes"] == report["informed"]["error_after_successes"]
    np.savez(tmp_path / "curves.npz", **{k: v for k, v in old.items() if k != "pushed"})
    assert diagnose.main([str(tmp_path)]) == 2
    assert "lacks pushed" in capsys.readouterr().err
    assert diagnose.main([str(tmp_path / "missing")]) == 2
    assert diagnose.main([str(tmp_path), str(tmp_path / "b")]) == 2  # several need --out
    assert "--out is required" in capsys.readouterr().err


def test_miil_diagnose_command(tmp_path, capsys):
    from studies import cli

    np.savez(tmp_path / "curves.npz", **_data())
    assert cli.main(["diagnose", str(tmp_path)]) == 0
    assert "successful pushes per trial" in capsys.readouterr().out
    assert (tmp_path / "diagnosis.json").exists()
    with pytest.raises(SystemExit):  # argparse's error: exit 2 with the message
        cli.main(["diagnose", str(tmp_path / "missing")])
    assert "not found" in capsys.readouterr().err
