"""The physics study as a whole: a tiny study end to end, the trial batch's sharding and chunks,
checkpoints and --resume. Split from test_physics.py so that CI's two workers share the MJX work
(`--dist loadfile` keeps a file on one worker).
"""

from __future__ import annotations

import json

import numpy as np
import pytest

mujoco = pytest.importorskip("mujoco")
mjx = pytest.importorskip("mujoco.mjx")
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from robots import description  # noqa: E402

# noqa: E402

# MJX broadcasts implicitly (conftest.mjx_rank_promotion): every test here runs under 'allow'.
pytestmark = pytest.mark.usefixtures("mjx_rank_promotion")


@pytest.fixture(scope="module")
def arm_model():
    model = description.load_arm_model()
    return model, description.arm_index(model), description.arm_chain(model)


# ---------------------------------------------------------------------------------------------
# Tiny study end to end


ENGINES = [
    "mujoco",  # the native engine: seconds
    pytest.param("mjx", marks=pytest.mark.slow),  # ~3 CPU-minutes of MJX compile (run `-m slow`)
]


@pytest.mark.parametrize("engine", ENGINES)
def test_tiny_study_end_to_end(tmp_path, engine):
    """`miil study --sim physics` (perception movement, the default) with 2 trials and 2 actions, on
    either engine."""
    from studies import cli

    argv = "study --sim physics --trials 2 --actions 2 --segments 8 --width 16 --height 12 --frames 1"
    argv = [*argv.split(), "--engine", engine, "--no-progress", "--out", str(tmp_path)]
    assert cli.main(argv) == 0
    for name in ("curves.csv", "curves.npz", "summary.json", "errors.png", "physics.json", "frame_01.png"):
        assert (tmp_path / name).exists(), name
    with open(tmp_path / "summary.json") as f:
        saved = json.load(f)
    assert "paired_ttest" in saved and "mean_error" in saved
    assert saved["config"]["movement"] == "perception" and saved["config"]["engine"] == engine
    curves = np.load(tmp_path / "curves.npz")
    assert curves["informed"].shape == (2, 3) and curves["random"].shape == (2, 3)
    assert np.isfinite(curves["informed"]).all() and np.isfinite(curves["random"]).all()
    # Per scene (both policies, 4 scenes): ground-truth object of each segment, which ones count.
    assert curves["objects"].shape == (4, 8) and curves["evaluated"].shape == (4, 8)
    assert curves["reliable"].shape == curves["moved"].shape == (4, 2, 8)
    assert (curves["objects"][curves["evaluated"]] > 0).all()  # the table (0) is never evaluated
    with open(tmp_path / "physics.json") as f:
        physics = json.load(f)
    assert physics["pairs_dropped"] == 0
    assert set(physics["push_outcomes"]) == {"informed", "random"}
    # Perception's movement against the simulator's: 4 scenes x 2 actions x the evaluated segments.
    # One push moves one object (of 4), so most segments did not move; a tracked centre of an unmoved
    # segment jitters by millimetres (voxel 8 mm), well below the 2 cm threshold, so false
    # positives must be rare.
    acc = physics["movement_vs_truth"]
    assert acc["segment_actions"] > 0
    assert acc["false_positive_rate"] is not None and acc["false_positive_rate"] <= 0.1


# ---------------------------------------------------------------------------------------------
# Sharding and chunking of the trial batch

_SHARD_CHECK = """
import jax, jax.numpy as jnp, numpy as np
from sims.physics import batch
sharding, n = batch.device_sharding()
assert n == 2, n
keys = jax.random.split(jax.random.key(0), 3)
size = batch.chunk_size(3, 0, n)
assert size == 4, size
padded = jax.device_put(batch.pad_batch(keys, size), sharding)
out = jax.jit(jax.vmap(lambda k: jax.random.uniform(k)), out_shardings=sharding)(padded)
assert len(out.sharding.device_set) == 2
shards = sorted(s.data.shape[0] for s in out.addressable_shards)
assert shards == [2, 2], shards
ref = jax.vmap(lambda k: jax.random.uniform(k))(keys)
np.testing.assert_array_equal(np.asarray(out)[:3], np.asarray(ref))
print("ok")
"""


