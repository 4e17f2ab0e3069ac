"""The ROS path end to end on loopback: ``miil bridge`` (the simulated PA-10 behind a real rosbridge
v2 server, its own process) and the real ``roslibpy`` client, through ``miil live --robot ros`` and
through ``hw.executor.Executor`` for the faults that need a network: the link dropped mid-push, and the bridge
restarted (the client reconnects by itself).

Every bridge process is stopped by its fixture, also when a test fails; all traffic is on 127.0.0.1.
"""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("mujoco")
pytest.importorskip("roslibpy")

from hw.executor import Executor  # noqa: E402
from hw.ros.client import RosDriver  # noqa: E402
from robots.interface import PushCommand, PushStatus  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
SPEED = 8.0
ENV = dict(os.environ, JAX_PLATFORMS="cpu")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Bridge:
    """``miil bridge`` as a subprocess on 127.0.0.1."""

    def __init__(self, port: int):
        self.port = port
        self.url = f"ws://127.0.0.1:{port}"
        self.proc = None

    def start(self, timeout: float = 120.0):
        cmd = [sys.executable, "-m", "studies.cli", "bridge", "--host", "127.0.0.1", "--port", str(self.port),
               "--speed", str(SPEED), "--duration", "600"]  # fmt: skip
        self.proc = subprocess.Popen(
            cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT, env=ENV
        )
        lines = []
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            line = self.proc.stdout.readline()
            if not line:
                break
            lines.append(line)
            if re.search(r"serving \w+ on ws://", line):
                threading.Thread(target=self._drain, args=(self.proc.stdout,), daemon=True).start()
                return self
        self.stop()
        raise RuntimeError("miil bridge did not start:\n" + "".join(lines[-30:]))

    @staticmethod
    def _drain(stream):
        """Reads the bridge's output until it ends (a full pipe would block the bridge)."""
        try:
            for _ in stream:
                pass
        except (OSError, ValueError):  # closed by stop()
            pass

    def kill(self):
        """A crash: no goodbye to the clients."""
        if self.proc and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(timeout=30)
        self._close()

    def stop(self):
        if self.proc and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=30)
        self._close()

    def _close(self):
        if self.proc and self.proc.stdout and not self.proc.stdout.closed:
            try:
                self.proc.stdout.close()
            except OSError:
                pass


@pytest.fixture
def bridge():
    b = Bridge(_free_port())
    try:
        yield b.start()
    finally:
        b.stop()


def test_miil_bridge_and_miil_live_run_a_session_over_ros(bridge, tmp_path):
    """Also issue 20 item 4: a session that fails before its first step (no rosbridge there yet)
    leaves no trap: the same command again fails the same clear way (not "--out is not empty"),
    and once the bridge is up, ``--resume`` starts the session (not "no session to continue")."""
    out = tmp_path / "live"
    base = [sys.executable, "-m", "studies.cli", "live", "--robot", "ros", "--actions", "1",
            "--out", str(out)]  # fmt: skip
    dead = [*base, "--url", f"ws://127.0.0.1:{_free_port()}"]  # nothing listens there
    for _ in range(2):  # with a Rerun recording: the folder is not empty after the first
        failed = subprocess.run(dead, capture_output=True, text=True, timeout=300, cwd=ROOT, env=ENV)
        assert failed.returncode == 1, failed.stderr[-3000:]
        assert "failed before the first step was logged" in failed.stderr and "no rosbridge" in failed.stderr
        assert "-1 complete steps" not in failed.stderr and "not empty" not in failed.stderr
    cmd = [*base, "--url", bridge.url, "--no-rerun", "--resume"]
    run = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=ROOT, env=ENV)
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-3000:]
    assert "holds no logged step" in run.stderr and not (out / "session.rrd").exists()  # leftovers gone
    records = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    assert [r["kind"] for r in records] == ["begin", "push", "step"]
    assert records[2]["report"]["status"] in ("done", "force_stop")
    assert records[0]["points"] > 100 and records[2]["points"] > 100  # the clouds came through the bridge
    assert "step 1/1" in run.stdout


def test_link_dropped_mid_push_then_the_bridge_restarts_and_the_client_reconnects(bridge):
    free = PushCommand(np.array([0.6, 0.32, 0.03]), np.array([0.0, 1.0, 0.0]))  # nothing there
    arm = Executor(RosDriver(bridge.url))
    arm.connect()
    try:
        result = {}
        worker = threading.Thread(target=lambda: result.setdefault("report", arm.execute(free)))
        worker.start()
        time.sleep(1.0)  # under way (the transfer and descent take seconds of simulated time)
        bridge.kill()
        worker.join(timeout=60)
        assert not worker.is_alive()
        report = result["report"]
        assert report.status is PushStatus.COMMS_LOST, report.reason
        assert arm.execute(free).status is PushStatus.COMMS_LOST  # nothing is sent while the link is down
        bridge.start()
        deadline = time.monotonic() + 60
        while not arm.state().ok:
            assert time.monotonic() < deadline, "the client did not reconnect"
            time.sleep(0.1)
        report = arm.execute(free)
        assert report.status is PushStatus.DONE, report.reason
    finally:
        arm.close()


