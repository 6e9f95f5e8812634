"""What ``report.json`` says of each run: identity, matrix and every reading of its metrics.

One record per run, plain JSON, so a sweep, a notebook or another paper's table can read
the numbers without this package: suite, algorithm, seed, profile, commit, the resolved
config, the success matrix (fractions), episodes per evaluation, FWT / NBT / AUC under each
diagonal reading with its episode-noise interval, and for T2S the trainable share of its tokens.
"""

from __future__ import annotations

import math
from collections import Counter, defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from t2s import T2SError
from t2s.lifelong.bootstrap import interval
from t2s.lifelong.metrics import DIAGS
from t2s.lifelong.results import RunResults

#: What each diagonal reading of r[m][m] means (``t2s metrics --diag``).
DIAG_MEANINGS = {
    "final": "the evaluation after the task was finished, with the weights it ended with (eval.select)",
    "epoch1": "the evaluation after the task's first epoch: the T2S paper's FWT",
    "libero": ("the mean of the task's in-training evaluations, every one after the best replaced by the best "
               "(LIBERO keeps the best checkpoint): LIBERO's FWT"),
}
#: The T2S paper's claim, for the report to set beside ours.
PAPER_TRAINABLE_TOKENS = 0.08


def row_labels(runs: list[RunResults]) -> list[str]:
    """Each run's row in the tables: its label and, where runs of that label on its suite learnt
    the tasks in more than one order, its order unless it is the usual one (the most common,
    ascending on a tie), so an order ablation is not averaged in as another seed."""
    orders: dict[tuple[str, str], Counter] = defaultdict(Counter)
    for run in runs:
        orders[(run.suite, run.label)][tuple(run.task_ids)] += 1
    labels = []
    for run in runs:
        counts = orders[(run.suite, run.label)]
        usual = max(counts, key=lambda order: (counts[order], list(order) == sorted(order)))
        shuffled = tuple(run.task_ids) != usual
        labels.append(f"{run.label} · order {','.join(map(str, run.task_ids))}" if shuffled else run.label)
    return labels


def mean_se(values: list[float]) -> tuple[float, float]:
    """Mean and standard error of the mean (0 for a single value); nan, nan for none."""
    if not values:
        return math.nan, math.nan
    mean = sum(values) / len(values)
    if len(values) == 1:
        return mean, 0.0
    var = sum((v - mean) ** 2 for v in values) / (len(values) - 1)
    return mean, math.sqrt(var / len(values))


def metrics_by_diag(run: RunResults) -> dict[str, dict[str, float | None] | None]:
    """{diag: {fwt, nbt, auc}} as fractions; None where a run cannot give that reading."""
    return {diag: _metrics(run, diag) for diag in DIAGS}


def _metrics(run: RunResults, diag: str) -> dict[str, float | None] | None:
    try:
        m = run.metrics(diag)
    except T2SError:
        return None
    return {"fwt": m.fwt, "nbt": m.nbt, "auc": m.auc}


def row_values(run: RunResults, diag: str) -> tuple[float | None, float | None, float | None]:
    """A run's FWT, NBT and AUC in Table I under ``diag``: a joint run's mean final success in
    the FWT column; None where the run cannot give that reading."""
    if run.joint:
        return run.final_success(), None, None
    m = _metrics(run, diag)
    return (None, None, None) if m is None else (m["fwt"], m["nbt"], m["auc"])


def row_intervals(draws: list[RunResults], diag: str) -> list[tuple[float, float] | None]:
    """The 95 % episode-noise interval of each of ``row_values`` over a run's resamples
    (``t2s.lifelong.bootstrap.resample``); None where the run has no such value."""
    values = np.array([[np.nan if v is None else v for v in row_values(d, diag)] for d in draws], dtype=float)
    return [None if np.isnan(column).all() else interval(column) for column in values.T]


def interval_record(bounds: list[tuple[float, float] | None]) -> dict[str, list[float] | None]:
    """``row_intervals`` as JSON: {fwt, nbt, auc: [low, high] or None}."""
    return {key: None if b is None else list(b) for key, b in zip(("fwt", "nbt", "auc"), bounds)}


def trainable_tokens(run: RunResults) -> dict[str, Any] | None:
    """Per task, trained (specific) tokens over all layers as a share of the task's active
    tokens and of the pools; and their means over tasks. None for runs without token pools.

    From the per-layer accounting T2S stores: a task's active tokens j = shared + specific,
    and a layer's pool n = specific / pool_fraction of any task that trains some.
    """
    tokens = run.extra.get("tokens")
    if not tokens:
        return None
    pools: dict[str, float] = {}
    for layers in tokens.values():
        for name, row in layers.items():
            if row["specific"] and name not in pools:
                pools[name] = row["specific"] / row["pool_fraction"]
    per_task = []
    for task in sorted(tokens, key=int):
        layers = tokens[task]
        specific = sum(row["specific"] for row in layers.values())
        active = sum(row["specific"] + row["shared"] for row in layers.values())
        pool = sum(pools[name] for name in layers)
        per_task.append({"task": int(task), "trainable_of_active": specific / active,
                         "trainable_of_pool": specific / pool})
    mean = {key: sum(t[key] for t in per_task) / len(per_task) for key in ("trainable_of_active", "trainable_of_pool")}
    return {"per_task": per_task, "mean": mean, "paper_mean": PAPER_TRAINABLE_TOKENS}


def run_record(run_dir: Path, run: RunResults,
               intervals: dict[str, list[tuple[float, float] | None]] | None = None) -> dict[str, Any]:
    """The report.json entry of one finished run; with ``intervals`` (per diag, ``row_intervals``),
    the episode-noise interval of every metric."""
    config = run.config
    record = {
        "run": str(run_dir), "suite": run.suite, "algorithm": run.algo, "algo_options": run.algo_options,
        "seed": run.seed,
        "profile": config.get("profile"), "commit": run.provenance.get("git_commit"), "config": config,
        "data_spec": run.data_spec, "task_ids": run.task_ids, "success_matrix": run.matrix(),
        "episodes_per_evaluation": config.get("eval", {}).get("episodes"),
        "metrics": None if run.joint else metrics_by_diag(run),
        "mean_final_success": run.final_success(),
        "time": run.time_ledger(),
    }
    if intervals:
        record["episode_intervals"] = {diag: interval_record(bounds) for diag, bounds in intervals.items()}
    tokens = trainable_tokens(run)
    if tokens is not None:
        record["trainable_tokens"] = tokens
    if "lotus_discovery" in run.extra:
        record["lotus_discovery"] = run.extra["lotus_discovery"]
    return record
