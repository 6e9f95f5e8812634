"""What μ costs a task in fit: T2S learning a suite's tasks in order, once per μ.

μ caps the share of a task's j tokens that it reuses, frozen, from earlier tasks (the rest
it trains fresh). For each μ this learns tasks 0..K−1 of a suite in order with the pools
planned for all of the suite's tasks and the lifelong selection (laptop profile, MSE head,
--epochs per task, plain behaviour cloning as benchmarks/policy_fit.py), and reports per
task the share of its active tokens it trained and its greedy action MSE on its own
training windows afterwards, beside the mean predictor's. A fit, not closed-loop success:
it shows how much of a task's capacity to fit its demos the frozen shared tokens keep.
Writes benchmarks/results/mu_fit.md.

Run:  .venv/bin/python benchmarks/mu_fit.py --data data/demos_action_noise0.1/libero_goal --tasks 4 [--mu 0.5,0.9]
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import numpy as np
import torch

from policy_fit import fit_config, greedy_mse, write_results
from t2s.data.dataset import WindowDataset
from t2s.data.features import load_features
from t2s.lifelong.trainer import train_task
from t2s.models import PolicyConfig, T2SPolicy


def fresh_share(policy: T2SPolicy, data: WindowDataset, task: int) -> float:
    """Mean over layers of the fresh tokens' share of Θ's weight on 64 of the task's windows."""
    probe = data.gather(np.linspace(0, len(data) - 1, 64).astype(int))
    return float(np.mean([b["fresh_weight_share"] for b in policy.token_balance(probe, task).values()]))


def learn_in_order(features: list, mu: float, normalisation: str, epochs: int,
                   lr: float) -> list[tuple[float, float, float, float]]:
    """Per task, learnt one after another: (trained share of active tokens, fresh tokens' share
    of Θ's weight before and after training, mean greedy MSE)."""
    config = PolicyConfig.profile("laptop", mu=mu, normalisation=normalisation)
    torch.manual_seed(0)
    policy = T2SPolicy(config, num_tasks=10)
    policy.fit_proprio_normalisation(features[0].proprio)
    rows = []
    for k, task in enumerate(features):
        policy.add_task(k, task.language)
        data = WindowDataset({k: task}, config.history, config.chunk)
        before = fresh_share(policy, data, k)
        train_task(policy, k, data, fit_config(epochs, lr), np.random.default_rng(k))
        layers = policy.token_report()[k]
        specific = sum(row.specific for row in layers.values())
        active = sum(row.specific + row.shared for row in layers.values())
        rows.append((specific / active, before, fresh_share(policy, data, k),
                     float(greedy_mse(policy, data, k).mean())))
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--data", type=Path, required=True)
    parser.add_argument("--tasks", type=int, default=4, help="Learn the directory's first N tasks (by task id).")
    parser.add_argument("--mu", default="0.5,0.9")
    parser.add_argument("--normalisation", default="l2_gelu")
    parser.add_argument("--epochs", type=int, default=3)
    parser.add_argument("--lr", type=float, default=1e-3)
    args = parser.parse_args()
    torch.set_num_threads(1)
    features = sorted(load_features(args.data), key=lambda f: f.task_id)[: args.tasks]
    load = " ".join(f"{x:.1f}" for x in os.getloadavg())
    header = " | ".join(f"task {f.task_id}" for f in features)
    lines = [
        "# μ and fit: T2S learning tasks in order", "",
        f"Data: {features[0].suite} tasks {[f.task_id for f in features]}; laptop profile, {args.normalisation}, "
        f"pools planned for 10 tasks, {args.epochs} epochs per task, lr {args.lr}, batch 64; load average {load}.",
        f"Command: `.venv/bin/python benchmarks/mu_fit.py --data {args.data} --tasks {args.tasks} --mu {args.mu} "
        f"--normalisation {args.normalisation} --epochs {args.epochs}`", "",
        "Each cell: trained / active tokens %; the fresh tokens' share of Θ's weight on the task's windows "
        "before → after its training (mean over layers); greedy MSE (mean of 7 dims) on its own windows.", "",
        f"| μ | {header} |", "|---|" + "---|" * len(features),
        "| mean predictor | " + " | ".join(f"MSE {f.actions.var(0).mean():.4f}" for f in features) + " |",
    ]
    for mu in (float(m) for m in args.mu.split(",")):
        rows = learn_in_order(features, mu, args.normalisation, args.epochs, args.lr)
        lines.append(f"| {mu:g} | " + " | ".join(f"{100 * trained:.0f} %; {100 * a:.0f} → {100 * b:.0f} %; "
                                                f"MSE {mse:.4f}"
                                                for trained, a, b, mse in rows) + " |")
        print(lines[-1], flush=True)
    write_results("mu_fit.md", lines)


if __name__ == "__main__":
    main()
