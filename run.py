#!/usr/bin/env python3
"""Bootstrap and run miil-jax with nothing but Python 3.11+.

    python3 run.py study [miil study options]   the paper's simulated study -> results/study-abstract/
    python3 run.py test  [pytest options]       the test suite (what CI runs), one worker per core
    python3 run.py miil  COMMAND [options]      any other `miil` command (validate, view, ...)

The first call creates ./.venv and installs the package with its test, physics, live and ray
extras; later calls reinstall only when pyproject.toml changes.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import sys
import tempfile
import venv
from pathlib import Path

ROOT = Path(__file__).resolve().parent
VENV = ROOT / ".venv"
BIN = VENV / ("Scripts" if os.name == "nt" else "bin")
STAMP = VENV / ".miil-installed"


def ensure_environment() -> None:
    if sys.version_info < (3, 11):  # noqa: UP036 (run.py runs before any install)
        sys.exit(f"miil-jax needs Python 3.11 or newer; this is {sys.version.split()[0]}")
    want = hashlib.sha256((ROOT / "pyproject.toml").read_bytes()).hexdigest()
    if STAMP.exists() and STAMP.read_text() == want:
        return
    if not (BIN / "python").exists():
        print(f"creating {VENV}", flush=True)
        venv.EnvBuilder(with_pip=True).create(VENV)
    pip = [str(BIN / "python"), "-m", "pip", "install", "--disable-pip-version-check", "-q"]
    print("installing miil-jax and its dependencies (first run only; a few minutes)", flush=True)
    subprocess.run([*pip, "-e", f"{ROOT}[test,physics,live,ray]"], check=True)
    STAMP.write_text(want)


def main(argv: list[str]) -> int:
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in ("study", "test", "miil"):
        print(__doc__.strip())
        return 0 if argv and argv[0] in ("-h", "--help") else 2
    ensure_environment()
    command, rest = argv[0], argv[1:]
    if command == "test":
        return _test(rest)
    if command == "study":
        cmd = [str(BIN / "miil"), "study", *rest]
    else:
        cmd = [str(BIN / "miil"), *rest]
    return subprocess.call(cmd, cwd=ROOT)


def cores() -> int:
    """The CPU cores this process may run on (its affinity mask where the OS has one)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # macOS, Windows
        return os.cpu_count() or 1


def pytest_args(rest: list[str], workers: int) -> list[str]:
    """pytest's arguments: as CI runs it, one pytest-xdist worker per core and each test file on one
    worker (`-n N --dist loadfile`: a file's compiled fixtures are built once), unless `rest` chooses
    workers itself (`-n`, `--numprocesses`, `-p no:xdist`) or there is one core."""
    chosen = any(a.startswith("-n") or a.startswith("--numprocesses") for a in rest)
    chosen = chosen or any(a in ("no:xdist", "-pno:xdist") for a in rest)
    if chosen or workers < 2:
        return list(rest)
    dist = [] if any(a.startswith("--dist") for a in rest) else ["--dist", "loadfile"]
    return ["-n", str(workers), *dist, *rest]


def _test(rest: list[str]) -> int:
    """pytest on one worker per core (`pytest_args`), with one JAX compilation cache for the whole
    run (its workers and every process the tests start: a `miil` subprocess compiles what an earlier
    one compiled once). The cache is made fresh for the run and removed after it, so a run never
    reads another's compilations; a cache directory of your own (JAX_COMPILATION_CACHE_DIR) is used
    as it is."""
    cmd = [str(BIN / "python"), "-m", "pytest", *pytest_args(rest, cores())]
    if os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        return subprocess.call(cmd, cwd=ROOT)
    cache = tempfile.mkdtemp(prefix="miil-jax-test-cache-")
    # An entry that a killed process left half-written is a miss (JAX compiles afresh) and says so
    # in a warning: silenced in the processes the tests start too, whose stderr the tests read.
    quiet = ",".join(f"ignore:Error {v} persistent compilation cache entry" for v in ("reading", "writing"))
    warnings = ",".join(w for w in (os.environ.get("PYTHONWARNINGS", ""), quiet) if w)
    env = dict(os.environ, JAX_COMPILATION_CACHE_DIR=cache, JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
               PYTHONWARNINGS=warnings)  # fmt: skip
    try:
        return subprocess.call(cmd, cwd=ROOT, env=env)
    finally:
        shutil.rmtree(cache, ignore_errors=True)


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
