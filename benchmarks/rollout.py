"""Rollout benchmark: evaluation steps/s against the raw env stepping loop, 1 vs 2 workers.

- raw loop: one env in this process, the same two 128×128 cameras, a fixed action per
  step — what the simulator alone costs;
- evaluation: ``EnvPool`` with W worker envs, each encoding its two cameras with the
  frozen EfficientNet-Lite0, and a ``PolicyActor`` (laptop-profile T2S policy, batched
  over the live envs) in the main process, the same step budget per env.

Overhead = 1 − (evaluation steps/s with 1 worker) / (raw steps/s): what the policy,
encoder and process plumbing add (target ≤ 15%). Variants alternate, --reps times; medians.
Writes benchmarks/results/rollout.md.

Run:  .venv/bin/python benchmarks/rollout.py [--suite libero_goal --task 8] [--reps 3] [--steps 60]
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
import torch.nn.functional as F

from t2s.envs.libero_env import make_env
from t2s.envs.rollout import EnvPool, EnvSpec, PolicyActor
from t2s.envs.suites import evaluation_init_states
from t2s.models import PolicyConfig, T2SPolicy

RESULTS = Path(__file__).resolve().parent / "results"
ACTION = np.array([0.2, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0])


def raw_steps_per_second(env, state: np.ndarray, steps: int) -> float:
    env.reset_to(state, seed=0)
    start = time.perf_counter()
    for _ in range(steps):
        env.step(ACTION)
    return steps / (time.perf_counter() - start)


def pool_steps_per_second(pool: EnvPool, actor: PolicyActor, states: np.ndarray, steps: int) -> float:
    episodes = range(len(pool.workers))  # one episode per worker, all running `steps` steps
    start = time.perf_counter()
    results = pool.evaluate(actor, states, episodes, max_steps=steps, seed=0)
    return sum(r.steps for r in results) / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--suite", default="libero_goal")
    parser.add_argument("--task", type=int, default=8)
    parser.add_argument("--reps", type=int, default=3)
    parser.add_argument("--steps", type=int, default=60)
    args = parser.parse_args()
    torch.set_num_threads(1)
    load = " ".join(f"{x:.1f}" for x in os.getloadavg())
    states = evaluation_init_states(args.suite, args.task)
    policy = T2SPolicy(PolicyConfig.profile("laptop"), 1)
    language = F.normalize(torch.randn(384), dim=0)
    policy.add_task(0, language)
    env = make_env(args.suite, args.task)
    pools = {w: EnvPool(EnvSpec(args.suite, args.task, vision="pooled"), w) for w in (1, 2)}
    rates: dict[str, list[float]] = {"raw env loop (1 process)": [], "evaluation, 1 worker": [],
                                     "evaluation, 2 workers": []}
    try:
        for _ in range(args.reps):
            rates["raw env loop (1 process)"].append(raw_steps_per_second(env, states[0], args.steps))
            for w, pool in pools.items():
                actor = PolicyActor(policy, 0, language.numpy())
                rates[f"evaluation, {w} worker{'s' if w > 1 else ''}"].append(
                    pool_steps_per_second(pool, actor, states, args.steps))
            print({k: round(v[-1], 2) for k, v in rates.items()}, flush=True)
    finally:
        env.close()
        for pool in pools.values():
            pool.close()
    med = {k: statistics.median(v) for k, v in rates.items()}
    raw = med["raw env loop (1 process)"]
    lines = [
        "# Rollout benchmark: evaluation against the raw env loop", "",
        f"Machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores; "
        f"load average at start {load}. {args.suite} task {args.task}, two 128×128 cameras, fast render profile.",
        f"Command: `.venv/bin/python benchmarks/rollout.py --suite {args.suite} --task {args.task} "
        f"--reps {args.reps} --steps {args.steps}`; medians over {args.reps} alternating reps.", "",
        "| variant | env steps/s (all envs) | vs raw loop |", "|---|---|---|",
        *[f"| {k} | {v:.2f} | {v / raw:.2f} |" for k, v in med.items()], "",
        f"Policy + encoder + process overhead with 1 worker: {100 * (1 - med['evaluation, 1 worker'] / raw):.0f}% "
        "(acting waits for the step and the step for acting: nothing overlaps).",
        f"2 workers: {med['evaluation, 2 workers'] / med['evaluation, 1 worker']:.2f}× one worker's steps/s "
        "(each env encodes its own cameras; only the batched policy runs in the main process).",
    ]
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "rollout.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
