"""How torch runs on the CPU: intra-op threads and denormal floats, shared by the encoders,
training and evaluation."""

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


@contextlib.contextmanager
def flush_denormals() -> Iterator[None]:
    """Flush denormal floats to zero while torch runs, then restore the caller's mode.

    Denormal arithmetic is slow on CPUs: eager EfficientNet ran 1.0–1.3× faster with it
    (benchmarks/results/encoders-threads1.md), and once a Pattention's tokens have grown in
    training its attention underflows to denormals: a laptop-policy training step took 66
    instead of 20 ms with softmax, 34 instead of 22 with l2_gelu
    (benchmarks/results/denormals.md). Values below ~1e-38 become 0.
    Torch has no getter for the mode, so it is read off a denormal product.
    """
    was_on = torch.tensor([1e-39], dtype=torch.float32).mul(1.0).item() == 0.0
    torch.set_flush_denormal(True)
    try:
        yield
    finally:
        torch.set_flush_denormal(was_on)
