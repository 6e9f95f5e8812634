"""Helpers shared by the frozen encoders: content hashes for identities, the cache root."""

from __future__ import annotations

import contextlib
import functools
import hashlib
from collections.abc import Iterator
from pathlib import Path

import torch


def file_sha256(path: Path) -> str:
    """SHA-256 of a file's bytes, memoised per (path, size, mtime).

    Identities hash the weights themselves, not just a package version, so a reinstalled or
    edited weights file can never be mistaken for the one a cache was built with; the memo
    keeps that from costing a re-read of ~90 MB every time an encoder is built.
    """
    stat = path.stat()
    return _sha256(str(path.resolve()), stat.st_size, stat.st_mtime_ns)


@functools.lru_cache(maxsize=8)
def _sha256(path: str, size: int, mtime_ns: int) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


@contextlib.contextmanager
def torch_threads(threads: int | None) -> Iterator[None]:
    """Run torch ops on ``threads`` intra-op threads (None: leave torch's setting), then restore.

    On a small shared machine fewer threads than cores can be much faster: a descheduled
    worker stalls every parallel op (2 threads were ~10× slower than 1 for MiniLM at load 13
    on 2 cores). Torch's setting is process-wide, hence the restore.
    """
    before = torch.get_num_threads()
    if threads is not None:
        torch.set_num_threads(threads)
    try:
        yield
    finally:
        torch.set_num_threads(before)
