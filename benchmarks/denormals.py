"""Training-step time with and without flushing denormal floats, for both forms of Θ.

Once a Pattention's keys have grown in training its scores are large: a softmax underflows
to denormal probabilities and GeLU of very negative scores to denormal values, and
denormal arithmetic is slow on CPUs. Times one laptop-policy training step (batch 64,
forward + backward + AdamW) at the initial keys and with every token scaled by 20 (keys
and values, as after long training), with `torch.set_flush_denormal` off and on.
Variants interleave, --reps times; medians. Writes benchmarks/results/denormals.md.

Run:  .venv/bin/python benchmarks/denormals.py [--reps 5] [--steps 10]
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time

import torch
import torch.nn.functional as F

from policy_fit import write_results
from t2s.models import PolicyConfig, T2SPolicy


def step_ms(normalisation: str, scale: float, flush: bool, steps: int) -> float:
    torch.set_flush_denormal(flush)
    torch.manual_seed(0)
    policy = T2SPolicy(PolicyConfig.profile("laptop", normalisation=normalisation), 1)
    policy.add_task(0, F.normalize(torch.randn(384), dim=0))
    with torch.no_grad():
        for p in policy.trainable_parameters():
            p.mul_(scale)
    batch = policy.dummy_batch(64, 1, seed=1)
    optimizer = torch.optim.AdamW(policy.trainable_parameters(), lr=1e-3)

    def step() -> None:
        loss = policy.loss(batch, 0)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()

    for _ in range(2):
        step()
    start = time.perf_counter()
    for _ in range(steps):
        step()
    torch.set_flush_denormal(False)
    return 1000 * (time.perf_counter() - start) / steps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--reps", type=int, default=5)
    parser.add_argument("--steps", type=int, default=10)
    args = parser.parse_args()
    torch.set_num_threads(1)
    load = " ".join(f"{x:.1f}" for x in os.getloadavg())
    variants = [(n, s) for n in ("softmax", "l2_gelu") for s in (1.0, 20.0)]
    times: dict[tuple, list[float]] = {(n, s, f): [] for n, s in variants for f in (False, True)}
    for _ in range(args.reps):
        for key in times:
            times[key].append(step_ms(*key, args.steps))
    lines = [
        "# Denormal floats and the training step", "",
        f"Machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}, "
        f"1 thread; load average at start {load}.",
        f"Command: `.venv/bin/python benchmarks/denormals.py --reps {args.reps} --steps {args.steps}`; medians over "
        f"{args.reps} interleaved reps.", "",
        "| Θ | tokens | ms/step, flush off | ms/step, flush on | off / on |", "|---|---|---|---|---|",
    ]
    for n, s in variants:
        off, on = statistics.median(times[(n, s, False)]), statistics.median(times[(n, s, True)])
        lines.append(f"| {n} | {'initial' if s == 1 else f'×{s:g} (grown)'} | {off:.1f} | {on:.1f} | {off / on:.2f} |")
    write_results("denormals.md", lines)


if __name__ == "__main__":
    main()
