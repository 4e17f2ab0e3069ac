"""studies.diagnose on small hand-made study arrays (no physics, no compilation of the loop)."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from miil_jax import model, planner
from miil_jax.learning import ML_RESTART, Learning
from studies import diagnose
from studies.results import curves

ROOT = Path(__file__).resolve().parent.parent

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


def test_perception_against_the_simulator():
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


@pytest.mark.parametrize("learning", [ML_RESTART, Learning()], ids=["ml-restart", "default"])
def test_replay_matches_the_planner_and_final_error_splits(learning):
    """The replay refits as the learning configuration says, as the planner did in the study."""
    data = _data()
    q, theta = diagnose.replay(data["pushed"], data["moved"], learning)
    state = planner.init(K, learning.start())
    for a in range(A):
        state = planner.update(state, data["pushed"][0, a], data["moved"][0, a], learning=learning)
    np.testing.assert_allclose(q[0], planner.posterior(state), atol=1e-5)
    np.testing.assert_allclose(theta[0], state.params.theta, atol=1e-5)
    report = diagnose.diagnose(data, learning)
    final = report["informed"]["final_error"]
    g = model.same_object(data["objects"][0])
    want = float(model.average_edge_error(q[0], g, data["evaluated"][0]))
    want1 = float(model.average_edge_error(q[1], g, data["evaluated"][1]))
    assert final["all"] == pytest.approx((want + want1) / 2, abs=1e-6)
    assert final["same_object_edge_share"] == pytest.approx(1 / 3)  # (0, 1) of (0,1), (0,2), (1,2)


def test_replay_learns_as_the_study_did_unless_told_otherwise(tmp_path):
    """The replay takes the study's learning from its summary.json; an option changes one field."""
    np.savez(tmp_path / "curves.npz", **_data())
    recorded = Learning(prior="directional")
    (tmp_path / "summary.json").write_text(json.dumps({"config": {"learning": recorded.as_dict()}}))
    assert diagnose.main([str(tmp_path), "--out", str(tmp_path / "a.json")]) == 0
    assert json.loads((tmp_path / "a.json").read_text())["replay_learning"] == recorded.as_dict()
    assert diagnose.main([str(tmp_path), "--out", str(tmp_path / "b.json"), "--em-start", "restart"]) == 0
    want = recorded._replace(warm_start=False).as_dict()
    assert json.loads((tmp_path / "b.json").read_text())["replay_learning"] == want
    (tmp_path / "summary.json").write_text(json.dumps({"config": {"learning": {"prior": "beta"}}}))
    assert diagnose.main([str(tmp_path), "--out", str(tmp_path / "c.json")]) == 2


def test_cli_writes_json_and_rejects_old_files(tmp_path, capsys):
    np.savez(tmp_path / "curves.npz", **_data())
    assert diagnose.main([str(tmp_path)]) == 0
    report = json.loads((tmp_path / "diagnosis.json").read_text())
    assert set(report) == {"pairs", "informed", "random", "studies", "replay_learning"}
    assert report["replay_learning"] == ML_RESTART.as_dict()  # no summary.json: a study from before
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


# ---- nothing read is trusted: every bad curves.npz is a clear error naming the file and the field


def _study(folder: Path, data=None) -> Path:
    """``folder`` holding a curves.npz of ``data`` (default: ``_data()``), as the study writes it."""
    folder.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(folder / "curves.npz", **(_data() if data is None else data))
    return folder


def _refused(folder: Path, capsys, *words) -> str:
    """``diagnose.main`` on ``folder`` exits 2 with an argparse-style message holding ``words``
    and writes nothing."""
    assert diagnose.main([str(folder)]) == 2
    err = capsys.readouterr().err
    assert "error: " in err and "Traceback" not in err
    for word in words:
        assert word in err, err
    assert not (folder / "diagnosis.json").exists()
    return err


def _changed(**changes):
    data = _data()
    for name, change in changes.items():
        data[name] = change(data[name].copy())
    return data


def _set(index, value):
    def change(x):
        x[index] = value
        return x

    return change


ZERO_SCENES = {name: np.zeros((0, *x.shape[1:]), x.dtype) for name, x in _data().items()}