def _two_device_env():
    import os

    environ = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu")
    environ["PYTHONPATH"] = os.pathsep.join(filter(None, [os.getcwd(), environ.get("PYTHONPATH")]))
    return environ


@pytest.mark.parametrize(
    "option, value",
    [("--time-limit", "nan"), ("--time-limit", "inf"), ("--settle-time", "nan"), ("--retract-time", "inf")],
)
def test_a_time_option_that_is_no_number_of_seconds_is_refused_in_one_line(tmp_path, capsys, option, value):
    """The audit of issue 34: ``--time-limit nan`` was no time limit at all (the study ran whole), and a
    NaN or infinite settle or retract time "Out of range float values are not JSON compliant"."""
    from studies import cli

    out = tmp_path / "o"
    argv = [*"study --sim physics --trials 1 --actions 1".split(), option, value, "--out", str(out)]
    with pytest.raises(SystemExit) as e:  # argparse's error: exit 2 with the message
        cli.main(argv)
    assert e.value.code == 2
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert last == f"miil study: error: {option} must be a finite number of seconds >= 0; got {float(value)}"
    assert not out.exists()


def test_the_options_are_frozen_whole_with_the_commands_defaults():
    """``miil study --sim physics`` freezes its options once (``PhysicsOptions.from_args``): with no
    options they are ``PhysicsOptions()``; a namespace missing one is refused, not filled in."""
    import argparse
    import dataclasses

    from studies import cli
    from studies.physics_study import PhysicsOptions

    parser = cli._study_parser("physics")
    parsed = PhysicsOptions.from_args(parser.parse_args(["--sim=physics"]))
    assert parsed == PhysicsOptions()
    assert {f.name for f in dataclasses.fields(PhysicsOptions)} == set(vars(parser.parse_args([])))
    opts = PhysicsOptions.from_args(parser.parse_args("--sim=physics --ttest 3 2 --push legacy".split()))
    assert opts.ttest == (3, 2) and opts.push == "legacy" and hash(opts)
    with pytest.raises(TypeError, match="missing"):
        PhysicsOptions.from_args(argparse.Namespace(trials=2, actions=2))


def test_trial_batch_is_padded_and_sharded_over_two_devices():
    import subprocess
    import sys

    env_vars = _two_device_env()
    run = subprocess.run([sys.executable, "-c", _SHARD_CHECK], env=env_vars, capture_output=True, text=True)
    assert run.returncode == 0, run.stderr[-3000:]
    assert run.stdout.strip().endswith("ok")


def test_batch_chunks_and_padding():
    from sims.physics import batch

    assert batch.chunk_size(6, 0, 4) == 8
    assert batch.chunk_size(6, 4, 1) == 4
    assert batch.chunk_size(6, 3, 2) == 4
    assert batch.chunk_size(2, 16, 1) == 2
    np.testing.assert_array_equal(batch.pad_batch(np.arange(3), 5), [0, 1, 2, 0, 1])
    with pytest.raises(ValueError):
        batch.chunk_size(6, -1, 1)
    with pytest.raises(ValueError):
        batch.pad_batch(np.arange(3), 2)


def test_chunks_cut_to_the_fewest_actions():
    """A --time-limit can leave a later chunk with fewer actions; every trial is then cut to them."""
    from sims.physics import batch

    def chunk(trials, actions, fill):
        return {
            "errors": np.full((trials, actions + 1), fill),
            "stopped": np.zeros((trials, actions), bool),
            "moved": np.zeros((trials, actions, 5), bool),
            "unstable": np.zeros(trials, bool),
            "evaluated": np.ones((trials, 5), bool),
        }

    result, done = batch.combine_chunks([chunk(2, 4, 1.0), chunk(3, 2, 2.0)])
    assert done == 2
    assert result["errors"].shape == (5, 3) and result["moved"].shape == (5, 2, 5)
    assert result["evaluated"].shape == (5, 5) and result["unstable"].shape == (5,)
    np.testing.assert_array_equal(result["errors"][:, 0], [1, 1, 2, 2, 2])


