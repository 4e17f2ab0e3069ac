"""``miil bridge`` (studies/bridge.py) refuses what it cannot serve in one line, before it builds the
simulated arm (issue 34, case 5): a port outside 0..65535, a port another process listens on, a host
that is not this machine's, bad --speed/--duration; SIGTERM and SIGINT stop the arm and exit 143 and 130
(issue 38, item 3). Real subprocesses; the port in use is a real socket listening on 127.0.0.1, closed by
the test; the client of the signal test is the real roslibpy client (``RosDriver``)."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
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


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.parametrize("sig, code, word", [(signal.SIGTERM, 143, "terminated (SIGTERM)"),
                                              (signal.SIGINT, 130, "interrupted")])  # fmt: skip
def test_a_signal_stops_the_moving_arm_and_exits_128_plus_it(sig, code, word):
    """A real ``miil bridge`` whose arm is moving (a slow trajectory from the real roslibpy client)
    is sent ``sig``: it stops the arm before it closes and exits 128 + the signal."""
    pytest.importorskip("mujoco")
    pytest.importorskip("roslibpy")
    import numpy as np

    from hw.ros.client import RosDriver

    port = _free_port()
    cmd = [sys.executable, "-m", "studies.cli", "bridge", "--host", "127.0.0.1", "--port", str(port),
           "--duration", "300"]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV, cwd=ROOT)
    lines, errors = [], []
    readers = [threading.Thread(target=lambda: lines.extend(proc.stdout), daemon=True),
               threading.Thread(target=lambda: errors.extend(proc.stderr), daemon=True)]  # fmt: skip
    for r in readers:
        r.start()
    ros = None
    try:
        deadline = time.monotonic() + 120
        while not any("serving" in line for line in lines):
            assert proc.poll() is None and time.monotonic() < deadline, "".join(errors)[-3000:]
            time.sleep(0.05)
        ros = RosDriver(f"ws://127.0.0.1:{port}", config={})
        ros.connect()
        q0, _ = ros.joint_state()
        target = q0.copy()
        target[0] += 0.3
        ros.send_trajectory(np.stack([q0, target]), np.array([0.0, 20.0]))  # 20 s: moving when signalled
        time.sleep(1.0)
        assert abs(ros.joint_state()[0][0] - q0[0]) > 1e-4  # under way
        proc.send_signal(sig)
        assert proc.wait(timeout=60) == code, "".join(errors)[-3000:]
    finally:
        if ros is not None:
            ros.close()
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        for r in readers:
            r.join(timeout=10)
        proc.stdout.close()
        proc.stderr.close()
    err = "".join(errors)
    assert f"miil bridge: {word}; the arm was stopped" in err and "Traceback" not in err, err[-3000:]