BAD_ARRAYS = {
    # name: (arrays, field the message names, words it holds)
    "pushed_is_K": (_changed(pushed=_set((0, 0), K)), "pushed", ["below K = 4"]),
    "pushed_negative": (_changed(pushed=_set((1, 2), -1)), "pushed", ["at least 0"]),
    "pushed_float": (_changed(pushed=lambda x: x.astype(float)), "pushed", ["float64", "int"]),
    "float_mask": (_changed(moved=lambda x: x.astype(float)), "moved", ["float64", "bool"]),
    "int_mask": (_changed(evaluated=lambda x: x.astype(int)), "evaluated", ["int64", "bool"]),
    "nan_curve": (_changed(informed=_set((0, 2), np.nan)), "informed", ["not finite", "nan at (0, 2)"]),
    "curve_above_one": (_changed(random=_set((1, 1), 1.5)), "random", ["at most 1.0"]),
    "objects_negative": (_changed(objects=_set((2, 0), -1)), "objects", ["at least 0"]),
    "wrong_K": (_changed(moved_truth=lambda x: x[:, :, :-1]), "moved_truth", ["K = 3", "moved has K = 4"]),
    "wrong_actions": (
        _changed(informed=lambda x: x[:, :-1]),
        "random",
        ["actions + 1 = 4", "informed has actions = 2"],
    ),
    "wrong_axes": (_changed(unstable=lambda x: x[:, None]), "unstable", ["shape (4, 1)", "(scenes)"]),
    "odd_scenes": ({k: v[:3] if v.shape[0] == 4 else v for k, v in _data().items()}, "pushed", ["3 scenes"]),
    "curves_keep_a_dropped_pair": (
        _changed(unstable=_set(1, True)),
        "informed",
        ["2 trials", "leaves 1 of 2"],
    ),
    "all_unstable": (
        _changed(unstable=lambda x: ~x, informed=lambda x: x[:0], random=lambda x: x[:0]),
        "unstable",
        ["every pair had an unstable scene", "nothing to diagnose"],
    ),
    "zero_trials": (ZERO_SCENES, "pushed", ["no trials (0 scenes)", "nothing to diagnose"]),
    "zero_actions": (
        _changed(
            **{n: (lambda x: x[:, :0]) for n in ("pushed", "moved", "moved_truth", "reliable")},
            informed=lambda x: x[:, :1],
            random=lambda x: x[:, :1],
        ),
        "pushed",
        ["no actions", "nothing to diagnose"],
    ),
}


@pytest.mark.parametrize("case", BAD_ARRAYS)
def test_bad_arrays_are_refused_naming_file_and_field(tmp_path, capsys, case):
    data, field, words = BAD_ARRAYS[case]
    folder = _study(tmp_path / case, data)
    _refused(folder, capsys, str(folder), f": {field}: ", *words)


def _truncated(path):
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


def _zero_bytes(path):
    path.write_bytes(b"")


def _folder(path):
    path.unlink()
    path.mkdir()


def _missing(path):
    path.unlink()


def _npy(path):
    path.unlink()
    with open(path, "wb") as f:
        np.save(f, np.zeros(3))


def _pickled(path):
    np.savez(
        path, pushed=np.array([{"a": 1}], dtype=object), **{k: v for k, v in _data().items() if k != "pushed"}
    )


def _damaged_member(path):
    """An uncompressed archive whose ``moved`` bytes are overwritten: the zip's CRC check fails."""
    np.savez(path, **_data())
    raw = bytearray(path.read_bytes())
    at = raw.index(b"\x93NUMPY", raw.index(b"moved.npy")) + 128  # past the .npy header: the data
    raw[at : at + 16] = b"\x07" * 16
    path.write_bytes(bytes(raw))


BAD_FILES = {
    "truncated": (_truncated, ["not a readable .npz archive"]),
    "zero_bytes": (_zero_bytes, ["empty (0 bytes)"]),
    "not_a_zip": (lambda path: path.write_text("results\n"), ["not an .npz archive (no zip signature"]),
    "folder_in_place_of_file": (_folder, ["not a file"]),
    "missing": (_missing, ["not found", "run `miil study --sim physics"]),
    "npy_not_npz": (_npy, ["a single .npy array"]),
    "object_array": (_pickled, [": pushed: cannot be read", "allow_pickle"]),
    "damaged_member": (_damaged_member, [": moved: cannot be read"]),
}


@pytest.mark.parametrize("case", BAD_FILES)
def test_bad_files_are_refused_naming_the_file(tmp_path, capsys, case):
    damage, words = BAD_FILES[case]
    folder = _study(tmp_path / case)
    damage(folder / "curves.npz")
    _refused(folder, capsys, str(folder / "curves.npz"), *words)


def test_a_file_for_the_study_folder_is_refused(tmp_path, capsys):
    folder = _study(tmp_path / "s")
    assert diagnose.main([str(folder / "curves.npz")]) == 2
    assert f"{folder / 'curves.npz'}: not a folder" in capsys.readouterr().err