def test_push_outcomes_per_policy():
    from studies.results import physics_metrics

    pushed = np.array([[0, 0, 1], [2, 1, 0]])  # trial 0 informed, trial 1 random
    moved = np.zeros((2, 3, 3), bool)
    moved[0, 0, 0] = moved[1, :, :] = True  # informed: its first push moved the pushed segment
    result = {
        "pushed": pushed,
        "moved": moved,
        "moved_truth": moved,
        "stopped": np.array([[True, True, False], [False, False, False]]),
    }
    out = physics_metrics.push_outcomes(result, 1)
    assert out["informed"]["stopped"] == pytest.approx(2 / 3)
    assert out["informed"]["pushed_segment_moved"] == pytest.approx(1 / 3)
    assert out["informed"]["same_segment_as_before"] == pytest.approx(1 / 2)
    assert out["random"] == {
        "stopped": 0.0, "pushed_segment_moved": 1.0, "pushed_segment_moved_truth": 1.0,
        "same_segment_as_before": 0.0,
    }  # fmt: skip


@pytest.mark.slow
def test_tiny_study_on_two_devices_in_chunks(tmp_path):
    """The study with 2 host devices and --batch 2 (two chunks of 2 scenes, one per device)."""
    import subprocess
    import sys

    argv = "study --sim physics --trials 2 --actions 1 --segments 8 --width 16 --height 12 --frames 0"
    argv = [*argv.split(), "--engine", "mjx", "--batch", "2", "--no-progress", "--out", str(tmp_path)]
    code = f"from studies import cli; raise SystemExit(cli.main({argv!r}))"
    run = subprocess.run([sys.executable, "-c", code], env=_two_device_env(), capture_output=True, text=True)
    assert run.returncode == 0, run.stderr[-3000:]
    with open(tmp_path / "physics.json") as f:
        physics = json.load(f)
    assert physics["chunk_scenes"] == 2 and len(physics["init_s"]) == 2
    assert len(physics["devices"]) == 2


# ---------------------------------------------------------------------------------------------
# Checkpoints and --resume (studies.results.outputs)


@pytest.mark.parametrize("engine", ENGINES)
def test_study_resumes_from_its_checkpoints_with_identical_results(tmp_path, monkeypatch, engine):
    """`--resume` from a checkpoint taken mid-chunk (after action 1 of 2) and from one taken at the
    chunk's end writes what the uninterrupted run wrote (equal arrays), and a run interrupted while
    writing keeps its checkpoint (exit code 130). The checkpoints are the uninterrupted run's own,
    copied aside as it saves them, so that the test runs 3 actions in all; the options are those of
    test_tiny_study_end_to_end, whose compiled loop is reused (cached per env and loop config).
    On the native engine the checkpoint holds MuJoCo's float64 state beside the JAX loop state. MJX:
    slow (3 MJX actions: about 4 minutes on a busy 2-core CPU)."""
    import shutil

    from studies import cli
    from studies.results import frames, outputs

    argv = "study --sim physics --trials 2 --actions 2 --segments 8 --width 16 --height 12 --frames 1"
    argv = [*argv.split(), "--engine", engine, "--no-progress", "--checkpoint-every", "1"]
    whole = tmp_path / "whole"
    write, write_frames, saved = outputs.write_checkpoint, frames.write_frames, []

    def write_and_copy(folder, arrays, manifest):
        write(folder, arrays, manifest)
        saved.append(tmp_path / f"checkpoint{len(saved)}")
        shutil.copytree(folder, saved[-1])

    monkeypatch.setattr(outputs, "write_checkpoint", write_and_copy)
    assert cli.main([*argv, "--out", str(whole)]) == 0
    monkeypatch.setattr(outputs, "write_checkpoint", write)
    assert len(saved) == 2 and not outputs.partial_dir(whole).exists()

    def results(folder):
        curves = np.load(folder / "curves.npz")
        summary = json.loads((folder / "summary.json").read_text())
        return sorted(p.name for p in folder.iterdir()), {n: curves[n] for n in curves.files}, summary

    reference = results(whole)

    def interrupted(*args):
        raise KeyboardInterrupt

    for i, done in ((0, 1), (1, None)):  # the checkpoint; actions done in the chunk under way
        cut = tmp_path / f"cut{i}"
        partial = outputs.partial_dir(cut)
        shutil.copytree(saved[i], partial / outputs.CHECKPOINT)  # as an interrupted run leaves it
        manifest = outputs.read_checkpoint_manifest(partial / outputs.CHECKPOINT)
        assert (manifest["progress"]["carry"] or {}).get("done") == done
        with pytest.raises(SystemExit) as refused:  # other options: refused, the checkpoint kept
            cli.main([*argv, "--seed", "1", "--resume", "--out", str(cut)])
        assert refused.value.code == 2 and partial.exists()
        if i == 1:  # Ctrl-C while writing the results: nothing in --out, the checkpoint kept
            monkeypatch.setattr(frames, "write_frames", interrupted)
            assert cli.main([*argv, "--resume", "--out", str(cut)]) == 130
            monkeypatch.setattr(frames, "write_frames", write_frames)
            assert not cut.exists() and outputs.read_checkpoint_manifest(partial / outputs.CHECKPOINT)
        assert cli.main([*argv, "--resume", "--out", str(cut)]) == 0
        assert not partial.exists()
        files, curves, summary = results(cut)
        assert files == reference[0] and summary == reference[2] and curves.keys() == reference[1].keys()
        for name, x in curves.items():
            assert np.array_equal(x, reference[1][name], equal_nan=x.dtype.kind == "f"), name
        assert json.loads((cut / "physics.json").read_text())["resumed"] is True


