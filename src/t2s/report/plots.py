"""Matplotlib figures of one run (Agg backend: files only, no display needed)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.ticker import MaxNLocator  # noqa: E402

from t2s.files import atomic_path  # noqa: E402
from t2s.lifelong.results import RunResults  # noqa: E402


def _save(fig, path: Path) -> Path:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=120, bbox_inches="tight")
    plt.close(fig)
    return path


def success_matrix(run: RunResults, path: Path) -> Path:
    """Heatmap of r[i][j] (%), the entries written in the cells."""
    rows = run.filled_rows()
    matrix = run.matrix()
    m = np.array([[np.nan if v is None else 100 * v for v in matrix[i]] for _, i in rows], dtype=float)
    size = max(3.0, 0.55 * len(matrix) + 1.5)
    fig, ax = plt.subplots(figsize=(size + 1, max(2.0, 0.55 * len(rows) + 1.5)))
    image = ax.imshow(m, vmin=0, vmax=100, cmap="viridis")
    for (i, j), v in np.ndenumerate(m):
        if not np.isnan(v):
            ax.text(j, i, f"{v:.0f}", ha="center", va="center", color="white" if v < 60 else "black", fontsize=8)
    ax.set_xticks(range(len(matrix)), [str(t + 1) for t in range(len(matrix))])
    ax.set_yticks(range(len(rows)), [label for label, _ in rows])
    ax.set_xlabel("task evaluated")
    ax.set_ylabel("after learning task")
    ax.set_title(f"{run.algo} on {run.suite}: success %")
    fig.colorbar(image, ax=ax, fraction=0.046, pad=0.04)
    return _save(fig, path)


def stage_losses(run: RunResults) -> dict[str, list[float]]:
    """Each finished stage's training loss per epoch, by its label ("3"; "1–6" for a joint stage):
    the whole step loss its algorithm minimised (ER's and M2Distill's include their replay and
    distillation terms; PackNet's epochs go on through its retraining)."""
    labels = [label for label, _ in run.filled_rows()]  # the finished stages, in the order ``train`` holds them
    return {label: [epoch["loss"] for epoch in stage] for label, stage in zip(labels, run.train) if stage}


def stage_ends(run: RunResults) -> dict[int, tuple[int, float]]:
    """Task k → (epochs its stage trained, its success in the matrix's diagonal in %): the weights
    a one-task stage ended with, which differ from its last in-training evaluation's where the
    stage trained on after it (PackNet's retraining after pruning)."""
    matrix, losses = run.matrix(), stage_losses(run)
    return {k: (len(losses[str(k + 1)]), 100 * run.rate(k, k)) for k in range(run.finished_tasks)
            if str(k + 1) in losses and matrix[k][k] is not None}


def learning_curves(run: RunResults, path: Path) -> Path | None:
    """Left: the current task's success at each in-training evaluation, one line per task, and a
    star at the end of its stage (the diagonal of the success matrix).
    Right: each stage's training loss per epoch (log scale), where a task that fits worse in a
    lifelong run than alone shows. None when the run has neither (nothing trained yet)."""
    curves = {k: curve for k in range(run.finished_tasks) if (curve := run.curve(k))}
    losses = stage_losses(run)
    ends = stage_ends(run)
    if not curves and not losses:
        return None
    fig, axes = plt.subplots(1, 2 if curves else 1, figsize=(11 if curves else 5.5, 3.5), squeeze=False)
    if curves:
        ax = axes[0][0]
        for k, curve in curves.items():
            line, = ax.plot([e.epoch for e in curve], [100 * e.rate for e in curve], marker="o", label=f"task {k + 1}")
            if k in ends:  # dotted from the last in-training evaluation to the stage's end
                (epoch, rate), last = ends[k], curve[-1]
                ax.plot([last.epoch, epoch], [100 * last.rate, rate], linestyle=":", color=line.get_color())
                ax.plot(epoch, rate, marker="*", markersize=10, color=line.get_color())
        ax.set_xlabel("epoch")
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.set_ylabel("current-task success %")
        ax.set_ylim(-3, 103)
        ax.set_title("learning the current task (★ the stage's end)")
        ax.legend(fontsize=7, ncol=2, loc="best")
    ax = axes[0][-1]
    for label, loss in losses.items():
        ax.plot(range(1, len(loss) + 1), loss, label=f"task {label}" if "–" not in label else f"tasks {label}")
    ax.set_yscale("log")
    ax.set_xlabel("epoch")
    ax.set_ylabel("training loss")
    ax.set_title("training loss")
    ax.legend(fontsize=7, ncol=2, loc="upper right")
    fig.suptitle(f"{run.algo} on {run.suite}", y=1.02)
    return _save(fig, path)


def token_usage(run: RunResults, path: Path) -> Path | None:
    """T2S: shared and specific tokens per task, summed over layers, and the trainable fraction."""
    tokens = run.extra.get("tokens")
    if not tokens:
        return None
    tasks = sorted(tokens, key=int)
    layers = sorted(tokens[tasks[0]])
    shared = np.array([[tokens[t][layer]["shared"] for layer in layers] for t in tasks])
    specific = np.array([[tokens[t][layer]["specific"] for layer in layers] for t in tasks])
    x = np.arange(len(tasks))
    fig, (left, mid, right) = plt.subplots(1, 3, figsize=(15, 4.5), layout="constrained",
                                           gridspec_kw={"width_ratios": [1, 2, 1]})
    left.bar(x, specific.sum(1), label="specific (trained)")
    left.bar(x, shared.sum(1), bottom=specific.sum(1), label="shared (frozen)")
    left.set_xticks(x, [str(int(t) + 1) for t in tasks])
    left.set_xlabel("task")
    left.set_ylabel("tokens, all layers")
    left.legend(fontsize=7)
    share = shared / np.maximum(shared + specific, 1)
    image = mid.imshow(share, aspect="auto", vmin=0, vmax=1, cmap="magma")
    mid.set_yticks(x, [str(int(t) + 1) for t in tasks])
    mid.set_xticks(range(len(layers)), [n.removeprefix("transformer.") for n in layers], rotation=90, fontsize=6)
    mid.set_ylabel("task")
    mid.set_title("shared fraction of each layer's active tokens", fontsize=9)
    fig.colorbar(image, ax=mid, location="left", fraction=0.03, pad=0.08)
    fraction = specific.sum(1) / np.maximum((shared + specific).sum(1), 1)
    right.plot(x, 100 * fraction, marker="o")
    right.set_xticks(x, [str(int(t) + 1) for t in tasks])
    right.set_ylim(0, 105)
    right.set_xlabel("task")
    right.set_ylabel("trainable % of active tokens")
    right.set_title("trained / active, all layers", fontsize=9)
    fig.suptitle(f"T2S token usage on {run.suite}")
    return _save(fig, path)


Stats = dict[Any, dict[tuple[str, str], tuple[float, float]]]  # option value -> (reading, metric) -> mean, SE


def mu_curve(stats: Stats, readings: tuple[str, ...], metrics: tuple[str, ...], title: str, path: Path) -> Path:
    """FWT / NBT / AUC against μ, one panel per diagonal reading, ± standard error."""
    mus = sorted(stats, key=float)
    fig, axes = plt.subplots(1, len(readings), figsize=(5 * len(readings), 3.5), sharey=True, layout="constrained")
    for ax, reading in zip(np.atleast_1d(axes), readings):
        for metric in metrics:
            means, ses = zip(*(stats[mu][(reading, metric)] for mu in mus))
            ax.errorbar([float(mu) for mu in mus], means, yerr=ses, marker="o", capsize=3, label=metric.upper())
        ax.set_xlabel("μ")
        ax.set_title(f"diagonal `{reading}`", fontsize=9)
        ax.legend(fontsize=7)
    np.atleast_1d(axes)[0].set_ylabel("%")
    fig.suptitle(title)
    return _save(fig, path)


def ablation_bars(stats: Stats, readings: tuple[str, ...], metrics: tuple[str, ...], title: str,
                  path: Path) -> Path:
    """Grouped bars: each metric per value of a categorical setting, one panel per reading."""
    values = list(stats)
    width = 0.8 / len(values)
    x = np.arange(len(metrics))
    fig, axes = plt.subplots(1, len(readings), figsize=(5 * len(readings), 3.5), sharey=True, layout="constrained")
    for ax, reading in zip(np.atleast_1d(axes), readings):
        for i, value in enumerate(values):
            means, ses = zip(*(stats[value][(reading, m)] for m in metrics))
            ax.bar(x + (i - (len(values) - 1) / 2) * width, means, width, yerr=ses, capsize=3, label=str(value))
        ax.set_xticks(x, [m.upper() for m in metrics])
        ax.axhline(0, color="black", linewidth=0.5)
        ax.set_title(f"diagonal `{reading}`", fontsize=9)
        ax.legend(fontsize=7)
    np.atleast_1d(axes)[0].set_ylabel("%")
    fig.suptitle(title)
    return _save(fig, path)


def tokens_and_success(groups: dict[str, list[RunResults]], title: str, path: Path) -> Path:
    """Per task: the trained share of its active tokens and its final success, per variant (mean over runs)."""
    from t2s.report.summary import trainable_tokens

    def shares_of(run: RunResults) -> list[float]:
        tokens = trainable_tokens(run)
        assert tokens is not None, "every variant here is T2S, with token pools"
        return [100 * t["trainable_of_active"] for t in tokens["per_task"]]

    fig, (left, right) = plt.subplots(1, 2, figsize=(11, 3.5), layout="constrained")
    width = 0.8 / len(groups)
    for i, (name, runs) in enumerate(groups.items()):
        shares = np.mean([shares_of(r) for r in runs], 0)
        success = np.mean([[100 * r.rate(m, m) for m in range(r.finished_tasks)] for r in runs], 0)
        tasks = np.arange(1, len(shares) + 1)
        left.plot(tasks, shares, marker="o", label=name)
        right.bar(tasks + (i - (len(groups) - 1) / 2) * width, success, width, label=name)
    left.set_xlabel("task")
    left.set_ylabel("trained % of active tokens")
    left.set_ylim(0, 105)
    right.set_xlabel("task")
    right.set_ylabel("success % (final diagonal)")
    right.set_ylim(0, 105)
    for ax in (left, right):
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.legend(fontsize=7)
    fig.suptitle(title)
    return _save(fig, path)