def test_miil_live_waits_for_a_restarted_bridge_and_goes_on(bridge, tmp_path):
    """Issue 20 item 3: the bridge killed after step 1 and restarted on the same port: ``miil live``
    waits for the link (``--reconnect-timeout``, back-off, a new roslibpy client), logs the ``link``
    record and finishes; every push is logged exactly once. Since issue 38 (items 1 and 4) the
    link is found down either by the arm's check of step 2's candidates (``before_step`` 2:
    nothing was sent blind) or during step 2's push (``during_step`` 2: resolved in that step by a
    look); a step whose look failed is ``unknown`` and observed afresh before the next."""
    out = tmp_path / "live"
    cmd = [sys.executable, "-m", "studies.cli", "live", "--robot", "ros", "--url", bridge.url,
           "--actions", "3", "--out", str(out), "--no-rerun", "--no-png",
           "--reconnect-timeout", "180"]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT, env=ENV)
    lines, errors = [], []
    readers = [threading.Thread(target=lambda: lines.extend(proc.stdout), daemon=True),
               threading.Thread(target=lambda: errors.extend(proc.stderr), daemon=True)]  # fmt: skip
    for r in readers:
        r.start()
    try:
        deadline = time.monotonic() + 400
        while not any(line.startswith("step 1/3: pushed") for line in lines):
            assert proc.poll() is None and time.monotonic() < deadline, "".join(errors)[-3000:]
            time.sleep(0.1)
        bridge.kill()
        time.sleep(1.0)
        bridge.start()
        proc.wait(timeout=400)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        for r in readers:
            r.join(timeout=10)
        proc.stdout.close()
        proc.stderr.close()
    err = "".join(errors)
    assert proc.returncode == 0, "".join(lines)[-2000:] + err[-3000:]
    records = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    steps = [r for r in records if r["kind"] == "step"]
    assert [r["step"] for r in steps] == [1, 2, 3]  # each push exactly once
    links = [r for r in records if r["kind"] == "link"]
    assert len(links) == 1 and links[0]["ok"], links
    if "during_step" in links[0]:  # lost during that push: the step resolved there
        lost = steps[links[0]["during_step"] - 1]
        assert lost["report"]["status"] == "comms_lost" and lost["outcome"] in ("observed", "unknown"), lost
    else:  # lost before a push: the arm's checks found it down and waited
        assert links[0]["before_step"] in (2, 3), links
    looks = [(o["why"], o["before_step"]) for o in records if o["kind"] == "observe"]
    for r in steps[:-1]:
        if r["outcome"] == "unknown":
            assert ("unknown outcome", r["step"] + 1) in looks, looks
    assert "the link is back" in err


class Proxy:
    """A TCP relay on 127.0.0.1 between ``miil live`` and the bridge, whose link the test cuts (every
    connection closed; new ones refused until ``restore``): a network that drops while the bridge
    and its world go on. Its threads end with ``close``."""

    def __init__(self, target_port: int):
        self.target, self.up, self.pairs = target_port, True, []
        self.listener = socket.socket()
        self.listener.bind(("127.0.0.1", 0))
        self.listener.listen()
        self.port = self.listener.getsockname()[1]
        self.threads = [threading.Thread(target=self._accept, daemon=True)]
        self.threads[0].start()

    def _accept(self):
        while True:
            try:
                conn, _ = self.listener.accept()
            except OSError:  # closed
                return
            if not self.up:
                conn.close()
                continue
            far = socket.create_connection(("127.0.0.1", self.target))
            self.pairs.append((conn, far))
            for a, b in ((conn, far), (far, conn)):
                t = threading.Thread(target=self._pump, args=(a, b), daemon=True)
                t.start()
                self.threads.append(t)

    @staticmethod
    def _pump(a, b):
        try:
            while data := a.recv(65536):
                b.sendall(data)
        except OSError:
            pass
        for s in (a, b):
            try:
                s.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass

    def cut(self):
        self.up = False
        for pair in self.pairs:
            for s in pair:
                try:
                    s.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass
                s.close()
        self.pairs.clear()

    def restore(self):
        self.up = True

    def close(self):
        self.cut()
        self.listener.close()
        for t in self.threads:
            t.join(timeout=10)


