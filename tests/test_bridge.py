"""``miil bridge`` (studies/bridge.py) refuses what it cannot serve in one line, before it builds the
simulated arm (issue 34, case 5): a port outside 0..65535, a port another process listens on, a host
that is not this machine's, bad --speed/--duration. Real subprocesses; the port in use is a real socket
listening on 127.0.0.1, closed by the test."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
ENV = dict(os.environ, JAX_PLATFORMS="cpu")


def _bridge(*args):
    duration = [] if "--duration" in args else ["--duration", "1"]
    cmd = [sys.executable, "-m", "studies.cli", "bridge", *args, *duration]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=ENV, cwd=ROOT)


def _one_line_error(run, words):
    assert run.returncode == 2, (run.returncode, run.stdout, run.stderr)
    assert "Traceback" not in run.stderr and "serving" not in run.stdout, run.stderr
    last = run.stderr.strip().splitlines()[-1]
    assert last.startswith("miil bridge: error: ") and words in last, run.stderr


@pytest.mark.parametrize(
    "args, words",
    [
        (["--port", "70000"], "--port must be in 0..65535"),
        (["--port", "-1"], "--port must be in 0..65535"),
        (["--host", "8.8.8.8", "--port", "0"], "cannot listen on 8.8.8.8:0"),
        (["--host", "no-such-host.invalid", "--port", "0"], "--host 'no-such-host.invalid'"),
        (["--port", "0", "--speed", "nan"], "--speed must be a finite number > 0"),
        (["--port", "0", "--duration", "inf"], "--duration must be a finite number of seconds > 0"),
    ],
)
def test_an_address_or_option_the_bridge_cannot_use_is_one_line(args, words):
    _one_line_error(_bridge(*args), words)


def test_a_port_in_use_is_one_line():
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        run = _bridge("--host", "127.0.0.1", "--port", str(port))
    _one_line_error(run, f"cannot listen on 127.0.0.1:{port}")
