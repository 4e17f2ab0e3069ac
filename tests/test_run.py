"""``python3 run.py test`` (issue 34, case 16): the README's test command runs on as many pytest-xdist
workers as the machine has cores, each file on one worker (``--dist loadfile``), as CI does, unless the
command line chooses workers itself. The last test runs the command itself, as a subprocess."""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
_spec = importlib.util.spec_from_file_location("run_script", ROOT / "run.py")
run_script = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(run_script)


def test_the_test_command_uses_a_worker_per_core_as_ci_does():
    assert run_script.pytest_args(["-q"], 2) == ["-n", "2", "--dist", "loadfile", "-q"]
    assert run_script.pytest_args([], 16) == ["-n", "16", "--dist", "loadfile"]
    assert run_script.pytest_args(["--dist", "load"], 4) == ["-n", "4", "--dist", "load"]
    assert run_script.pytest_args(["-m", "slow"], 1) == ["-m", "slow"]  # one core: no workers to start


@pytest.mark.parametrize(
    "rest",
    [["-n", "1"], ["-n0"], ["-nauto"], ["--numprocesses=3"], ["--numprocesses", "3"], ["-p", "no:xdist"]],
)
def test_workers_the_user_chose_are_kept(rest):
    assert run_script.pytest_args(rest, 8) == rest


def test_cores_counts_this_process_cpus():
    want = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    assert run_script.cores() == want >= 1


@pytest.mark.skipif(run_script.cores() < 2, reason="one core: the command starts no workers")
def test_python3_run_py_test_starts_a_worker_per_core():
    cmd = [sys.executable, str(ROOT / "run.py"), "test", "tests/test_checks.py", "-p", "no:cacheprovider"]
    run = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    assert f"created: {run_script.cores()}/{run_script.cores()} workers" in run.stdout, run.stdout[-3000:]
