"""How well policy variants fit one task's demos: the normalisation Θ, the pool, the Linear twin.

Trains each variant for --epochs on the cached features of one task (laptop profile,
batch 64, AdamW at --lr) and reports the per-dimension MSE of the greedy action chunks on
512 training windows, against the actions' own variance (what predicting the mean gives).
This separates "cannot learn" from "learns but fails in closed loop". Closed-loop success
is measured with `t2s train` + `t2s eval`. Writes benchmarks/results/policy_fit.md (or --out).

Each variant is fitted once per --seeds value (the initial weights and the batch order);
the table gives the mean over seeds ± its standard error, so a difference between two
variants can be read against the spread of one.

Run:  .venv/bin/python benchmarks/policy_fit.py --data data/demos_action_noise0.1/libero_goal --tasks 8 [--epochs 3]
      [--seeds 0,1,2] [--variants l2_gelu,l2_gelu_pool10,twin] [--out policy_fit.md]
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
#: key -> (table name, architecture, policy overrides, tasks the T2S pools plan for). A pool
#: planned for 10 tasks gives the first task the j tokens most similar to its instruction
#: out of 10·j, as in a lifelong run; planned for 1 task, all of them (as `t2s train`).
VARIANTS = {
    "softmax": ("T2S, softmax (the paper's Θ: j·softmax of the scores over √d_in)", "t2s",
                {"normalisation": "softmax"}, 1),
    "l2_gelu": ("T2S, L2-norm + GeLU (Tokenformer's other Θ; keys std 0.1, the default)", "t2s",
                {"normalisation": "l2_gelu"}, 1),
    "l2_gelu_key0.02": ("T2S, L2-norm + GeLU, Tokenformer's keys std 0.02", "t2s",
                        {"normalisation": "l2_gelu", "key_std": 0.02}, 1),
    "softmax_pool10": ("T2S, softmax, first task of a pool planned for 10", "t2s", {"normalisation": "softmax"}, 10),
    "l2_gelu_pool10": ("T2S, L2-norm + GeLU, first task of a pool planned for 10", "t2s",
                       {"normalisation": "l2_gelu"}, 10),
    "twin": ("Linear twin", "linear", {}, 1),
}


def fit(features, kind: str, overrides: dict, num_tasks: int, epochs: int, lr: float,
        seed: int) -> tuple[np.ndarray, float, float]:
    config = PolicyConfig.profile("laptop", **overrides)
    torch.manual_seed(seed)
    policy = T2SPolicy(config, num_tasks) if kind == "t2s" else LinearPolicy(config)
    policy.fit_proprio_normalisation(features.proprio)
    if kind == "t2s":
        policy.add_task(0, features.language)
    data = WindowDataset({0: features}, config.history, config.chunk)
    start = time.perf_counter()
    stats = train_task(policy, 0, data, fit_config(epochs, lr), np.random.default_rng(seed))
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
    parser.add_argument("--tasks", default=None, help="Comma-separated task ids in the directory (default: the first).")
    parser.add_argument("--epochs", type=int, default=3)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--seeds", default="0", help="Comma-separated seeds; the table gives mean ± SE over them.")
    parser.add_argument("--variants", default=",".join(VARIANTS), help=f"Comma-separated, of {', '.join(VARIANTS)}.")
    parser.add_argument("--out", default="policy_fit.md", help="File name under benchmarks/results/.")
    args = parser.parse_args()
    seeds = [int(s) for s in args.seeds.split(",")]
    variants = args.variants.split(",")
    unknown = [v for v in variants if v not in VARIANTS]
    if unknown:
        parser.error(f"unknown --variants {', '.join(unknown)}; choose from {', '.join(VARIANTS)}")
    torch.set_num_threads(1)
    available = load_features(args.data)
    wanted = None if args.tasks is None else [int(t) for t in args.tasks.split(",")]
    tasks = [f for f in available if f.task_id in (wanted or [available[0].task_id])]
    load = " ".join(f"{x:.1f}" for x in os.getloadavg())
    lines = [
        "# Policy fit: greedy action MSE on training windows", "",
        f"Data: {tasks[0].suite} task{'s' if len(tasks) > 1 else ''} {', '.join(str(f.task_id) for f in tasks)} "
        f"(each its own demos, fitted alone); laptop profile (MSE head), {args.epochs} epochs, lr {args.lr}, "
        f"batch 64, seeds {args.seeds}; load average {load}.",
        f"Command: `.venv/bin/python benchmarks/policy_fit.py --data {args.data} "
        f"--tasks {','.join(str(f.task_id) for f in tasks)} --epochs {args.epochs} --lr {args.lr} "
        f"--seeds {args.seeds} --variants {args.variants} --out {args.out}`", "",
        "Cells: mean over seeds ± standard error (one seed: its value); per task, the variant's mean MSE over "
        "the 7 action dims (x, y, z and gripper alone in the detail table below).", "",
        "| variant | " + " | ".join(f"task {f.task_id} mean MSE" for f in tasks) + " | final loss | train s |",
        "|---|" + "---|" * (len(tasks) + 2),
        "| predicting the mean (action variance) | "
        + " | ".join(f"{f.actions.var(0).mean():.4f}" for f in tasks) + " | | |",
    ]
    detail = ["", "| task | variant | MSE x, y, z | MSE gripper |", "|---|---|---|---|"]
    for key in variants:
        name, kind, overrides, num_tasks = VARIANTS[key]
        cells, losses, seconds = [], [], []
        for features in tasks:
            runs = [fit(features, kind, overrides, num_tasks, args.epochs, args.lr, seed) for seed in seeds]
            errors = np.stack([err for err, _, _ in runs])
            cells.append(mean_se(errors.mean(1)))
            losses += [loss for _, loss, _ in runs]
            seconds += [s for _, _, s in runs]
            mean = errors.mean(0)
            xyz = ", ".join(f"{v:.3f}" for v in mean[:3])
            detail.append(f"| {features.task_id} | {name} | {xyz} | {mean[6]:.3f} |")
        lines.append(f"| {name} | {' | '.join(cells)} | {np.mean(losses):.3f} | {np.median(seconds):.0f} |")
        print(lines[-1], flush=True)
    write_results(args.out, lines + detail)


def mean_se(values: np.ndarray) -> str:
    """Mean ± standard error over seeds; one seed has no spread to show."""
    if len(values) == 1:
        return f"{values[0]:.4f}"
    return f"{values.mean():.4f} ± {values.std(ddof=1) / np.sqrt(len(values)):.4f}"


def write_results(name: str, lines: list[str]) -> None:
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / name).write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
