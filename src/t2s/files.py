"""Atomic file writes: a kill at any moment leaves either the old file or the new one.

Every file t2s writes goes through :func:`atomic_path`: it is written under a
temporary name in the same directory, flushed to disk, then renamed over the target
(``os.replace`` is atomic on POSIX). Readers therefore never see a half-written file, and
a crashed or killed run leaves at most stray ``*.tmp-<pid>`` files, which are ignored.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import os
from collections.abc import Iterator
from pathlib import Path

import numpy as np

TMP_MARK = ".tmp-"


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
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.with_name(f"{target.name}{TMP_MARK}{os.getpid()}")
    try:
        yield tmp
        _fsync(tmp)
        os.replace(tmp, target)
        _fsync_dir(target.parent)
    finally:
        tmp.unlink(missing_ok=True)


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
