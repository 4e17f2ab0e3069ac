"""Results on disk: an output folder appears complete or not at all, and JSON is strict.

Every command that writes results (``miil study``, ``miil validate``, ``miil view``) works in a
hidden folder beside ``--out`` (same parent, so one rename moves it) and renames it into place only
when every file is written::

    with outputs.output_dir(args.out, args.overwrite) as work:
        ...                                  # write every file into `work`
    # --out now holds the new results, all of them

* An existing non-empty ``--out`` is refused unless ``overwrite``; ``check_out`` says why in an
  ``OutputError`` (a ``ValueError``, which ``miil`` reports argparse-style, exit code 2) before any
  work starts, as it does for an ``--out`` that is a file, under a file, a symbolic link, or in a
  folder this process cannot write.
* With ``overwrite`` the old folder is renamed away (``.NAME.old-PID``), the new one renamed in and
  the old one deleted. Between the two renames (two ``rename(2)`` calls, microseconds apart)
  ``--out`` does not exist; a crash exactly there leaves both complete folders on disk, the old one
  as ``.NAME.old-PID`` and the new one as the work folder. SIGINT is blocked during the renames.
* If the body raises (an error, a ``KeyboardInterrupt``), the work folder is deleted and ``--out``
  is as it was. ``resumable=True`` (the physics study) works in ``.NAME.partial`` instead and keeps
  it when it holds a checkpoint (``write_checkpoint``), which ``resume=True`` continues; the
  checkpoint is deleted from the results just after the rename.

Files are written through ``atomic_path`` (a temporary file in the same folder, then
``os.replace``, which replaces a symbolic link at the path rather than the file it points to):
``write_json`` (strict JSON: a NaN or infinity raises; a writer puts ``finite_or_null(x)`` and a
reason ``KEY_why`` beside it) and ``write_text``; ``np.savez`` and ``savefig`` write into
``atomic_path``'s temporary path, which keeps the file's suffix.

``interruptible()`` makes a Ctrl-C impossible to lose (a ``KeyboardInterrupt`` raised inside a
callback that swallows it, as JAX's garbage-collection hook does, is raised again at the next
``phase`` and before the commit). ``phase(name)`` is also a test hook: with the environment variable
``MIIL_TEST_PAUSE_AT`` set, it prints ``miil: phase NAME`` to standard error, and at the phase it
names it sleeps for a minute, so that a test can interrupt the command there.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import shutil
import signal
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

__all__ = [
    "CHECKPOINT",
    "PAUSE_ENV",
    "OutputError",
    "atomic_path",
    "check_interrupt",
    "check_out",
    "finite_or_null",
    "interruptible",
    "output_dir",
    "partial_dir",
    "phase",
    "read_checkpoint",
    "read_checkpoint_manifest",
    "write_checkpoint",
    "write_json",
    "write_text",
]

CHECKPOINT = "checkpoint"  # the subfolder of a resumable work folder that holds the checkpoint
PAUSE_ENV = "MIIL_TEST_PAUSE_AT"  # test hook (module docstring)

_interrupted = threading.Event()  # set by interruptible()'s SIGINT handler


class OutputError(ValueError):
    """``--out`` cannot take the results (the message says why and what to do)."""


# ------------------------------------------------------------------------------------ values
def finite_or_null(x):
    """``float(x)``, or None when it is NaN or infinite (put a ``KEY_why`` reason beside it)."""
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


# ------------------------------------------------------------------------------------- files
@contextlib.contextmanager
def atomic_path(path) -> Iterator[Path]:
    """A temporary path beside ``path`` (same suffix) to write to; on success it is fsynced and
    ``os.replace``-d onto ``path``, on failure deleted."""
    path = Path(path)
    tmp = path.with_name(f".{path.stem}.tmp-{os.getpid()}{path.suffix}")
    try:
        yield tmp
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)


def write_text(path, text: str) -> None:
    """Writes ``text`` to ``path`` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def write_json(path, obj, indent: int | None = 2) -> None:
    """Writes ``obj`` as strict JSON (``allow_nan=False``: a NaN or infinity raises ``ValueError``
    naming the file) to ``path``, atomically."""
    try:
        text = json.dumps(obj, indent=indent, allow_nan=False)
    except ValueError as e:
        raise ValueError(f"{path}: {e} (use outputs.finite_or_null and a _why field)") from None
    write_text(path, text + "\n")