def test_run_batches_resumes_from_every_checkpoint(arm_model, tmp_path, monkeypatch):
    """`batch.run_batches` with a stand-in loop (no physics: seconds), 5 scenes in chunks of 2 and
    3 actions, resumed from each of its 9 checkpoints (after every action and every chunk, each
    through the files `studies.results.outputs` writes), returns exactly what the uninterrupted run
    returned. The stand-in's state holds what makes the real one hard to save: MJX data (whose
    tree structure shows objects' addresses), a PRNG key and a weakly typed counter (which must not
    make the step compile again for a restored state)."""
    from typing import NamedTuple

    from sims.physics import batch, loop
    from studies.results import outputs

    k = 5
    model = mjx.put_model(arm_model[0])

    class Seg(NamedTuple):
        centers: jax.Array
        valid: jax.Array

    class Ep(NamedTuple):
        segmentation: Seg

    class Carry(NamedTuple):
        episode: Ep
        g: jax.Array
        evaluated: jax.Array
        data: object
        steps: object
        key: jax.Array

    def make_loop(env_obj, cfg):
        def init(key):
            k1, k2 = jax.random.split(key)
            c = jax.random.uniform(k1, (k, 3))
            data = mjx.make_data(model)
            return Carry(Ep(Seg(c, c[:, 0] > 0.2)), jnp.arange(k) % 3, c[:, 1] > 0.3, data, 0, k2)

        def act(carry, informed):
            traced.append(1)
            key, k1, k2 = jax.random.split(carry.key, 3)
            moved = jax.random.uniform(k1, (k,)) < 0.5
            seg = carry.episode.segmentation
            seg = seg._replace(centers=seg.centers + 0.01 * moved[:, None])
            data = carry.data.replace(qpos=carry.data.qpos + 0.1)
            carry = carry._replace(episode=Ep(seg), data=data, steps=carry.steps + 1, key=key)
            noise = jax.random.uniform(k2, (k,))
            record = loop.Record(**{f: noise for f in loop.Record._fields})._replace(
                error=seg.centers.mean() + informed, pushed=jnp.argmax(noise), moved=moved,
                unstable=noise[0] > 2, action=jnp.arange(6.0) * data.qpos[0], stopped=noise[1] > 0.5,
                max_force=noise[2],
            )  # fmt: skip
            return carry, record

        return init, act, lambda carry: carry.episode.segmentation.centers.sum()

    monkeypatch.setattr(loop, "make_loop", make_loop)
    keys = jax.random.split(jax.random.key(3), k)
    informed = jnp.arange(k) < 2
    env_obj, cfg = object(), ("stand-in", 1)  # a cache entry of their own
    saved, traced = [], []

    def save(arrays, meta):
        saved.append(tmp_path / f"checkpoint{len(saved)}")
        outputs.write_checkpoint(saved[-1], arrays, {"config": {}, "progress": meta})

    run = dict(batch=2, progress=False, checkpoint_every=1)
    whole = batch.run_batches(env_obj, cfg, keys, informed, 3, save=save, **run)
    assert len(saved) == 3 * 3  # per chunk: after actions 1 and 2, and at its end

    def same(a, b):
        assert a.keys() == b.keys()
        for name, x in a.items():
            if name == "frames":
                assert len(x) == len(b[name]) == 4
                for fa, fb in zip(x, b[name], strict=True):
                    assert fa.keys() == fb.keys() and all(np.array_equal(fa[n], fb[n]) for n in fa), name
            else:
                assert np.array_equal(x, b[name]), name

    def resumed(folder, change=None):
        arrays, manifest = outputs.read_checkpoint(folder)
        if change:
            change(manifest["progress"])
        resume = (arrays, manifest["progress"])
        return batch.run_batches(env_obj, cfg, keys, informed, 3, resume=resume, **run)

    assert len(traced) == 1
    for folder in saved:
        same(resumed(folder), whole)
    assert len(traced) == 1  # a restored state has the types of a computed one: no new compile
    with pytest.raises(ValueError, match="structured unlike"):
        resumed(saved[0], lambda meta: meta["carry"].update(treedef="another structure"))

    # Issue 34, cases 6 and 11: a checkpoint edited by hand (still a valid npz) is refused in one line
    # naming the array, before anything runs: it used to crash later (KeyError 'chunk0.errors'; "every
    # trial produced an unstable physics state"; matplotlib's "Data cannot be log-scaled" for NaN).
    def edited(folder, edit):
        arrays, manifest = outputs.read_checkpoint(folder)
        arrays = dict(arrays)
        edit(arrays, manifest["progress"])
        resume = (arrays, manifest["progress"])
        return batch.run_batches(env_obj, cfg, keys, informed, 3, resume=resume, **run)

    def shift(key, by):
        return lambda a, m: a.update({key: a[key] + by})

    finished, midway = saved[5], saved[4]  # after chunk 1 (2 chunks done); during chunk 1 (1 done)
    cases = [
        (finished, lambda a, m: a.pop("chunk0.errors"), r"the array chunk0.errors is missing"),
        (finished, lambda a, m: a.update({"chunk1.moved": a["chunk1.moved"][:, :, :2]}),
         r"chunk1.moved has shape \(2, 3, 2\), not \(2, 3, 5\)"),
        (finished, lambda a, m: a.update({"chunk0.unstable": np.zeros(7, bool)}), r"chunk0.unstable has"),
        (finished, lambda a, m: a.update({"chunk0.errors": np.full_like(a["chunk0.errors"], np.nan)}),
         r"chunk0.errors holds NaN or infinite errors"),
        (finished, lambda a, m: a.update({"chunk0.pushed": a["chunk0.pushed"].astype(str)}), r"not numbers"),
        # the audit of issue 34: a float or out-of-range pushed segment was NumPy's IndexError traceback
        # (or, negative, silently another segment's record)
        (finished, shift("chunk0.pushed", 0.5), r"chunk0.pushed has dtype float64, not integers"),
        (finished, shift("chunk1.pushed", 99), r"chunk1.pushed holds"),
        (finished, shift("chunk0.pushed", -9), r"not segment indices in 0..5-1"),
        (midway, shift("record.pushed", -99), r"record.pushed holds -99"),
        (finished, lambda a, m: m.update(chunks=1), r"2 chunks done|1 chunks done but the next scene is 4"),
        (finished, lambda a, m: m.update(actions="3"), r"progress actions is '3'"),
        (finished, lambda a, m: a.pop("frame2.centers"), r"the array frame2.centers is missing"),
        (midway, lambda a, m: a.pop("record.moved"), r"record.moved is missing"),
        (midway, lambda a, m: a.update({"errors": a["errors"][:1]}), r"the array errors .* missing or not"),
        (midway, lambda a, m: a.pop("carry.0"), r"the array carry.0 \(the loop state\) is missing"),
    ]  # fmt: skip
    for folder, edit, words in cases:
        with pytest.raises(ValueError, match=rf"the checkpoint cannot be resumed: .*{words}") as e:
            edited(folder, edit)
        assert "\n" not in str(e.value)
    assert len(traced) == 1  # refused before anything ran

    # Case 8: a time limit that passes before any action began was "need at least one array to stack".
    with pytest.raises(ValueError, match=r"time_limit \(--time-limit\) of 1e-09 s passed before the first"):
        batch.run_batches(env_obj, cfg, keys, informed, 3, time_limit=1e-9, **run)
