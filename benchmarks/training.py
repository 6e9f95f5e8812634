"""Policy benchmark: training samples/s and acting latency, T2S against its nn.Linear twin.

For each policy profile (``laptop``: the CPU setting; ``paper``: LIBERO's sizes) it times

- one training step (forward + backward + AdamW step) on a batch of 64 windows of the
  profile's history (``dummy_batch``, the shapes the feature cache gives), as samples per second;
- one ``act_batch`` call for 1 and for 2 rollouts with full histories (what
  evaluation runs per environment step, inside ``Policy.acting``), in milliseconds, and
  one plain call outside it.

T2S is timed as the first task of a 10-task pool and as the 10th (after nine others, shared
tokens gathered). Variants run interleaved, --reps times; the table gives medians and the
ratio to the Linear twin measured in the same run. Writes benchmarks/results/training.md.

Run:  .venv/bin/python benchmarks/training.py [--reps 5] [--steps 10] [--threads 1]
"""

from __future__ import annotations

import argparse
import contextlib
import os
import platform
import statistics
import time
from collections.abc import Callable
from pathlib import Path

import torch
import torch.nn.functional as F

from t2s.models import LinearPolicy, PolicyConfig, T2SPolicy

RESULTS = Path(__file__).resolve().parent / "results"
BATCH, STEPS, NUM_TASKS = 64, 10, 10


def policies(profile: str) -> dict[str, tuple[torch.nn.Module, int]]:
    config = PolicyConfig.profile(profile)
    first = T2SPolicy(config, NUM_TASKS)
    first.add_task(0, F.normalize(torch.randn(384), dim=0))
    tenth = T2SPolicy(config, NUM_TASKS)
    base = torch.randn(384)
    for task in range(NUM_TASKS):
        tenth.add_task(task, F.normalize(base + 0.5 * torch.randn(384), dim=0))
    return {"Linear twin": (LinearPolicy(config), 0), "T2S task 1 of 10": (first, 0),
            "T2S task 10 of 10": (tenth, NUM_TASKS - 1)}


def train_step(policy, task: int) -> Callable[[], None]:
    batch = policy.dummy_batch(BATCH, policy.config.history)
    params = [p for p in policy.trainable_parameters() if p.requires_grad]
    optimizer = torch.optim.AdamW(params, lr=1e-4)
    policy.train()

    def step() -> None:
        optimizer.zero_grad(set_to_none=True)
        policy.loss(batch, task).backward()
        optimizer.step()

    return step


def act(policy, task: int, rollouts: int) -> Callable[[], None]:
    histories = []
    for _ in range(rollouts):
        h = policy.new_history(F.normalize(torch.randn(384), dim=0))
        for _ in range(STEPS):
            h.push(torch.randn(9), torch.randn(1280), torch.randn(1280))
        histories.append(h)
    return lambda: policy.act_batch(histories, task)


def timed(fn: Callable[[], None], n: int, context: contextlib.AbstractContextManager | None = None) -> float:
    with context or contextlib.nullcontext():
        fn()  # warm-up
        start = time.perf_counter()
        for _ in range(n):
            fn()
        return (time.perf_counter() - start) / n


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--reps", type=int, default=5)
    parser.add_argument("--steps", type=int, default=10, help="Training steps (and 5x act calls) per rep.")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.manual_seed(0)
    torch.set_num_threads(args.threads)
    load = " ".join(f"{x:.1f}" for x in os.getloadavg())
    lines = [
        "# Policy benchmark: training throughput and acting latency", "",
        f"Machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, torch "
        f"{torch.__version__}, {args.threads} thread(s); load average at start {load}.",
        f"Command: `.venv/bin/python benchmarks/training.py --reps {args.reps} --steps {args.steps} "
        f"--threads {args.threads}`; medians over {args.reps} interleaved reps; ratio to the Linear twin "
        "of the same run.", "",
        "| profile | policy | train samples/s | ratio | act 1 rollout ms | act 2 rollouts ms | ratio (1) "
        "| act 1, plain call ms |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for profile in ("laptop", "paper"):
        variants = policies(profile)
        fns = {name: (train_step(p, t), act(p, t, 1), act(p, t, 2)) for name, (p, t) in variants.items()}
        times: dict[str, list[list[float]]] = {name: [[], [], [], []] for name in fns}
        for _ in range(args.reps):
            for name, (train, one, two) in fns.items():
                policy, task = variants[name]
                times[name][0].append(timed(train, args.steps))
                times[name][1].append(timed(one, 5 * args.steps, policy.acting(task)))
                times[name][2].append(timed(two, 5 * args.steps, policy.acting(task)))
                times[name][3].append(timed(one, 5 * args.steps))
        med = {name: [statistics.median(t) for t in ts] for name, ts in times.items()}
        base = med["Linear twin"]
        for name, (train, one, two, plain) in med.items():
            lines.append(f"| {profile} | {name} | {BATCH / train:.0f} | {base[0] / train:.2f} | {1000 * one:.1f} | "
                         f"{1000 * two:.1f} | {one / base[1]:.2f} | {1000 * plain:.1f} |")
        print(lines[-3:], flush=True)
    lines += ["", "ratio: throughput relative to the Linear twin (train), latency relative to it (act). "
              "Acting is timed inside `Policy.acting` (what evaluation runs: eval mode set once, a T2S "
              "task's tokens gathered once); the plain call gathers them per call, as every act did before."]
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "training.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