# ---------------------------------------------------------------------------------- folders
def partial_dir(out) -> Path:
    """The work folder of a resumable command writing to ``out``: ``.NAME.partial`` beside it."""
    out = Path(out)
    return out.with_name(f".{out.name}.partial")


def check_out(out, overwrite: bool = False) -> Path:
    """Raises ``OutputError`` unless ``out`` can take new results: it must not be a file, a
    symbolic link or under a file; an existing non-empty folder needs ``overwrite``; the nearest
    existing folder above it must be writable. Returns ``Path(out)``. Creates nothing."""
    out = Path(out)
    if not out.name or out.name in (".", ".."):
        raise OutputError(f"--out {out}: give a folder's name, not {out.name or '/'!r}")
    if out.is_symlink():
        raise OutputError(f"--out {out} is a symbolic link: give the folder it points to ({out.resolve()})")
    if out.exists() and not out.is_dir():
        raise OutputError(f"--out {out} is a file, not a folder")
    if out.is_dir() and any(out.iterdir()) and not overwrite:
        raise OutputError(f"--out {out} is not empty: pass --overwrite to replace it, or another folder")
    parent = out.absolute().parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise OutputError(f"--out {out}: {parent} is a file, not a folder")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise OutputError(f"--out {out}: cannot write in {parent}")
    return out


@contextlib.contextmanager
def output_dir(
    out, overwrite: bool = False, *, resumable: bool = False, resume: bool = False
) -> Iterator[Path]:
    """Yields the work folder for ``out``'s results and renames it into place when the body returns
    (module docstring). ``resumable``: the work folder is ``partial_dir(out)``, kept on failure
    when it holds a checkpoint; without ``resume`` an existing one is refused (``overwrite``
    discards it); ``resume``: it must hold a checkpoint (``read_checkpoint``)."""
    out = check_out(out, overwrite)
    if resumable:
        work = partial_dir(out)
        if resume and read_checkpoint_manifest(work / CHECKPOINT) is None:
            raise OutputError(f"--resume: {work} holds no checkpoint of an interrupted run to continue")
        if not resume and work.exists():
            if not overwrite:
                raise OutputError(
                    f"{work} holds an interrupted run for --out {out}: --resume continues it, "
                    "--overwrite discards it"
                )
            shutil.rmtree(work)
        work.mkdir(parents=True, exist_ok=True)
    else:
        if resume:
            raise OutputError("--resume: this command cannot resume")
        work = out.with_name(f".{out.name}.tmp-{os.getpid()}")
        if work.exists():  # left by a killed process that had our pid
            shutil.rmtree(work)
        work.mkdir(parents=True)
    committed = False
    try:
        yield work
        _commit(work, out, overwrite, drop=CHECKPOINT if resumable else None)
        committed = True
    finally:
        if not committed and work.exists():
            if not (resumable and read_checkpoint_manifest(work / CHECKPOINT) is not None):
                shutil.rmtree(work, ignore_errors=True)


