"""Safe files: atomic writes, one writer per directory, clear errors when the disk says no.

Every file t2s writes goes through :func:`atomic_path`: it is written under a
temporary name in the same directory, flushed to disk, then renamed over the target
(``os.replace`` is atomic on POSIX). Readers therefore never see a half-written file, and
a crashed or killed run leaves at most stray ``*.tmp-<pid>`` files, which are ignored.
A full disk or an unwritable directory is a :class:`t2s.T2SError` naming the file, and
the file it would have replaced is left as it was.

A directory that a long job writes (a run, a demo directory) is held with
:func:`directory_lock` for the job's whole life, so a second process cannot interleave
its writes with the first's.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import functools
import hashlib
import os
import socket
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from t2s import T2SError

TMP_MARK = ".tmp-"
LOCK_FILE = ".t2s.lock"


def cache_root() -> Path:
    """Where derived artefacts (decimated meshes, ONNX exports) live.

    ``$T2S_CACHE_DIR`` or ``~/.cache/t2s``; entries are keyed by content hashes, so
    deleting the folder only costs a rebuild.
    """
    root = os.environ.get("T2S_CACHE_DIR") or os.path.join(os.path.expanduser("~"), ".cache", "t2s")
    return Path(root)


@contextlib.contextmanager
def atomic_path(target: Path) -> Iterator[Path]:
    """Yield a temporary path to write; on success it replaces ``target`` atomically."""
    target = Path(target)
    tmp = target.with_name(f"{target.name}{TMP_MARK}{os.getpid()}")
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        yield tmp
        _fsync(tmp)
        os.replace(tmp, target)
        _fsync_dir(target.parent)
    except OSError as err:
        raise _write_error(target, err) from None
    finally:
        tmp.unlink(missing_ok=True)


def _write_error(target: Path, err: OSError) -> T2SError:
    kept = " (its last complete version is kept)" if target.exists() else ""
    if err.errno == errno.ENOSPC:
        why = "the disk is full: free space there, then rerun the same command to continue"
    elif err.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
        why = "the directory is not writable: fix its permissions or choose another output directory"
    else:
        why = f"{err.strerror or err}"
    return T2SError(f"cannot write {target}{kept}: {why}")


@contextlib.contextmanager
def directory_lock(directory: Path, job: str, wait: bool = False) -> Iterator[None]:
    """Hold ``directory`` for this process while the block runs.

    If another process holds it, refuse (a run: two writers of one run are a mistake) or, with
    ``wait``, say so on stderr and wait for it (data making: the second job of two started
    together on one data directory then finds the work done and goes on, as a sweep should).
    The lock is an ``flock`` on ``directory/.t2s.lock``, which the kernel releases when its
    holder exits however it exits, so the lock of a killed process is stale by construction
    and the next job simply takes it. The file names its holder (host, pid, job, since when)
    for the message a second process gets.
    """
    directory = Path(directory)
    try:
        directory.mkdir(parents=True, exist_ok=True)
        fd = os.open(directory / LOCK_FILE, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError as err:
        raise _write_error(directory / LOCK_FILE, err) from None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 4096, 0).decode(errors="replace").strip() or "another process"
            if not wait:
                raise T2SError(f"{directory} is in use by {holder}; wait for it to finish (or stop it) "
                               "before running another job on the same directory") from None
            print(f"{job}: waiting for {directory}, in use by {holder}", file=sys.stderr, flush=True)
            fcntl.flock(fd, fcntl.LOCK_EX)
        os.ftruncate(fd, 0)
        since = time.strftime("%Y-%m-%d %H:%M:%S")
        os.pwrite(fd, f"pid {os.getpid()} on {socket.gethostname()} ({job}, since {since})\n".encode(), 0)
        yield
    finally:
        os.close(fd)  # releases the flock


def save_npz(target: Path, **arrays: np.ndarray) -> None:
    """``np.savez`` made atomic (used for the stage-1 rollout records)."""
    with atomic_path(target) as tmp, open(tmp, "wb") as f:
        np.savez(f, **arrays)


def write_text(target: Path, text: str) -> None:
    with atomic_path(target) as tmp:
        tmp.write_text(text, encoding="utf-8")


def is_temporary(path: Path) -> bool:
    return TMP_MARK in path.name


def _fsync(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _fsync_dir(path: Path) -> None:
    """Make the rename itself durable (a power cut right after it keeps the new name)."""
    with contextlib.suppress(OSError):
        _fsync(path)


def file_sha256(path: Path) -> str:
    """SHA-256 of a file's bytes, memoised per (path, size, mtime).

    Identities and cache keys hash the bytes themselves, not a name or version, so an edited
    weights file or a regenerated dataset is never mistaken for the one a cache was built
    from; the memo keeps that from costing a re-read every time it is asked.
    """
    stat = path.stat()
    return _sha256(str(path.resolve()), stat.st_size, stat.st_mtime_ns)


@functools.lru_cache(maxsize=256)
def _sha256(path: str, size: int, mtime_ns: int) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()
