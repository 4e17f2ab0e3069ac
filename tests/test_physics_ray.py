"""``miil study --sim physics --ray``: chunks of trial pairs as tasks of a real local Ray.

Every run is a real ``miil study`` subprocess; each driver starts its own local Ray bound to
127.0.0.1 (``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0``) and shuts it down when it ends, also when
it is killed (Ray's processes exit with their driver). The reference runs in process chunks of the
same shape (``--batch 2``: two scenes, as one pair of ``--ray-chunk 1``), and every process shares
one JAX compilation cache, so the Ray workers load what the reference compiled.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

pytest.importorskip("ray")

ARGV = (
    "study --sim physics --engine mujoco --trials 2 --actions 2 --segments 8 --width 16 --height 12 "
    "--frames 0 --objects 2 --no-progress"
).split()


@pytest.fixture(scope="module")
def environ(tmp_path_factory):
    cache = tmp_path_factory.mktemp("jax-cache")
    env = dict(os.environ, RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER="0", JAX_PLATFORMS="cpu")
    env.update(JAX_COMPILATION_CACHE_DIR=str(cache), JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0")
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [os.getcwd(), env.get("PYTHONPATH")]))
    env.pop("MIIL_PHYSICS_FAULT", None)
    return env


def _study(environ, *args, fault=None, timeout=900):
    env = dict(environ, **({"MIIL_PHYSICS_FAULT": fault} if fault else {}))
    return subprocess.run(
        [sys.executable, "-m", "studies.cli", *ARGV, *map(str, args)],
        env=env, capture_output=True, text=True, timeout=timeout,
    )  # fmt: skip


@pytest.fixture(scope="module")
def reference(environ, tmp_path_factory):
    out = tmp_path_factory.mktemp("physics-ray") / "in-process"
    run = _study(environ, "--batch", 2, "--out", out)
    assert run.returncode == 0, run.stderr[-3000:]
    return out


def _same_curves(a, b):
    x, y = np.load(a / "curves.npz"), np.load(b / "curves.npz")
    for z in (x, y):  # paired: trial i of both policies in the same scene (its objects' labels)
        np.testing.assert_array_equal(np.split(z["objects"], 2)[0], np.split(z["objects"], 2)[1])
    assert sorted(x.files) == sorted(y.files)
    differ = [k for k in x.files if not np.array_equal(x[k], y[k], equal_nan=True)]
    assert not differ, f"arrays that differ from the in-process run: {differ}"


def test_ray_study_survives_a_killed_worker_and_a_killed_driver(environ, reference, tmp_path):
    """Two chunks of one pair: the first chunk's worker dies once (Ray runs it again), the driver
    dies after the first chunk is checkpointed; --resume runs only the missing chunk, and the curves
    are bit for bit the in-process run's."""
    out, marker = tmp_path / "ray", tmp_path / "worker-died"
    first = _study(environ, "--ray", "auto", "--ray-chunk", 1, "--out", out,
                   fault=f"exit-worker-once:{marker},exit-after:1")  # fmt: skip
    assert first.returncode == 1, first.stderr[-3000:]
    assert marker.exists()  # a worker did die
    assert not out.exists()  # nothing half-written in --out; the checkpoint waits beside it
    second = _study(environ, "--ray", "auto", "--ray-chunk", 1, "--out", out, "--resume")
    assert second.returncode == 0, second.stderr[-3000:]
    _same_curves(reference, out)
    physics = json.loads((out / "physics.json").read_text())
    assert physics["ray"]["chunks"] == 2 and physics["ray"]["resumed_chunks"] == 1
    assert physics["resumed"] is True
    summary = json.loads((out / "summary.json").read_text())
    assert summary["config"]["trials"] == 2


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--ray", "auto", "--engine", "mjx"], "--ray runs the native engine"),
        (["--ray", "auto", "--time-limit", "10"], "--time-limit cannot be combined with --ray"),
        (["--ray", "auto", "--batch", "2"], "with --ray use --ray-chunk"),
        (["--ray", "auto", "--ray-chunk", "-1"], "--ray-chunk must be >= 0"),
        (["--ray-chunk", "1"], "--ray-chunk needs --ray"),
    ],
)
def test_ray_refusals(tmp_path, capsys, extra, message):
    """Refused before Ray starts or anything is written (the CLI in this process: no compile)."""
    from studies import cli

    with pytest.raises(SystemExit) as exit_:
        cli.main([*ARGV, *extra, "--out", str(tmp_path / "x")])
    assert exit_.value.code == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_chunks_keep_pairs_together():
    from studies import physics_ray

    assert physics_ray.plan_chunks(5, 2) == [(0, 2), (2, 4), (4, 5)]
    assert physics_ray.default_pairs(100, 64) == 2 and physics_ray.default_pairs(3, 8) == 1
    parts = [{"errors": np.array([[1], [2], [11], [12]]), "frames": ["f0"]},
             {"errors": np.array([[3], [13]]), "frames": ["f1"]}]  # fmt: skip
    out = physics_ray.assemble(parts)
    np.testing.assert_array_equal(out["errors"][:, 0], [1, 2, 3, 11, 12, 13])  # informed, then random
    assert out["frames"] == ["f0"]
    with pytest.raises(ValueError):
        physics_ray.plan_chunks(0, 1)


def test_a_ray_address_where_nothing_listens_is_one_line(environ, tmp_path):
    """Issue 34, case 9: ``--ray 127.0.0.1:1`` gave Ray's token-authentication message, and its log
    named another address. Now the address is asked first: one line naming it, exit 2, nothing written."""
    import socket

    with socket.socket() as s:  # a port that was free a moment ago: nothing listens on it now
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    out = tmp_path / "out"
    run = _study(environ, "--ray", f"127.0.0.1:{port}", "--out", out, timeout=300)
    assert run.returncode == 2 and "Traceback" not in run.stderr, run.stderr[-3000:]
    last = run.stderr.strip().splitlines()[-1]
    assert f"--ray 127.0.0.1:{port}: no Ray cluster answers there" in last, run.stderr[-3000:]
    assert not out.exists()