def _commit(work: Path, out: Path, overwrite: bool, drop: str | None) -> None:
    """Renames ``work`` to ``out`` (the old ``out`` away first, then deleted) and deletes the
    subfolder ``drop`` of the result (the checkpoint: kept in ``work`` until the rename, so that a
    failed rename leaves it resumable), SIGINT blocked throughout."""
    blocked = threading.current_thread() is threading.main_thread()
    if blocked:
        signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        if _interrupted.is_set():  # a Ctrl-C that a callback swallowed: never commit after one
            raise KeyboardInterrupt
        old = None
        if out.is_dir() and any(out.iterdir()):
            if not overwrite:  # filled since check_out
                raise OutputError(f"--out {out} is not empty: pass --overwrite to replace it")
            old = out.with_name(f".{out.name}.old-{os.getpid()}")
            os.rename(out, old)
        try:
            os.rename(work, out)  # onto nothing, or onto an empty folder
        except OSError:
            if old is not None:
                os.rename(old, out)
            raise
        _fsync_dir(out.absolute().parent)
        if drop is not None:
            shutil.rmtree(out / drop, ignore_errors=True)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    finally:
        if blocked:
            signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


# ------------------------------------------------------------------------------- checkpoints
def write_checkpoint(folder, arrays: dict, manifest: dict) -> None:
    """Writes ``arrays`` (name -> numpy array) and ``manifest`` (strict JSON) as the checkpoint in
    ``folder``: ``state-N.npz`` first, then ``manifest.json`` naming it (both atomic), then the
    older states are deleted, so the manifest always names a complete state."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    previous = read_checkpoint_manifest(folder)
    n = previous["sequence"] + 1 if previous else 0
    state = f"state-{n}.npz"
    with atomic_path(folder / state) as tmp:
        np.savez(tmp, **arrays)
    write_json(folder / "manifest.json", {"sequence": n, "state": state, **manifest})
    for p in folder.glob("state-*.npz"):
        if p.name != state:
            p.unlink(missing_ok=True)


def read_checkpoint_manifest(folder) -> dict | None:
    """The manifest of the checkpoint in ``folder``, or None when there is none."""
    path = Path(folder) / "manifest.json"
    if not path.is_file():
        return None
    manifest = json.loads(path.read_text())
    return manifest if (Path(folder) / manifest["state"]).is_file() else None


def read_checkpoint(folder) -> tuple[dict, dict] | None:
    """``(arrays, manifest)`` of the checkpoint in ``folder`` (``write_checkpoint``), or None."""
    manifest = read_checkpoint_manifest(folder)
    if manifest is None:
        return None
    with np.load(Path(folder) / manifest["state"], allow_pickle=False) as f:
        arrays = {name: f[name] for name in f.files}
    return arrays, manifest


# ------------------------------------------------------------------------------- interrupts
@contextlib.contextmanager
def interruptible() -> Iterator[None]:
    """While active, SIGINT raises ``KeyboardInterrupt`` and also sets a flag that ``phase``,
    ``check_interrupt`` and the commit check, so that an interrupt swallowed by a callback is not
    lost (nor reported as an "Exception ignored" traceback: it is raised again at the next check)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        _interrupted.set()
        raise KeyboardInterrupt

    def unraisable(info):  # an interrupt raised in a gc callback: flagged, raised again later
        if not (isinstance(info.exc_value, KeyboardInterrupt) and _interrupted.is_set()):
            previous_hook(info)

    _interrupted.clear()
    previous, previous_hook = signal.signal(signal.SIGINT, handler), sys.unraisablehook
    sys.unraisablehook = unraisable
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
        sys.unraisablehook = previous_hook
        _interrupted.clear()


def check_interrupt() -> None:
    """Raises ``KeyboardInterrupt`` if a Ctrl-C came (under ``interruptible``) and was swallowed."""
    if _interrupted.is_set():
        raise KeyboardInterrupt


def phase(name: str) -> None:
    """Marks the start of a phase of a command (``compile``, ``run``, ``write``): raises
    ``KeyboardInterrupt`` if one was swallowed, and is the test hook of the module docstring."""
    check_interrupt()
    pause = os.environ.get(PAUSE_ENV)
    if pause is None:
        return
    print(f"miil: phase {name}", file=sys.stderr, flush=True)
    if pause == name:
        time.sleep(60)
