"""The paper's ablations, read off a report's T2S runs: μ, the token guidance (language, task
ids, naive per-task tokens) and the task order.

An ablation compares runs that differ in one setting only: for each axis, the T2S runs of a
suite whose other settings are the suite's most common ones (its default recipe), grouped by
the axis' value. An ablation is shown where a suite has at least two values of it; each
value's FWT / NBT / AUC is the mean ± standard error over its runs (seeds), under the
paper's reading of the diagonal (``epoch1``) and the task's final weights (``final``).
"""

from __future__ import annotations

from collections import Counter, defaultdict
from collections.abc import Callable
from pathlib import Path

from t2s.lifelong.results import RunResults
from t2s.report.plots import ablation_bars, mu_curve, tokens_and_success
from t2s.report.summary import mean_se, metrics_by_diag

READINGS = ("epoch1", "final")
METRICS = ("fwt", "nbt", "auc")


#: axis -> the setting of a run it reads
AXES: dict[str, Callable[[RunResults], object]] = {
    "mu": lambda run: run.config.get("policy", {}).get("mu"),
    "guidance": lambda run: run.config.get("policy", {}).get("guidance", "language"),
    "order": lambda run: ",".join(map(str, run.task_ids)),  # the suite's task ids in the order learnt
}


def ablation_groups(runs: list[RunResults]) -> dict[tuple[str, str], dict[object, list[RunResults]]]:
    """(suite, axis) -> value -> the suite's T2S runs with that value and the suite's usual
    values of every other axis; only axes with at least two values."""
    by_suite: dict[str, list[RunResults]] = defaultdict(list)
    for run in runs:
        if run.algo == "t2s" and not run.joint:
            by_suite[run.suite].append(run)
    out: dict[tuple[str, str], dict[object, list[RunResults]]] = {}
    for suite, suite_runs in sorted(by_suite.items()):
        usual = {axis: Counter(read(r) for r in suite_runs).most_common(1)[0][0] for axis, read in AXES.items()}
        for axis, read in AXES.items():
            groups: dict[object, list[RunResults]] = defaultdict(list)
            for run in suite_runs:
                if all(other(run) == usual[name] for name, other in AXES.items() if name != axis):
                    groups[read(run)].append(run)
            if len(groups) > 1:
                out[(suite, axis)] = dict(sorted(groups.items(), key=lambda kv: str(kv[0])))
    return out


def _stats(metrics: list[dict], reading: str, metric: str) -> tuple[float, float]:
    """Mean and standard error (%) of a metric over runs' ``metrics_by_diag`` (nan where none gives it)."""
    return mean_se([100 * m[reading][metric] for m in metrics if m[reading] and m[reading][metric] is not None])


def ablations_md(runs: list[RunResults], out: Path, prefix: str = "ablation") -> list[str]:
    """The report's ablation section: a table and a figure per (suite, axis); [] if there is none."""
    groups = ablation_groups(runs)
    if not groups:
        return []
    parts = ["## Ablations (T2S)", "", __doc__.split("\n\n")[1].replace("\n", " "), ""]
    for (suite, axis), by_value in groups.items():
        metrics = {v: [metrics_by_diag(r) for r in rs] for v, rs in by_value.items()}
        stats = {v: {(reading, m): _stats(metrics[v], reading, m) for reading in READINGS for m in METRICS}
                 for v in by_value}
        header = "| " + axis + " | runs | " + " | ".join(f"{m.upper()} ({r})" for r in READINGS for m in METRICS)
        lines = [header + " |", "|---|---|" + "---|" * (len(READINGS) * len(METRICS))]
        for value, rs in by_value.items():
            cells = [f"{mean:.1f} ± {se:.1f}" for mean, se in stats[value].values()]
            lines.append(f"| {value} | {len(rs)} | " + " | ".join(cells) + " |")
        path = out / f"{prefix}_{suite}_{axis}.png"
        if axis == "mu":
            mu_curve(stats, READINGS, METRICS, f"T2S on {suite}: μ", path)
        else:
            ablation_bars(stats, READINGS, METRICS, f"T2S on {suite}: {axis}", path)
        figures = [path]
        if axis == "guidance" and {"language", "naive"} <= set(by_value):
            figures.append(tokens_and_success({g: by_value[g] for g in ("language", "naive")},
                                              f"T2S on {suite}: shared vs naive per-task tokens",
                                              out / f"{prefix}_{suite}_tokens.png"))
        parts += [f"### {suite}: {axis}", "", *lines, "", *[f"![{f.stem}]({f.name})" for f in figures], ""]
    return parts
