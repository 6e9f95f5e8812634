"""Training-step benchmark: where one behaviour-cloning step on cached features goes.

For a run profile's policy (T2S and its nn.Linear twin) training on one task's real
feature cache, each step of ``train_task``'s loop is split into its parts, timed with
``perf_counter`` around each: ``batch`` (gathering the windows from the memory-mapped
cache), ``noise`` (input noise, ``perturb``), ``forward`` (the loss), ``backward``,
``clip`` (gradient clipping) and ``optimizer`` (AdamW step and the LR schedule; T2S also
with AdamW's unfused default, as training ran before). Overhead = batch + noise, as a
share of the step. Variants alternate, --reps times; medians.

Run:  .venv/bin/python benchmarks/training_step.py --data data/demos_action_noise0.1/libero_goal [--task 0]
          [--profile laptop] [--reps 5] [--steps 30]
Writes benchmarks/results/training_step.md.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time
from pathlib import Path

import numpy as np
import torch

from t2s.data.dataset import WindowDataset
from t2s.data.features import load_features
from t2s.lifelong.config import profile as run_profile
from t2s.lifelong.trainer import make_optimizer, perturb
from t2s.models import LinearPolicy, T2SPolicy
from t2s.threads import flush_denormals, torch_threads

RESULTS = Path(__file__).resolve().parent / "results"
PARTS = ("batch", "noise", "forward", "backward", "clip", "optimizer")


def step_parts(policy, data: WindowDataset, config, steps: int, seed: int, fused: bool = True) -> dict[str, float]:
    """Median seconds per part over ``steps`` training steps of ``train_task``'s loop
    (``fused=False``: AdamW's default per-tensor loops, what training used before)."""
    params = [p for p in policy.trainable_parameters() if p.requires_grad]
    optimizer, schedule = make_optimizer(params, config, steps)
    if not fused:
        optimizer = torch.optim.AdamW(params, lr=config.lr, weight_decay=config.weight_decay)
        schedule = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda step: 1.0)
    batches = data.batches(config.batch_size, np.random.default_rng(seed))
    times: dict[str, list[float]] = {p: [] for p in PARTS}
    policy.train()
    with torch_threads(config.threads), flush_denormals():
        for _ in range(steps + 1):  # the first step (allocations, page faults) is not counted
            t = [time.perf_counter()]
            batch = next(batches)
            t.append(time.perf_counter())
            noisy = perturb(batch, policy, config)
            t.append(time.perf_counter())
            loss = policy.loss(noisy, 0)
            t.append(time.perf_counter())
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            t.append(time.perf_counter())
            torch.nn.utils.clip_grad_norm_(params, config.grad_clip)
            t.append(time.perf_counter())
            optimizer.step()
            schedule.step()
            t.append(time.perf_counter())
            for part, a, b in zip(PARTS, t, t[1:]):
                times[part].append(b - a)
    return {p: statistics.median(v[1:]) for p, v in times.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--data", type=Path, required=True, help="a demo directory with its feature cache")
    parser.add_argument("--task", type=int, default=0, help="which demo file (sorted) of the directory")
    parser.add_argument("--profile", default="laptop")
    parser.add_argument("--reps", type=int, default=5)
    parser.add_argument("--steps", type=int, default=30)
    args = parser.parse_args()
    config = run_profile(args.profile)
    torch.manual_seed(0)
    load = " ".join(f"{x:.1f}" for x in os.getloadavg())
    features = load_features(args.data, vision_form=config.policy.visual)[args.task]
    data = WindowDataset({0: features}, config.policy.history, config.policy.chunk)
    t2s = T2SPolicy(config.policy, 10)
    t2s.add_task(0, torch.as_tensor(features.language))
    twin = LinearPolicy(config.policy)
    for policy in (twin, t2s):
        policy.fit_proprio_normalisation(features.proprio)
    variants = {"Linear twin": (twin, True), "T2S": (t2s, True), "T2S, AdamW unfused (before)": (t2s, False)}
    runs = {name: [] for name in variants}
    for rep in range(args.reps):
        for name, (policy, fused) in variants.items():
            runs[name].append(step_parts(policy, data, config.train, args.steps, seed=rep, fused=fused))
    lines = [
        "# Training-step benchmark: where a step on cached features goes", "",
        f"Machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}, "
        f"{config.train.threads} thread(s); load average at start {load}. Profile `{args.profile}` (batch "
        f"{config.train.batch_size}, history {config.policy.history}, chunk {config.policy.chunk}, feature noise "
        f"{config.train.feature_noise}), {features.path.name if hasattr(features, 'path') else args.data.name} "
        f"task {args.task}: {len(data)} windows.",
        f"Command: `.venv/bin/python benchmarks/training_step.py --data {args.data} --task {args.task} "
        f"--profile {args.profile} --reps {args.reps} --steps {args.steps}`; per part the median over steps, "
        f"then over {args.reps} alternating reps.", "",
        "| policy | " + " | ".join(f"{p} ms" for p in PARTS) + " | step ms | batch + noise share | samples/s |",
        "|---|" + "---|" * (len(PARTS) + 3),
    ]
    for name, reps in runs.items():
        med = {p: statistics.median(r[p] for r in reps) for p in PARTS}
        step = sum(med.values())
        lines.append(f"| {name} | " + " | ".join(f"{1000 * med[p]:.2f}" for p in PARTS)
                     + f" | {1000 * step:.1f} | {100 * (med['batch'] + med['noise']) / step:.0f}% | "
                     f"{config.train.batch_size / step:.0f} |")
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "training_step.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