@pytest.mark.slow  # a ROS session of 2 pushes (about 2 min on the 2-core CI machine)
def test_a_link_lost_during_a_push_is_resolved_in_its_step_and_the_session_goes_on(bridge, tmp_path):
    """Issue 38 item 4: the network between ``miil live`` and the bridge drops during push 1 (the
    bridge stops the arm: its commander's connection went) and comes back 2 s later: the push is
    recorded, the link waited for within the step and the arm's state read back (a ``link`` record
    ``during_step`` 1 with the joints), the step resolved by a look (observed, learnt from), and the
    session goes on to push 2."""
    proxy = Proxy(bridge.port)
    out = tmp_path / "live"
    live = Live(f"ws://127.0.0.1:{proxy.port}", out, "--actions", "2")
    try:
        live.wait_for("step 1/2: pushing segment")
        time.sleep(0.3)  # under way (the bridge's arm runs 8x real time: a push takes about 1 s)
        proxy.cut()
        time.sleep(2.0)
        proxy.restore()
        assert live.finish() == 0, "".join(live.errors)[-3000:]
    finally:
        live.close()
        proxy.close()
    records = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    kinds = [r["kind"] for r in records]
    assert kinds == ["begin", "push", "link", "step", "push", "step"], kinds
    link, step1 = records[2], records[3]
    assert link["during_step"] == 1 and link["ok"] and len(link["joints"]) == 7, link
    assert step1["report"]["status"] == "comms_lost" and step1["outcome"] == "observed" and step1["learnt"]
    assert records[5]["step"] == 2 and records[5]["outcome"] in ("observed", "rejected")
    assert "the link is back" in "".join(live.errors)


class Live:
    """``miil live --robot ros`` as a subprocess whose output is read as it comes."""

    def __init__(self, url, out, *extra):
        cmd = [sys.executable, "-m", "studies.cli", "live", "--robot", "ros", "--url", url, "--actions", "10",
               "--out", str(out), "--no-rerun", "--no-png", "--reconnect-timeout", "180", *extra]  # fmt: skip
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT,
                                     env=ENV)  # fmt: skip
        self.lines, self.errors = [], []
        self.readers = [
            threading.Thread(target=lambda: self.lines.extend(self.proc.stdout), daemon=True),
            threading.Thread(target=lambda: self.errors.extend(self.proc.stderr), daemon=True),
        ]
        for r in self.readers:
            r.start()

    def wait_for(self, prefix, timeout=400):
        deadline = time.monotonic() + timeout
        while not any(line.startswith(prefix) for line in self.lines):
            assert self.proc.poll() is None and time.monotonic() < deadline, "".join(self.errors)[-3000:]
            time.sleep(0.05)

    def finish(self, timeout=600) -> int:
        try:
            return self.proc.wait(timeout=timeout)
        finally:
            self.close()

    def close(self):
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        for r in self.readers:
            r.join(timeout=10)
        self.proc.stdout.close()
        self.proc.stderr.close()


@pytest.mark.slow
def test_a_scripted_session_survives_a_bridge_restart_a_client_kill_and_ctrl_c(bridge, tmp_path):
    """Issue 20's 'done when': 10 actions over the bridge; the bridge is killed and restarted after
    step 2, the client killed (SIGKILL) during step 5, the resumed client interrupted (Ctrl-C)
    during step 7, resumed again: the log shows every push exactly once (the killed one, found
    without its report on resume, as outcome unknown)."""
    out = tmp_path / "live"
    live = Live(bridge.url, out)
    try:
        live.wait_for("step 2/10: pushed")
        bridge.kill()
        time.sleep(1.0)
        bridge.start()
        live.wait_for("step 5/10: pushing segment")
        time.sleep(0.5)
        live.proc.kill()  # the client dies mid-push; the bridge stops the arm
    finally:
        live.close()
    live = Live(bridge.url, out, "--resume")
    try:
        live.wait_for("step 7/10: pushing segment")
        time.sleep(0.5)
        live.proc.send_signal(signal.SIGINT)
        assert live.proc.wait(timeout=60) == 130
    finally:
        live.close()
    live = Live(bridge.url, out, "--resume")
    assert live.finish() == 0, "".join(live.errors)[-3000:]
    records = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines() if line.strip()]
    steps = [r["step"] for r in records if r["kind"] == "step"]
    assert steps == list(range(1, 11)), steps  # every push exactly once, in order
    pushes = [r["step"] for r in records if r["kind"] == "push"]  # each written before it ran
    assert pushes == steps
    killed = next(r for r in records if r["kind"] == "step" and r["step"] == 5)
    assert killed["outcome"] == "unknown" and "ended during the push" in killed["look_error"]
    assert next(r for r in records if r["kind"] == "step" and r["step"] == 7)["outcome"] == "interrupted"
    assert any(r["kind"] == "link" and r["ok"] for r in records)
    assert [r["why"] for r in records if r["kind"] == "observe"].count("resume") == 2
    summary = json.loads((out / "summary.json").read_text())
    assert summary["steps"] == 10 and len(summary["invocations"]) == 3
