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

A failed write (a full disk, a file-size limit, a read-only folder) raises ``WriteError``, an
``OSError`` whose message is one line naming the file and the cause; ``miil`` prints it and exits
with code 1, and the work folder is deleted as for any failure, so ``--out`` is as it was.

A work folder is locked (``flock``) by the process that made it. A run into ``--out`` first deletes
the work folders beside it that dead runs left (``.NAME.tmp-PID`` whose PID is gone and whose lock
is free; ``.NAME.partial`` whose lock is free and that holds no checkpoint), never one of a live run.

``interruptible()`` makes a Ctrl-C impossible to lose (a ``KeyboardInterrupt`` raised inside a
callback that swallows it, as JAX's garbage-collection hook does, is raised again at the next
``phase`` and before the commit). ``phase(name)`` is also a test hook: with the environment variable
``MIIL_TEST_PAUSE_AT`` set, it prints ``miil: phase NAME`` to standard error, and at the phase it
names it sleeps for a minute, so that a test can interrupt the command there. SIGTERM is handled
as SIGINT is: the ``Interrupted`` exception (a ``KeyboardInterrupt``) carries the signal's number.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import math
import os
import re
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
    "CHECKPOINT_KEYS",
    "PAUSE_ENV",
    "SIGNALS",
    "Interrupted",
    "OutputError",
    "WriteError",
    "atomic_path",
    "check_interrupt",
    "check_out",
    "clean_dead_work",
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

CHECKPOINT_KEYS = ("config", "progress")  # what a checkpoint's manifest holds beside sequence and state
SIGNALS = (signal.SIGINT, signal.SIGTERM)  # handled by interruptible(), blocked during the commit

_interrupted = threading.Event()  # set by interruptible()'s handler
_signum = [signal.SIGINT]  # the signal that set it


class OutputError(ValueError):
    """``--out`` cannot take the results (the message says why and what to do)."""


class WriteError(OSError):
    """A file could not be written: ``str()`` is one line naming the file and the cause."""

    def __init__(self, path, cause: BaseException):
        reason = getattr(cause, "strerror", None) or str(cause) or type(cause).__name__
        super().__init__(getattr(cause, "errno", None) or errno.EIO, " ".join(str(reason).split()))
        self.path = str(path)
        self.reason = " ".join(str(reason).split())

    def __str__(self) -> str:
        return f"cannot write {self.path}: {self.reason}"


class Interrupted(KeyboardInterrupt):
    """A SIGINT or SIGTERM under ``interruptible``; ``signum`` says which."""

    def __init__(self, signum: int = signal.SIGINT):
        super().__init__(signal.Signals(signum).name)
        self.signum = int(signum)


@contextlib.contextmanager
def _writing(path) -> Iterator[None]:
    """Turns an ``OSError`` of the body into a ``WriteError`` naming ``path``."""
    try:
        yield
    except WriteError:
        raise
    except OSError as e:
        raise WriteError(path, e) from e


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
        with _writing(path):
            yield tmp
            with open(tmp, "rb+") as f:
                os.fsync(f.fileno())
            os.replace(tmp, path)
    finally:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)


def write_text(path, text: str) -> None:
    """Writes ``text`` to ``path`` atomically (``WriteError`` when it cannot)."""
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


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


