"""How well policy variants fit one task's demos: the normalisation Θ, the pool, the Linear twin.

Trains each variant for --epochs on the cached features of one task (laptop profile,
batch 64, AdamW at --lr) and reports the per-dimension MSE of the greedy action chunks on
512 training windows, against the actions' own variance (what predicting the mean gives).
This separates "cannot learn" from "learns but fails in closed loop". Closed-loop success
is measured with `t2s train` + `t2s eval`. Writes benchmarks/results/policy_fit.md.

Run:  .venv/bin/python benchmarks/policy_fit.py --data data/demos_action_noise0.1/libero_goal --task 8 [--epochs 3]
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np
import torch

from t2s.data.dataset import WindowDataset
from t2s.data.features import load_features
from t2s.lifelong.config import TrainConfig
from t2s.lifelong.trainer import train_task
from t2s.models import LinearPolicy, PolicyConfig, T2SPolicy

RESULTS = Path(__file__).resolve().parent / "results"
#: name -> (architecture, policy overrides, tasks the T2S pools plan for). A pool planned
#: for 10 tasks gives the first task the j tokens most similar to its instruction out of
#: 10·j, as in a lifelong run; planned for 1 task, all of them (as `t2s train`).
VARIANTS = {
    "T2S, softmax (the paper's Θ: j·softmax of the scores over their init std)":
        ("t2s", {"normalisation": "softmax"}, 1),
    "T2S, L2-norm + GeLU (Tokenformer's other Θ)": ("t2s", {"normalisation": "l2_gelu"}, 1),
    "T2S, softmax, first task of a pool planned for 10": ("t2s", {"normalisation": "softmax"}, 10),
    "T2S, L2-norm + GeLU, first task of a pool planned for 10": ("t2s", {"normalisation": "l2_gelu"}, 10),
    "Linear twin": ("linear", {}, 1),
}


def fit(features, kind: str, overrides: dict, num_tasks: int, epochs: int,
        lr: float) -> tuple[np.ndarray, float, float]:
    config = PolicyConfig.profile("laptop", **overrides)
    torch.manual_seed(0)
    policy = T2SPolicy(config, num_tasks) if kind == "t2s" else LinearPolicy(config)
    policy.fit_proprio_normalisation(features.proprio)
    if kind == "t2s":
        policy.add_task(0, features.language)
    data = WindowDataset({0: features}, config.history, config.chunk)
    start = time.perf_counter()
    stats = train_task(policy, 0, data, fit_config(epochs, lr), np.random.default_rng(0))
    return greedy_mse(policy, data, 0), stats[-1].loss, time.perf_counter() - start


def fit_config(epochs: int, lr: float) -> TrainConfig:
    """Plain behaviour cloning: batch 64, cosine to lr/10, no input noise."""
    return TrainConfig(epochs=epochs, lr=lr, lr_min=lr / 10, batch_size=64)


def greedy_mse(policy, data: WindowDataset, task: int) -> np.ndarray:
    """Per action dimension, the greedy chunk's squared error on 512 fixed training windows."""
    batch = data.gather(np.random.default_rng(1).choice(len(data), min(512, len(data)), replace=False))
    policy.eval()
    with torch.no_grad():
        pred = policy.head.predict(policy(batch, task), greedy=True)
    return ((pred - batch["actions"]) ** 2)[batch["mask"]].mean(0).numpy()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--data", type=Path, required=True)
    parser.add_argument("--task", type=int, default=None, help="Task id in the directory (default: the first).")
    parser.add_argument("--epochs", type=int, default=3)
    parser.add_argument("--lr", type=float, default=1e-3)
    args = parser.parse_args()
    torch.set_num_threads(1)
    tasks = load_features(args.data)
    features = next(f for f in tasks if args.task is None or f.task_id == args.task)
    variance = features.actions.var(0)
    load = " ".join(f"{x:.1f}" for x in os.getloadavg())
    lines = [
        "# Policy fit: greedy action MSE on training windows", "",
        f"Data: {features.suite} task {features.task_id} ({len(features.lengths)} demos); laptop profile (MSE head), "
        f"{args.epochs} epochs, lr {args.lr}, batch 64; load average {load}.",
        f"Command: `.venv/bin/python benchmarks/policy_fit.py --data {args.data} --task {features.task_id} "
        f"--epochs {args.epochs} --lr {args.lr}`", "",
        "| variant | MSE x, y, z | MSE gripper | mean MSE (7 dims) | final loss | train s |",
        "|---|---|---|---|---|---|",
        f"| predicting the mean (action variance) | {', '.join(f'{v:.3f}' for v in variance[:3])} | "
        f"{variance[6]:.3f} | {variance.mean():.4f} | | |",
    ]
    for name, (kind, overrides, num_tasks) in VARIANTS.items():
        err, loss, seconds = fit(features, kind, overrides, num_tasks, args.epochs, args.lr)
        lines.append(f"| {name} | {', '.join(f'{v:.3f}' for v in err[:3])} | {err[6]:.3f} | {err.mean():.4f} | "
                     f"{loss:.3f} | {seconds:.0f} |")
        print(lines[-1], flush=True)
    write_results("policy_fit.md", lines)


def write_results(name: str, lines: list[str]) -> None:
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / name).write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
