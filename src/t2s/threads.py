"""Intra-op thread control for torch, shared by the encoders, training and evaluation."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import torch


@contextlib.contextmanager
def torch_threads(threads: int | None) -> Iterator[None]:
    """Run torch ops on ``threads`` intra-op threads (None: leave torch's setting), then restore.

    On a small shared machine fewer threads than cores can be much faster: a descheduled
    worker stalls every parallel op (2 threads were ~10× slower than 1 for MiniLM at load 13
    on 2 cores; acting in an evaluation with busy env workers went from 23 ms to 1.6 s).
    Torch's setting is process-wide, hence the restore.
    """
    before = torch.get_num_threads()
    if threads is not None:
        torch.set_num_threads(threads)
    try:
        yield
    finally:
        torch.set_num_threads(before)
