"""Single-task success, task by task, beside what the same method reached on that task lifelong.

A one-task run (``t2s run --tasks K``, a cell of ``t2s sweep --each-task``) has no transfer
or forgetting to measure: its one number is the task's success with the trained policy.
Table I would average such runs of different tasks as if they were seeds, so they get their
own table: per suite and task, each method's mean ± standard error over its one-task runs
(seeds), and, where the report also holds lifelong runs of that method, the task's lifelong
diagonal (``final`` reading) and its gap to the single-task number — how much of what the
method learns alone it keeps learning in the middle of a task sequence.
"""

from __future__ import annotations

from collections import defaultdict

from t2s.lifelong.results import RunResults
from t2s.report.summary import mean_se

INTRO = ("Success in % of one-task runs (mean ± standard error over seeds, n runs) with the trained policy; "
         "*lifelong*: the same method's diagonal r[m][m] for that task in the report's lifelong runs (`final` "
         "reading, mean over them), and Δ = lifelong − single.")


def is_single_task(run: RunResults) -> bool:
    return len(run.task_ids) == 1


def _cell(values: list[float]) -> str:
    if not values:
        return ""
    mean, se = mean_se(values)
    return f"{mean:.0f}" if len(values) == 1 else f"{mean:.0f} ± {se:.0f} (n={len(values)})"


def _lifelong_diagonals(runs: list[RunResults]) -> dict[tuple[str, int, str], list[float]]:
    """(suite, task id, method label) -> the task's final-reading diagonal in each lifelong run (%)."""
    out: dict[tuple[str, int, str], list[float]] = defaultdict(list)
    for run in runs:
        if is_single_task(run) or run.joint:
            continue
        matrix = run.matrix()
        for m, task in enumerate(run.task_ids):
            if m < len(matrix) and matrix[m][m] is not None:
                out[(run.suite, task, run.label)].append(100 * matrix[m][m])
    return out


def single_task_md(runs: list[RunResults]) -> list[str]:
    """The report's single-task section (empty without one-task runs)."""
    single: dict[tuple[str, int, str], list[float]] = defaultdict(list)
    episodes: set[int] = set()
    for run in runs:
        if is_single_task(run):
            single[(run.suite, run.task_ids[0], run.label)].append(100 * run.matrix()[0][0])
            episodes.add(run.config["eval"]["episodes"])
    if not single:
        return []
    lifelong = _lifelong_diagonals(runs)
    lifelong_episodes = {r.config["eval"]["episodes"] for r in runs if not is_single_task(r) and not r.joint}
    counts = f"Episodes per evaluation: {', '.join(map(str, sorted(episodes)))} (one-task runs)"
    if lifelong_episodes:
        counts += f", {', '.join(map(str, sorted(lifelong_episodes)))} (lifelong runs)"
    parts = ["## Single-task success", "", f"{INTRO} {counts}.", ""]
    for suite in sorted({s for s, _, _ in single}):
        methods = sorted({m for s, _, m in single if s == suite})
        tasks = sorted({t for s, t, _ in single if s == suite})
        with_lifelong = [m for m in methods if any((suite, t, m) in lifelong for t in tasks)]
        header = [f"{m} single" for m in methods] + [f"{m} {col}" for m in with_lifelong for col in ("lifelong", "Δ")]
        lines = [f"| {suite} task | " + " | ".join(header) + " |", "|---|" + "---|" * len(header)]
        means: dict[str, list[float]] = defaultdict(list)  # column -> per-task means, for the mean row
        for task in tasks:
            cells = []
            for m in methods:
                values = single.get((suite, task, m), [])
                cells.append(_cell(values))
                if values:
                    means[f"{m} single"].append(mean_se(values)[0])
            for m in with_lifelong:
                alone, kept = single.get((suite, task, m), []), lifelong.get((suite, task, m), [])
                cells.append(_cell(kept))
                if kept and alone:
                    gap = mean_se(kept)[0] - mean_se(alone)[0]
                    cells.append(f"{gap:+.0f}")
                    means[f"{m} lifelong"].append(mean_se(kept)[0])
                    means[f"{m} Δ"].append(gap)
                else:
                    cells.append("")
            lines.append(f"| {task} | " + " | ".join(cells) + " |")
        mean_row = [f"{sum(v) / len(v):.1f}" if (v := means.get(col)) else "" for col in header]
        lines.append("| mean over tasks | " + " | ".join(mean_row) + " |")
        parts += [*lines, ""]
    return parts