def _lock(folder: Path) -> int | None:
    """An exclusive ``flock`` on ``folder`` (its descriptor), or None when another process holds it."""
    fd = os.open(folder, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        return None
    return fd


def _unlock(fd: int | None) -> None:
    if fd is not None:
        os.close(fd)  # releases the flock


def _work_of_dead_run(folder: Path) -> bool:
    """Whether no process holds ``folder``'s lock (true of a folder that a killed run left)."""
    try:
        fd = _lock(folder)
    except OSError:
        return False
    _unlock(fd)
    return fd is not None


def clean_dead_work(out) -> list[Path]:
    """Deletes the work folders beside ``out`` that dead runs left (module docstring): every
    ``.NAME.tmp-PID`` whose PID is gone and whose lock is free, and a ``.NAME.partial`` whose lock
    is free and that holds no checkpoint. Returns what it deleted."""
    out = Path(out)
    parent = out.absolute().parent
    pattern = re.compile(re.escape(f".{out.name}.tmp-") + r"(\d+)")
    deleted = []
    try:
        names = os.listdir(parent)
    except OSError:
        return deleted
    for name in names:
        m = pattern.fullmatch(name)
        path = parent / name
        if m is None or not path.is_dir() or path.is_symlink():
            continue
        if int(m.group(1)) != os.getpid() and not _pid_alive(int(m.group(1))) and _work_of_dead_run(path):
            shutil.rmtree(path, ignore_errors=True)
            deleted.append(path)
    partial = partial_dir(parent / out.name)
    if partial.is_dir() and not partial.is_symlink() and _work_of_dead_run(partial):
        try:
            manifest = read_checkpoint_manifest(partial / CHECKPOINT)
        except OutputError:
            manifest = "damaged"  # kept: --resume names it, --overwrite discards it
        if manifest is None:
            shutil.rmtree(partial, ignore_errors=True)
            deleted.append(partial)
    return deleted


@contextlib.contextmanager
def output_dir(
    out, overwrite: bool = False, *, resumable: bool = False, resume: bool = False
) -> Iterator[Path]:
    """Yields the work folder for ``out``'s results and renames it into place when the body returns
    (module docstring). ``resumable``: the work folder is ``partial_dir(out)``, kept on failure
    when it holds a checkpoint; without ``resume`` an existing one is refused (``overwrite``
    discards it); ``resume``: it must hold a checkpoint (``read_checkpoint``). A work folder of a
    run that is still going is never touched: it is refused (``.partial``) or left alone."""
    out = check_out(out, overwrite)
    clean_dead_work(out)
    if resumable:
        work = partial_dir(out)
        if work.is_dir() and not _work_of_dead_run(work):
            raise OutputError(f"{work} is being written by another miil run for --out {out}: wait for it")
        if resume and read_checkpoint_manifest(work / CHECKPOINT) is None:
            raise OutputError(f"--resume: {work} holds no checkpoint of an interrupted run to continue")
        if not resume and work.exists():
            if not overwrite:
                raise OutputError(
                    f"{work} holds an interrupted run for --out {out}: --resume continues it, "
                    "--overwrite discards it"
                )
            shutil.rmtree(work)
        with _writing(work):
            work.mkdir(parents=True, exist_ok=True)
    else:
        if resume:
            raise OutputError("--resume: this command cannot resume")
        work = out.with_name(f".{out.name}.tmp-{os.getpid()}")
        if work.exists():  # left by a killed process that had our pid
            shutil.rmtree(work)
        with _writing(work):
            work.mkdir(parents=True)
    lock = _lock(work)
    committed = False
    try:
        yield work
        with _writing(out):
            _commit(work, out, overwrite, drop=CHECKPOINT if resumable else None)
        committed = True
    finally:
        _unlock(lock)
        if not committed and work.exists():
            try:
                keep = resumable and read_checkpoint_manifest(work / CHECKPOINT) is not None
            except OutputError:
                keep = True  # a damaged checkpoint: named by the next --resume, not deleted unasked
            if not keep:
                shutil.rmtree(work, ignore_errors=True)


def _commit(work: Path, out: Path, overwrite: bool, drop: str | None) -> None:
    """Renames ``work`` to ``out`` (the old ``out`` away first, then deleted) and deletes the
    subfolder ``drop`` of the result (the checkpoint: kept in ``work`` until the rename, so that a
    failed rename leaves it resumable), SIGINT and SIGTERM blocked throughout."""
    blocked = threading.current_thread() is threading.main_thread()
    if blocked:
        signal.pthread_sigmask(signal.SIG_BLOCK, set(SIGNALS))
    try:
        if _interrupted.is_set():  # a Ctrl-C that a callback swallowed: never commit after one
            raise Interrupted(_signum[0])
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
            signal.pthread_sigmask(signal.SIG_UNBLOCK, set(SIGNALS))


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


# ------------------------------------------------------------------------------- checkpoints
def write_checkpoint(folder, arrays: dict, manifest: dict) -> None:
    """Writes ``arrays`` (name -> numpy array) and ``manifest`` (strict JSON, holding
    ``CHECKPOINT_KEYS``) as the checkpoint in ``folder``: ``state-N.npz`` first, then
    ``manifest.json`` naming it (both atomic), then the older states are deleted, so the manifest
    always names a complete state."""
    missing = [k for k in CHECKPOINT_KEYS if k not in manifest]
    if missing:
        raise ValueError(f"a checkpoint's manifest needs {', '.join(missing)}")
    folder = Path(folder)
    with _writing(folder):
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


def _damaged(path, why: str):
    raise OutputError(f"{path}: damaged checkpoint ({why}); --overwrite discards the interrupted run")


def read_checkpoint_manifest(folder) -> dict | None:
    """The manifest of the checkpoint in ``folder``, or None when there is none (no manifest, or one
    naming a state that was never written). A manifest that is not what ``write_checkpoint`` writes
    (not JSON, not an object, no ``sequence``, ``state`` or ``CHECKPOINT_KEYS``) raises
    ``OutputError`` naming the file."""
    path = Path(folder) / "manifest.json"
    if not path.is_file():
        return None
    try:
        manifest = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, ValueError) as e:
        _damaged(path, f"not JSON: {' '.join(str(e).split())}")
    if not isinstance(manifest, dict):
        _damaged(path, f"a JSON {type(manifest).__name__}, not an object")
    sequence, state = manifest.get("sequence"), manifest.get("state")
    if isinstance(sequence, bool) or not isinstance(sequence, int) or sequence < 0:
        _damaged(path, f"sequence must be a count; got {sequence!r}")
    if not isinstance(state, str) or re.fullmatch(r"state-\d+\.npz", state) is None:
        _damaged(path, f"state must name a state-N.npz beside it; got {state!r}")
    missing = [k for k in CHECKPOINT_KEYS if k not in manifest]
    if missing:
        _damaged(path, f"no {', '.join(missing)}")
    return manifest if (Path(folder) / state).is_file() else None


