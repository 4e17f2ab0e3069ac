"""Results on disk (``studies.results.outputs``): all-or-nothing output folders, no silent overwrite,
``--out`` checked before the work, strict JSON, and Ctrl-C during each phase of ``miil study``."""

from __future__ import annotations

import json
import os
import re
import selectors
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from sims import abstract
from studies import abstract_study, cli, options, seeds
from studies.results import outputs, report

ROOT = Path(__file__).resolve().parent.parent
KEYS = {"config": {}, "progress": {}}  # what a checkpoint manifest holds (outputs.CHECKPOINT_KEYS)
STUDY = "study --trials 4 --actions 5 --objects 3 --segments 8 --no-progress".split()


def _snapshot(folder: Path) -> dict:
    """Every file of ``folder`` (relative name -> bytes)."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def _strict(text: str):
    """``json.loads`` that refuses NaN and infinities."""

    def refuse(name):
        raise AssertionError(f"non-standard JSON constant {name}")

    return json.loads(text, parse_constant=refuse)


def _no_work(monkeypatch):
    """Makes the abstract study fail loudly if it ever starts."""

    def started(*args, **kwargs):
        raise AssertionError("the study started")

    monkeypatch.setattr(abstract, "run_cells", started)


# ------------------------------------------------------------------------------ item 1: atomic
def test_output_dir_appears_complete_or_not_at_all(tmp_path):
    out = tmp_path / "out"
    with outputs.output_dir(out) as work:
        (work / "a.txt").write_text("new")
        assert not out.exists() and work.parent == tmp_path and work.name.startswith(".out.tmp-")
    assert _snapshot(out) == {"a.txt": b"new"} and os.listdir(tmp_path) == ["out"]
    for failure in (RuntimeError, KeyboardInterrupt):  # the old results stay, nothing is left over
        with pytest.raises(failure), outputs.output_dir(out, overwrite=True) as work:
            (work / "b.txt").write_text("half")
            raise failure
        assert _snapshot(out) == {"a.txt": b"new"} and os.listdir(tmp_path) == ["out"]
    with outputs.output_dir(out, overwrite=True) as work:  # replaced whole: a.txt does not survive
        (work / "b.txt").write_text("newer")
    assert _snapshot(out) == {"b.txt": b"newer"} and os.listdir(tmp_path) == ["out"]


def test_files_are_replaced_atomically_and_a_symlink_is_replaced_not_followed(tmp_path):
    target = tmp_path / "target.txt"
    target.write_text("keep")
    link = tmp_path / "link.txt"
    link.symlink_to(target)
    outputs.write_text(link, "new")
    assert not link.is_symlink() and link.read_text() == "new" and target.read_text() == "keep"
    with pytest.raises(RuntimeError), outputs.atomic_path(tmp_path / "x.npz") as tmp:
        assert tmp.suffix == ".npz" and tmp.parent == tmp_path
        np.savez(tmp, a=np.arange(3))
        raise RuntimeError
    assert sorted(os.listdir(tmp_path)) == ["link.txt", "target.txt"]


def test_a_failed_study_leaves_the_old_results(tmp_path, monkeypatch):
    """`miil study` and `miil validate` write all or nothing: a failure while writing (here the
    figure) leaves --out as it was."""
    out = tmp_path / "out"
    out.mkdir()
    (out / "old.txt").write_text("old")

    def broken(*args, **kwargs):
        raise RuntimeError("disk full")

    monkeypatch.setattr(report, "plot_curves", broken)
    with pytest.raises(RuntimeError, match="disk full"):
        cli.main([*STUDY, "--out", str(out), "--overwrite"])
    assert _snapshot(out) == {"old.txt": b"old"} and os.listdir(tmp_path) == ["out"]
    from studies import validate

    monkeypatch.setattr(validate, "_run_k", lambda k, args, bar: [{"k": k, "step": 0}])  # no compute
    monkeypatch.setattr(validate, "summarise", broken)  # after validate.csv is written
    argv = "validate --min-k 3 --max-k 3 --trials 1 --actions 1 --no-progress --no-figures".split()
    with pytest.raises(RuntimeError, match="disk full"):
        cli.main([*argv, "--out", str(out), "--overwrite"])
    assert _snapshot(out) == {"old.txt": b"old"} and os.listdir(tmp_path) == ["out"]


# ------------------------------------------------------------------- item 2: no silent overwrite
@pytest.mark.parametrize("command", ["study", "validate", "view"])
def test_a_non_empty_out_needs_overwrite(tmp_path, capsys, monkeypatch, command):
    if command == "view":
        pytest.importorskip("mujoco")
    _no_work(monkeypatch)
    out = tmp_path / "out"
    out.mkdir()
    (out / "old.txt").write_text("old")
    argv = STUDY if command == "study" else [command]
    with pytest.raises(SystemExit) as e:
        cli.main([*argv, "--out", str(out)])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert f"miil {command}: error: --out {out} is not empty: pass --overwrite" in err
    assert _snapshot(out) == {"old.txt": b"old"}
    with pytest.raises(SystemExit):
        cli.main([*argv, "--help"])
    assert "--overwrite" in capsys.readouterr().out


# -------------------------------------------------------------- item 3: --out checked first
def test_out_is_checked_before_any_work(tmp_path, capsys, monkeypatch):
    _no_work(monkeypatch)
    afile = tmp_path / "file"
    afile.write_text("x")
    locked = tmp_path / "locked"
    locked.mkdir()
    real_access = os.access
    monkeypatch.setattr(os, "access", lambda p, mode: False if Path(p) == locked else real_access(p, mode))
    cases = {
        afile: "is a file, not a folder",
        afile / "sub" / "out": f"{afile} is a file, not a folder",
        locked / "out": f"cannot write in {locked}",
    }
    link = tmp_path / "link"
    link.symlink_to(locked)
    cases[link] = "is a symbolic link"
    for out, message in cases.items():
        with pytest.raises(SystemExit) as e:
            cli.main([*STUDY, "--out", str(out), "--overwrite"])
        assert e.value.code == 2
        assert message in capsys.readouterr().err
    assert afile.read_text() == "x" and os.listdir(locked) == []


# ------------------------------------------------------------------------ item 5: strict JSON
def test_write_json_refuses_nan_and_summaries_say_why_a_value_is_null(tmp_path):
    with pytest.raises(ValueError, match="finite_or_null"):
        outputs.write_json(tmp_path / "x.json", {"a": float("nan")})
    assert not (tmp_path / "x.json").exists()
    assert outputs.finite_or_null(np.float32("inf")) is None and outputs.finite_or_null(2) == 2.0
    errors = {"informed": np.full((3, 3), 0.5), "random": np.full((3, 3), 0.5)}
    errors["informed"][0, 2] = np.nan  # an unstable trial, say
    report.write_study_outputs(tmp_path / "s", errors, {}, ttest_actions=(2, 1))
    summary = _strict((tmp_path / "s" / "summary.json").read_text())
    assert summary["mean_error"]["informed"][2] is None and "mean_error_why" in summary
    assert summary["paired_ttest"]["t"] is None and "why" in summary["paired_ttest"]
    assert "nan" in (tmp_path / "s" / "curves.csv").read_text()


def test_live_json_is_strict():
    from studies.results import live_log

    record = {"e": np.float32("nan"), "v": np.array([1.0, np.inf])}
    assert live_log.jsonable(record) == {"e": None, "v": [1.0, None]}


# --------------------------------------------------------------------- item 10: small ones
def test_flip_is_one_rule_for_every_command(tmp_path, capsys, monkeypatch):
    _no_work(monkeypatch)
    assert options.flip_probability("0.5") == 0.5
    commands = [STUDY, ["validate"]]
    try:
        import mujoco  # noqa: F401

        commands.append(["study", "--sim", "physics"])
    except ImportError:
        pass
    for argv in commands:
        for bad in ("0.7", "-0.1", "x"):
            with pytest.raises(SystemExit) as e:
                cli.main([*argv, "--flip", bad, "--out", str(tmp_path / "out")])
            assert e.value.code == 2
            assert "--flip" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()
    abstract.validate_config(abstract.StudyConfig(flip=0.5))
    with pytest.raises(ValueError, match="actions must be a non-negative integer"):
        abstract.validate_config(abstract.StudyConfig(actions=-1))
    with pytest.raises(ValueError, match="trials must be a positive integer"):
        abstract.validate_config(abstract.StudyConfig(trials=0))


def test_rejected_physics_options_leave_no_out(tmp_path, capsys):
    pytest.importorskip("mujoco")
    out = tmp_path / "out"
    physics = ["study", "--sim", "physics", "--no-progress"]
    for argv in ([*physics, "--trials", "0"], ["view", "--width", "2"], ["view", "--segments", "1"],
                 [*physics, "--segments", "1"]):  # fmt: skip
        with pytest.raises(SystemExit) as e:
            cli.main([*argv, "--out", str(out)])
        assert e.value.code == 2, argv
    capsys.readouterr()
    assert os.listdir(tmp_path) == []


# ------------------------------------------------------------------------------ checkpoints
def test_a_checkpoint_is_complete_or_the_previous_one(tmp_path):
    folder = tmp_path / "checkpoint"
    assert outputs.read_checkpoint(folder) is None
    outputs.write_checkpoint(folder, {"x": np.arange(3)}, {"done": 1, **KEYS})
    outputs.write_checkpoint(folder, {"x": np.arange(4)}, {"done": 2, **KEYS})
    arrays, manifest = outputs.read_checkpoint(folder)
    assert manifest["done"] == 2 and arrays["x"].tolist() == [0, 1, 2, 3]
    assert sorted(os.listdir(folder)) == ["manifest.json", "state-1.npz"]
    (folder / "state-2.npz").write_bytes(b"half")  # a crash before the manifest names it
    assert outputs.read_checkpoint(folder)[1]["done"] == 2


def test_resume_needs_a_checkpoint_and_an_interrupted_run_is_not_overwritten(tmp_path):
    out = tmp_path / "out"
    with pytest.raises(outputs.OutputError, match="no checkpoint"):
        with outputs.output_dir(out, resumable=True, resume=True):
            pass
    with pytest.raises(KeyboardInterrupt), outputs.output_dir(out, resumable=True) as work:
        outputs.write_checkpoint(work / outputs.CHECKPOINT, {}, KEYS)
        raise KeyboardInterrupt
    assert outputs.partial_dir(out).exists() and not out.exists()  # kept for --resume
    with pytest.raises(outputs.OutputError, match="--resume continues it"):
        with outputs.output_dir(out, resumable=True):
            pass
    with outputs.output_dir(out, resumable=True, resume=True) as work:
        (work / "done.txt").write_text("1")
    assert _snapshot(out) == {"done.txt": b"1"} and os.listdir(tmp_path) == ["out"]


# ------------------------------------------------------------------------- Ctrl-C, per phase
def _study(out: Path, seed: int, cache: Path, pause: str | None = None) -> subprocess.Popen:
    """`miil study` in a subprocess, with a persistent JAX compilation cache shared by the test's
    subprocesses (each would compile the study's step again otherwise) and, with `pause`, the test
    hook ``MIIL_TEST_PAUSE_AT`` (phase markers on standard error; a pause at that phase)."""
    path = os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))
    env = dict(os.environ, PYTHONPATH=path, JAX_COMPILATION_CACHE_DIR=str(cache))
    env.update(JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0", JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0")
    if pause is not None:
        env[outputs.PAUSE_ENV] = pause
    argv = [sys.executable, "-m", "studies.cli", *STUDY, "--seed", str(seed), "--out", str(out)]
    argv.append("--overwrite")
    return subprocess.Popen(argv, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


def _interrupt_at(phase: str, out: Path, cache: Path) -> tuple[int, str]:
    """Runs `miil study` (seed 1) and sends SIGINT when it reports `phase` (where the test hook
    makes it wait, except at compile, which takes seconds by itself); returns its exit code and
    standard error."""
    proc = _study(out, 1, cache, pause="-" if phase == "compile" else phase)  # "-": markers only
    err = b""
    try:
        with selectors.DefaultSelector() as sel:
            sel.register(proc.stderr, selectors.EVENT_READ)
            deadline = time.monotonic() + 120
            while f"miil: phase {phase}\n".encode() not in err:
                assert time.monotonic() < deadline and proc.poll() is None, err.decode()
                if sel.select(timeout=1):
                    err += os.read(proc.stderr.fileno(), 65536)
        proc.send_signal(signal.SIGINT)
        _, rest = proc.communicate(timeout=60)
        return proc.returncode, (err + rest).decode()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def _complete(out: Path, seed: int, cache: Path) -> None:
    proc = _study(out, seed, cache)
    try:
        _, err = proc.communicate(timeout=300)
        assert proc.returncode == 0, err.decode()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_ctrl_c_in_every_phase_leaves_the_old_results_or_none(tmp_path, tmp_path_factory):
    """Ctrl-C while compiling (no old results: none appear), while running and while writing (old
    results: they stay byte for byte); exit code 130, one line, no traceback."""
    cache = tmp_path_factory.mktemp("jax-cache")
    old = tmp_path / "old"
    _complete(old, 0, cache)  # the complete reference run
    reference = _snapshot(old)
    assert set(reference) == {"curves.csv", "curves.npz", "summary.json", "errors.png"}
    for phase, out in (("compile", tmp_path / "fresh"), ("run", old), ("write", old)):
        code, err = _interrupt_at(phase, out, cache)
        assert code == 130, err
        lines = [line for line in err.splitlines() if line.strip() and not line.startswith("miil: phase")]
        assert lines == [f"miil study: interrupted; nothing half-written to {out}"], err
        assert sorted(os.listdir(tmp_path)) == ["old"], phase  # no work folder left behind
        assert _snapshot(old) == reference, phase
    # Uninterrupted, --overwrite replaces the old results whole.
    _complete(old, 1, cache)
    assert set(_snapshot(old)) == set(reference) and sorted(os.listdir(tmp_path)) == ["old"]
    summary = _strict((old / "summary.json").read_text())
    assert summary["config"]["seed"] == 1 and summary["final_error"]["informed"] is not None


# ------------------------------------------------------------------ issue 21: seeds, signals, disks
SEED_CASES = [str(2**32), "-1", str(2**63), str(2**64 + 5)]


@pytest.mark.parametrize("seed", SEED_CASES)
@pytest.mark.parametrize("command", ["study", "validate", "view", "live", "bridge"])
def test_a_seed_outside_the_range_is_refused_by_every_command(tmp_path, capsys, monkeypatch, command, seed):
    """2**32 gave seed 0's results, -1 those of 2**32 - 1, and 2**63 an OverflowError traceback:
    every command that takes --seed refuses them before any work, naming the range."""
    _no_work(monkeypatch)
    argv = STUDY if command == "study" else [command]
    with pytest.raises(SystemExit) as e:
        cli.main([*argv, "--seed", seed, "--out", str(tmp_path / "out")])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "--seed" in err and f"outside [0, {seeds.SEED_MAX}]" in err, err
    assert os.listdir(tmp_path) == []


def test_seeds_in_the_range_give_distinct_keys_and_the_summary_records_the_seed(tmp_path):
    """The documented rule: key(seed) = [0, seed] for 0 <= seed <= 2**32 - 1, so distinct seeds in
    the range give distinct keys; the ends of the range are accepted."""
    import jax

    for s in (0, 1, 2**31, seeds.SEED_MAX):
        assert seeds.check_seed(s) == s
        assert np.asarray(jax.random.key_data(jax.random.PRNGKey(s))).tolist() == [0, s]
    for bad in (seeds.SEED_MAX + 1, -1, 2**63, True, 1.0, "3", None):
        with pytest.raises(ValueError, match="--seed"):
            seeds.check_seed(bad)
    args = cli._study_parser("abstract").parse_args(
        [*STUDY[1:], "--seed", str(seeds.SEED_MAX), "--out", str(tmp_path / "o")]
    )
    assert abstract_study.config_from_args(args).seed == seeds.SEED_MAX


def _popen_miil(argv, cache: Path | None = None, pause: str | None = None, **kwargs) -> subprocess.Popen:
    path = os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))
    env = dict(os.environ, PYTHONPATH=path)
    if cache is not None:
        env.update(JAX_COMPILATION_CACHE_DIR=str(cache), JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0")
        env.update(JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0")
    if pause is not None:
        env[outputs.PAUSE_ENV] = pause
    return subprocess.Popen(
        [sys.executable, "-m", "studies.cli", *map(str, argv)],
        cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, **kwargs,
    )  # fmt: skip


def _wait_for(proc: subprocess.Popen, marker: str, timeout: float = 120) -> bytes:
    """Reads ``proc``'s standard error until ``marker`` (a line) appears; returns what it read."""
    err = b""
    with selectors.DefaultSelector() as sel:
        sel.register(proc.stderr, selectors.EVENT_READ)
        deadline = time.monotonic() + timeout
        while f"{marker}\n".encode() not in err:
            assert time.monotonic() < deadline and proc.poll() is None, err.decode()
            if sel.select(timeout=1):
                err += os.read(proc.stderr.fileno(), 65536)
    return err


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.kill()
    proc.wait()
    proc.stderr.close()


def _lines(err: str) -> list[str]:
    return [line for line in err.splitlines() if line.strip() and not line.startswith("miil: phase")]


def test_sigterm_is_handled_like_ctrl_c(tmp_path, tmp_path_factory):
    """SIGTERM while the study runs: exit 143 (128 + 15) with one line, nothing half-written and no
    hidden work folder left (before: exit -15, no message, an empty .OUT.tmp-PID folder)."""
    cache = tmp_path_factory.mktemp("jax-cache")
    out = tmp_path / "out"
    proc = _popen_miil([*STUDY, "--out", out], cache, pause="run")
    try:
        err = _wait_for(proc, "miil: phase run")
        proc.send_signal(signal.SIGTERM)
        _, rest = proc.communicate(timeout=60)
        err = (err + rest).decode()
        assert proc.returncode == 143, err
        assert _lines(err) == [f"miil study: terminated; nothing half-written to {out}"], err
        assert os.listdir(tmp_path) == []
    finally:
        _stop(proc)


def _interrupt_after(delay: float, out: Path, cache: Path) -> tuple[int, str]:
    """SIGINT ``delay`` seconds into the study's run phase (no pause: the computation is in flight)."""
    proc = _popen_miil([*LONG_STUDY, "--out", out, "--overwrite"], cache, pause="-")
    try:
        err = _wait_for(proc, "miil: phase run")
        time.sleep(delay)
        proc.send_signal(signal.SIGINT)
        _, rest = proc.communicate(timeout=60)
        return proc.returncode, (err + rest).decode()
    finally:
        _stop(proc)


LONG_STUDY = "study --trials 16 --actions 40 --objects 4 --segments 30 --no-progress".split()


def _ctrl_c_at(delays, tmp_path, cache) -> None:
    out = tmp_path / "out"
    for delay in delays:
        code, err = _interrupt_after(delay, out, cache)
        assert code in (130, 0), (delay, code, err)  # 0: it finished before the signal
        if code == 130:
            assert _lines(err) == [f"miil study: interrupted; nothing half-written to {out}"], (delay, err)
        assert "Traceback" not in err and "Fatal Python error" not in err, err
        assert [p for p in os.listdir(tmp_path) if p != "out"] == [], delay


def test_ctrl_c_while_jax_computes_exits_130_without_a_crash(tmp_path, tmp_path_factory):
    """Interrupted while XLA's threads run the step, the interpreter's shutdown used to crash under
    them (exit -11 in 5 of 12 tries 8-10.5 s into a run): now the process leaves with os._exit once
    the outputs are safe. Four points of the run phase here; 50 in the slow test below."""
    _ctrl_c_at([0.2, 0.6, 1.0, 1.5], tmp_path, tmp_path_factory.mktemp("jax-cache"))


@pytest.mark.slow
def test_ctrl_c_at_fifty_points_never_crashes(tmp_path, tmp_path_factory):
    _ctrl_c_at(np.linspace(0.0, 3.0, 50), tmp_path, tmp_path_factory.mktemp("jax-cache"))


@pytest.mark.parametrize("delay", [0.0, 0.05, 0.2, 0.5])
def test_ctrl_c_during_start_up_gives_one_line_and_no_traceback(tmp_path, delay):
    """A Ctrl-C while miil imports numpy, JAX and the study (a KeyboardInterrupt traceback before):
    one line, exit 130, nothing written."""
    out = tmp_path / "out"
    proc = _popen_miil([*STUDY, "--out", out], pause="-")
    try:
        err = _wait_for(proc, "miil: phase start", timeout=60)
        time.sleep(delay)
        proc.send_signal(signal.SIGINT)
        _, rest = proc.communicate(timeout=60)
        err = (err + rest).decode()
        assert proc.returncode == 130, err
        assert "Traceback" not in err and len(_lines(err)) == 1, err
        assert _lines(err)[0] in (
            "miil: interrupted while starting; nothing written",
            f"miil study: interrupted; nothing half-written to {out}",
        ), err
        assert os.listdir(tmp_path) == []
    finally:
        _stop(proc)


def test_work_folders_of_dead_runs_are_cleaned_never_those_of_a_live_run(tmp_path, tmp_path_factory):
    """A SIGKILLed run leaves its hidden work folder; the next run into the same --out deletes it,
    and a dead run's .partial that holds no checkpoint, but not the work folder of a run that is
    still going, nor a .partial that holds a checkpoint (--resume continues it)."""
    out = tmp_path / "out"
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    orphan = tmp_path / f".out.tmp-{dead.pid}"  # a killed run's folder, its PID gone
    orphan.mkdir()
    (orphan / "curves.csv").write_text("half")
    partial = outputs.partial_dir(out)
    partial.mkdir()
    (partial / "junk").write_text("no checkpoint")
    other = tmp_path / ".other.tmp-1"  # another --out's: not ours to touch
    other.mkdir()
    live = _popen_miil([*STUDY, "--out", out], tmp_path_factory.mktemp("jax-cache"), pause="run")
    try:
        _wait_for(live, "miil: phase run")
        theirs = tmp_path / f".out.tmp-{live.pid}"
        assert theirs.is_dir()
        with outputs.output_dir(out) as work:
            (work / "a.txt").write_text("new")
        assert sorted(os.listdir(tmp_path)) == sorted([".other.tmp-1", theirs.name, "out"])
        live.kill()  # SIGKILL: nothing of the run can clean up
        live.wait()
        assert theirs.is_dir()
    finally:
        _stop(live)
    with pytest.raises(KeyboardInterrupt), outputs.output_dir(out, True, resumable=True) as work:
        outputs.write_checkpoint(work / outputs.CHECKPOINT, {}, KEYS)  # an interrupted resumable run
        raise KeyboardInterrupt
    assert sorted(os.listdir(tmp_path)) == [".other.tmp-1", ".out.partial", "out"]  # the dead run's gone
    outputs.clean_dead_work(out)
    assert partial.is_dir()  # it holds a checkpoint: kept for --resume


DAMAGED = {
    "empty object": "{}",
    "a list": "[1, 2]",
    "no config": json.dumps({"sequence": 0, "state": "state-0.npz", "progress": {}}),
    "not JSON": '{"sequence": 0, "state": ',
    "a path for the state": json.dumps({"sequence": 0, "state": "../../x.npz", **KEYS}),
}


@pytest.mark.parametrize("case", sorted(DAMAGED))
def test_a_damaged_checkpoint_manifest_is_one_line_naming_the_file(tmp_path, capsys, case):
    """KeyError and TypeError tracebacks, or messages naming no file, before (issue 21)."""
    out = tmp_path / "out"
    folder = outputs.partial_dir(out) / outputs.CHECKPOINT
    folder.mkdir(parents=True)
    np.savez(folder / "state-0.npz", x=np.arange(2))
    (folder / "manifest.json").write_text(DAMAGED[case])
    manifest = folder / "manifest.json"
    with pytest.raises(outputs.OutputError, match="damaged checkpoint") as e:
        outputs.read_checkpoint(folder)
    assert str(manifest) in str(e.value) and "\n" not in str(e.value)
    with pytest.raises(outputs.OutputError, match="damaged checkpoint"):
        with outputs.output_dir(out, resumable=True, resume=True):
            pass
    outputs.clean_dead_work(out)
    assert manifest.exists()  # never deleted unasked
    pytest.importorskip("mujoco")
    argv = ["study", "--sim", "physics", "--no-progress", "--resume", "--out", str(out)]
    with pytest.raises(SystemExit) as exit_:
        cli.main(argv)
    err = capsys.readouterr().err
    assert exit_.value.code == 2 and f"error: {manifest}: damaged checkpoint" in err, err


def test_a_damaged_state_file_is_named(tmp_path):
    folder = tmp_path / "checkpoint"
    outputs.write_checkpoint(folder, {"x": np.arange(3)}, KEYS)
    (folder / "state-0.npz").write_bytes(b"PK\x03\x04 truncated")
    with pytest.raises(outputs.OutputError, match=f"{folder / 'state-0.npz'}: damaged checkpoint"):
        outputs.read_checkpoint(folder)


def _limited(limit: int, *argv) -> list[str]:
    """``miil ARGV`` under a real file-size limit standing in for a full disk (set in a launcher that
    then execs: no fork of this multithreaded process); SIGXFSZ ignored, so a write fails with EFBIG."""
    launcher = (
        "import os, resource, signal, sys; signal.signal(signal.SIGXFSZ, signal.SIG_IGN); "
        f"resource.setrlimit(resource.RLIMIT_FSIZE, ({limit}, {limit})); "
        # The limit stands for the results' disk: the test run's compilation cache (run.py) is left out.
        "os.environ.pop('JAX_COMPILATION_CACHE_DIR', None); "
        "os.execv(sys.executable, [sys.executable, *sys.argv[1:]])"
    )
    return [sys.executable, "-c", launcher, "-m", "studies.cli", *map(str, argv)]


def test_a_write_failure_is_one_line_naming_the_file_and_the_old_results_stay(tmp_path):
    """Under a real file-size limit, `miil study` ended in a raw OSError traceback from PIL or
    zipfile: now one line naming the file and the cause, exit 1, and --out as it was."""
    out = tmp_path / "out"
    out.mkdir()
    (out / "old.txt").write_text("old results")
    res = subprocess.run(
        _limited(4096, *STUDY, "--out", out, "--overwrite"), cwd=ROOT, capture_output=True, timeout=300
    )
    err = res.stderr.decode()
    assert res.returncode == 1, err
    assert "Traceback" not in err and len(_lines(err)) == 1, err
    line = _lines(err)[0]
    work = re.escape(str(tmp_path / ".out.tmp-"))  # the file that failed, in the work folder
    assert re.fullmatch(rf"miil study: error: cannot write {work}\d+/[\w.]+: File too large", line), err
    assert _snapshot(out) == {"old.txt": b"old results"} and os.listdir(tmp_path) == ["out"]
