"""Pattention benchmark: forward+backward time against nn.Linear with as many active parameters.

At the policy's sizes (width d = 64 and 128; T = 10 steps x 4 tokens x batch 32 input rows)
it times one forward+backward pass (gradients to the input and to the trainable tokens) of

- ``nn.Linear(d, d)``: d^2 + d parameters, the baseline;
- Pattention d -> d with a pool of n = K*j tokens, K = 10 tasks, j = d/2 tokens per task, so
  a task's active tokens j*(d + d) = d^2 match the linear layer's weight:
  - ``task 1 of 10``: the first task, all j tokens trainable, one block, nothing gathered;
  - ``task 10 of 10``: the last task after nine others (mu = 0.5, correlated instructions),
    its shared tokens gathered (index_select) from earlier tasks' blocks and detached.

Variants run interleaved, each rep times --iters passes; the table gives the median over --reps
of the time per pass and its ratio to nn.Linear measured in the same run. Writes
benchmarks/results/pattention.md.

Run:  .venv/bin/python benchmarks/pattention.py [--reps 7] [--iters 50] [--threads 1]
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from t2s.models import Pattention, PattentionConfig

RESULTS = Path(__file__).resolve().parent / "results"
WIDTHS = (64, 128)
ROWS = (32, 10 * 4)  # batch, history steps x tokens per step
NUM_TASKS = 10


def pattention_at(d: int, normalisation: str, tasks_before: int) -> Pattention:
    """A d -> d layer whose current task comes after ``tasks_before`` others."""
    config = PattentionConfig(
        d_in=d, d_out=d, n_tokens=NUM_TASKS * d // 2, num_tasks=NUM_TASKS, normalisation=normalisation
    )
    layer = Pattention(config)
    base = torch.randn(384)
    for task in range(tasks_before + 1):
        layer.add_task(task, F.normalize(base + 0.5 * torch.randn(384), dim=0))
    return layer


def pass_fn(module: nn.Module, d: int, task: int | None) -> Callable[[], None]:
    """One forward+backward with a fixed upstream gradient, as inside a network."""
    x = torch.randn(*ROWS, d, requires_grad=True)
    grad = torch.randn(*ROWS, d)
    params = [p for p in module.parameters() if p.requires_grad]

    def run() -> None:
        for p in (x, *params):
            p.grad = None
        out = module(x) if task is None else module(x, task)
        out.backward(grad)

    return run


def variants(d: int) -> dict[str, tuple[Callable[[], None], int]]:
    """name -> (pass, active parameter count)."""
    linear = nn.Linear(d, d)
    rows = {"nn.Linear": (pass_fn(linear, d, None), d * d + d)}
    for normalisation in ("softmax", "l2_gelu"):
        for tasks_before in (0, NUM_TASKS - 1):
            layer = pattention_at(d, normalisation, tasks_before)
            shared = layer.report()[-1].shared
            name = f"Pattention {normalisation}, task {tasks_before + 1} of {NUM_TASKS} ({shared} shared)"
            rows[name] = (pass_fn(layer, d, tasks_before), layer.config.tokens_per_task * 2 * d)
    return rows


def measure(reps: int, iters: int) -> list[tuple[int, str, int, float, float]]:
    """(d, variant, active params, median ms per pass, ratio to nn.Linear)."""
    table = []
    for d in WIDTHS:
        runs = variants(d)
        times: dict[str, list[float]] = {name: [] for name in runs}
        for fn, _ in runs.values():  # warm-up
            for _ in range(5):
                fn()
        for _ in range(reps):
            for name, (fn, _) in runs.items():
                start = time.perf_counter()
                for _ in range(iters):
                    fn()
                times[name].append((time.perf_counter() - start) / iters * 1e3)
        baseline = statistics.median(times["nn.Linear"])
        for name, (_, params) in runs.items():
            ms = statistics.median(times[name])
            table.append((d, name, params, ms, ms / baseline))
    return table


def cpu_name() -> str:
    for line in Path("/proc/cpuinfo").read_text().splitlines():
        if line.startswith("model name"):
            return line.split(":", 1)[1].strip()
    return platform.processor()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--reps", type=int, default=7)
    parser.add_argument("--iters", type=int, default=50)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.manual_seed(0)
    torch.set_num_threads(args.threads)
    table = measure(args.reps, args.iters)
    lines = [
        "# Pattention vs nn.Linear, forward+backward",
        "",
        f"- machine: {cpu_name()}, {os.cpu_count()} cores, {torch.get_num_threads()} torch thread(s), "
        f"torch {torch.__version__}, Python {platform.python_version()}, "
        f"load average {os.getloadavg()[0]:.1f} at the end (a shared machine: compare ratios, not ms)",
        f"- command: `.venv/bin/python benchmarks/pattention.py {' '.join(sys.argv[1:])}`",
        f"- input {ROWS[0]}x{ROWS[1]} rows of width d; "
        f"median over {args.reps} interleaved reps of {args.iters} passes each",
        f"- Pattention: pool n = {NUM_TASKS}*j tokens, j = d/2 per task, mu = 0.5; active parameters = j*2d = d^2",
        "",
        "| d | layer | active params | ms / pass (median) | ratio to nn.Linear |",
        "|---|---|---|---|---|",
        *(f"| {d} | {name} | {params} | {ms:.3f} | {ratio:.2f} |" for d, name, params, ms, ratio in table),
    ]
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "pattention.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