def read_checkpoint(folder) -> tuple[dict, dict] | None:
    """``(arrays, manifest)`` of the checkpoint in ``folder`` (``write_checkpoint``), or None; a
    damaged manifest or state raises ``OutputError`` naming the file."""
    manifest = read_checkpoint_manifest(folder)
    if manifest is None:
        return None
    path = Path(folder) / manifest["state"]
    try:
        with open(path, "rb") as fh, np.load(fh, allow_pickle=False) as f:  # closed also when np.load fails
            arrays = {name: f[name] for name in f.files}
    except Exception as e:  # zipfile, numpy's format, the OS: all mean the state cannot be used
        _damaged(path, f"{type(e).__name__}: {' '.join(str(e).split())}")
    return arrays, manifest


# ------------------------------------------------------------------------------- interrupts
@contextlib.contextmanager
def interruptible() -> Iterator[None]:
    """While active, SIGINT and SIGTERM raise ``Interrupted`` (a ``KeyboardInterrupt``) and also set
    a flag that ``phase``, ``check_interrupt`` and the commit check, so that an interrupt swallowed
    by a callback is not lost (nor reported as an "Exception ignored" traceback: it is raised again
    at the next check)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        _signum[0] = signum
        _interrupted.set()
        raise Interrupted(signum)

    def unraisable(info):  # an interrupt raised in a gc callback: flagged, raised again later
        if not (isinstance(info.exc_value, KeyboardInterrupt) and _interrupted.is_set()):
            previous_hook(info)

    _interrupted.clear()
    _signum[0] = signal.SIGINT
    previous = {s: signal.signal(s, handler) for s in SIGNALS}
    previous_hook, sys.unraisablehook = sys.unraisablehook, unraisable
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
        sys.unraisablehook = previous_hook
        _interrupted.clear()


def check_interrupt() -> None:
    """Raises ``KeyboardInterrupt`` if a Ctrl-C came (under ``interruptible``) and was swallowed."""
    if _interrupted.is_set():
        raise Interrupted(_signum[0])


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