def test_the_layout_reads_every_study_in_docs_results():
    found = sorted((ROOT / "docs" / "results").glob("*/curves.npz"))
    assert found
    for path in found:
        data = curves.load(path.parent, ["pushed", "unstable", *curves.ERRORS])
        assert data.sizes["scenes"] == 2 * (data.sizes["scenes"] // 2) and data.sizes["K"] > 0
    data = diagnose.load(ROOT / "docs" / "results" / "physics-cpu-4trials")
    assert data.sizes == {"trials": 4, "actions": 10, "scenes": 8, "K": 30} and set(data) >= set(
        curves.PHYSICS_LABELS
    )


def test_strict_json_null_with_a_reason(tmp_path):
    """Every segment its own object: no same-object edge, so nothing to average (NaN before)."""
    data = _data()
    data["objects"] = np.array([[1, 2, 3, 0]] * 4)
    data["evaluated"][:] = True
    folder = _study(tmp_path / "s", data)
    assert diagnose.main([str(folder)]) == 0

    def no_constants(name):
        raise AssertionError(f"{name} in diagnosis.json")

    report = json.loads((folder / "diagnosis.json").read_text(), parse_constant=no_constants)
    final = report["informed"]["final_error"]
    assert final["same_object_edges"] is None and final["same_object_edge_share"] == 0.0
    assert final["same_object_edges_why"] == "no two evaluated segments of one object"
    assert (
        report["informed"]["pushed_targets"]["success_when_left_out_why"]
        == "every push was at an evaluated segment"
    )
    for policy in ("informed", "random"):  # every null has its reason next to it
        for part in report[policy].values():
            if isinstance(part, dict):
                assert all(k + "_why" in part for k, v in part.items() if v is None), part


def test_a_computed_nan_is_null_with_its_reason(monkeypatch):
    """Should EM's estimate come out NaN, the report says null and why, never a bare NaN."""
    real = diagnose.replay

    def nan_theta(pushed, moved, learning):
        q, theta = real(pushed, moved, learning)
        return q, np.full(theta.shape, np.nan)

    monkeypatch.setattr(diagnose, "replay", nan_theta)
    co = diagnose.diagnose(_data())["informed"]["co_motion"]
    assert co["em_theta_final_mean"] == [[None, None], [None, None]]
    assert co["em_theta_final_mean_why"].startswith("computed nan")
    json.dumps(co, allow_nan=False)


def test_output_symlink_is_replaced_and_its_target_left_alone(tmp_path, capsys):
    folder = _study(tmp_path / "s")
    victim = tmp_path / "victim.txt"
    victim.write_text("keep me\n")
    (folder / "diagnosis.json").symlink_to(victim)
    assert diagnose.main([str(folder)]) == 0
    assert victim.read_text() == "keep me\n"
    out = folder / "diagnosis.json"
    assert not out.is_symlink() and json.loads(out.read_text())["pairs"] == 2
    assert [p.name for p in folder.iterdir() if p.name.endswith(".tmp")] == []  # no temporary left
    (tmp_path / "outdir").mkdir()
    assert diagnose.main([str(folder), "--out", str(tmp_path / "outdir")]) == 2  # --out a folder
    assert "it is a folder" in capsys.readouterr().err
    assert diagnose.main([str(folder), "--out", str(folder / "curves.npz")]) == 2
    assert "is a study's curves.npz" in capsys.readouterr().err
    # A missing folder is refused, never created (issue 21); an existing one takes the file.
    assert diagnose.main([str(folder), "--out", str(tmp_path / "new" / "deeper" / "d.json")]) == 2
    assert f"{tmp_path / 'new' / 'deeper'} does not exist" in capsys.readouterr().err
    assert not (tmp_path / "new").exists()
    (tmp_path / "new").mkdir()
    assert diagnose.main([str(folder), "--out", str(tmp_path / "new" / "d.json")]) == 0
    assert json.loads((tmp_path / "new" / "d.json").read_text())["pairs"] == 2


def test_miil_diagnose_subprocess_error_is_argparse_style(tmp_path):
    folder = _study(tmp_path / "s")
    _truncated(folder / "curves.npz")
    miil = Path(sys.executable).with_name("miil")
    done = subprocess.run([str(miil), "diagnose", str(folder)], capture_output=True, text=True, timeout=120)
    assert done.returncode == 2, done.stderr
    assert f"miil diagnose: error: {folder / 'curves.npz'}: not a readable .npz archive" in done.stderr
    assert "Traceback" not in done.stderr and not (folder / "diagnosis.json").exists()
