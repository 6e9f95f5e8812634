"""Single-task success, task by task, beside what the same method reached on that task lifelong.

A one-task run (``t2s run --tasks K``, a cell of ``t2s sweep --each-task``) has no transfer
or forgetting to measure: its one number is the task's success with the trained policy.
Table I would average such runs of different tasks as if they were seeds, so they get their
own table: per suite and task, each method's mean ± standard error over its one-task runs
(seeds), and, where the report also holds lifelong runs of that method, the task's lifelong
diagonal (``final`` reading) and its gap to the single-task number — how much of what the
method learns alone it keeps learning in the middle of a task sequence.

A second table gives the steps the successes took against the episode cap: a task whose
successes need most of the cap (a long, multi-stage one) loses an episode to each hesitation,
which success alone does not show.

The gap compares like with like: a lifelong run usually rolls out fewer episodes (init
states 0–9 against 0–19), so the single-task side of it counts only the one-task runs'
episodes from the lifelong runs' init states.
"""

from __future__ import annotations

import statistics
from collections import defaultdict

from t2s.lifelong.results import RunResults, eval_states
from t2s.report.summary import mean_se

INTRO = ("Success in % of one-task runs with the trained policy (mean ± standard error over seeds, n runs); "
         "*lifelong*: the same method's diagonal r[m][m] for that task in the report's lifelong runs (`final` "
         "reading, mean over them); *single on those states*: the one-task runs' episodes from the lifelong "
         "runs' init states only; Δ = lifelong − single on those states. The last row averages the tasks "
         "that every column has, so its columns compare on the same tasks.")


STEPS_INTRO = ("Steps to success: the median (and the most) steps of the successful episodes of each method's "
               "one-task runs, all seeds together, of the episode cap `eval.max_steps`. A task whose successes use "
               "most of the cap is one where a hesitation costs the episode; its demos' length sets the pace the "
               "policy imitates.")


def is_single_task(run: RunResults) -> bool:
    return len(run.task_ids) == 1


def _states(run: RunResults) -> range:
    return eval_states(run.config["eval"])


def _final_episodes(run: RunResults) -> list[dict]:
    """The episodes of a one-task run's evaluation with its trained policy."""
    return next(e for e in run.evaluations if e.epoch is None).episode_results


def _rate_on(run: RunResults, states: range) -> float | None:
    """A one-task run's final success (%) over its episodes from ``states`` (None: none)."""
    first = _states(run).start
    hits = [ep["success"] for ep in _final_episodes(run) if first + ep["episode"] in states]
    return 100 * sum(hits) / len(hits) if hits else None


def _steps_to_success(runs: list[RunResults]) -> str:
    """'median (max N) of cap' over the successful final episodes of ``runs`` ('' without runs)."""
    if not runs:
        return ""
    cap = "/".join(str(c) for c in sorted({r.config["eval"]["max_steps"] for r in runs}))
    steps = [ep["steps"] for r in runs for ep in _final_episodes(r) if ep["success"]]
    return f"{statistics.median(steps):.0f} (max {max(steps)}) of {cap}" if steps else f"no success, of {cap}"


def _cell(values: list[float]) -> str:
    if not values:
        return ""
    mean, se = mean_se(values)
    return f"{mean:.0f}" if len(values) == 1 else f"{mean:.0f} ± {se:.0f} (n={len(values)})"


def _lifelong(runs: list[RunResults]) -> tuple[dict[tuple[str, int, str], list[float]], dict[tuple[str, str], range]]:
    """(suite, task id, method) -> the task's final-reading diagonal (%) in each lifelong run;
    (suite, method) -> the init states all those runs rolled out (their intersection)."""
    diagonals: dict[tuple[str, int, str], list[float]] = defaultdict(list)
    states: dict[tuple[str, str], range] = {}
    for run in runs:
        if is_single_task(run) or run.joint:
            continue
        matrix = run.matrix()
        for m, task in enumerate(run.task_ids):
            if m < len(matrix) and (rate := matrix[m][m]) is not None:
                diagonals[(run.suite, task, run.label)].append(100 * rate)
        mine, seen = _states(run), states.get((run.suite, run.label))
        states[(run.suite, run.label)] = mine if seen is None else range(max(mine.start, seen.start),
                                                                          min(mine.stop, seen.stop))
    return diagonals, states


def _columns(method: str, states: range) -> tuple[str, str, str]:
    """A compared method's three columns: lifelong, single on the lifelong states, Δ."""
    return f"{method} lifelong", f"{method} single on states {states.start}–{states.stop - 1}", f"{method} Δ"


def _mean_row(rows: dict[int, dict[str, list[float]]], header: list[str]) -> str:
    """The mean over the tasks every column has, so that columns compare on the same tasks
    while a sweep is still filling them in."""
    complete = [t for t, row in rows.items() if all(row.get(c) for c in header)]
    if not complete:
        return "| mean over tasks | (no task has every column yet) |"
    means = [sum(mean_se(rows[t][c])[0] for t in complete) / len(complete) for c in header]
    label = "mean over tasks" if len(complete) == len(rows) else f"mean over tasks {', '.join(map(str, complete))}"
    return f"| {label} | " + " | ".join(f"{m:.1f}" for m in means) + " |"


def single_task_md(runs: list[RunResults]) -> list[str]:
    """The report's single-task section (empty without one-task runs)."""
    single: dict[tuple[str, int, str], list[RunResults]] = defaultdict(list)
    for run in runs:
        if is_single_task(run):
            single[(run.suite, run.task_ids[0], run.label)].append(run)
    if not single:
        return []
    diagonals, lifelong_states = _lifelong(runs)
    parts = ["## Single-task success", "", INTRO, ""]
    for suite in sorted({s for s, _, _ in single}):
        methods = sorted({m for s, _, m in single if s == suite})
        tasks = sorted({t for s, t, _ in single if s == suite})
        alone_states = {_states(r) for (s, _, _), rs in single.items() if s == suite for r in rs}
        compared = [m for m in methods if (suite, m) in lifelong_states]
        header = [f"{m} single" for m in methods]
        for m in compared:
            header += _columns(m, lifelong_states[(suite, m)])
        lines = [f"| {suite} task | " + " | ".join(header) + " |", "|---|" + "---|" * len(header)]
        rows: dict[int, dict[str, list[float]]] = {}
        for task in tasks:
            row: dict[str, list[float]] = {}
            for m in methods:
                row[f"{m} single"] = [100 * r.rate(0, 0) for r in single.get((suite, task, m), [])]
            for m in compared:
                states = lifelong_states[(suite, m)]
                kept = diagonals.get((suite, task, m), [])
                alone = [v for r in single.get((suite, task, m), []) if (v := _rate_on(r, states)) is not None]
                if kept and alone:
                    lifelong, on_states, gap = _columns(m, states)
                    row[lifelong], row[on_states], row[gap] = kept, alone, [mean_se(kept)[0] - mean_se(alone)[0]]
            rows[task] = row
            cells = [(f"{row[c][0]:+.0f}" if c.endswith(" Δ") else _cell(row[c])) if row.get(c) else ""
                     for c in header]
            lines.append(f"| {task} | " + " | ".join(cells) + " |")
        lines.append(_mean_row(rows, header))
        ranges = ", ".join(f"{r.start}–{r.stop - 1}" for r in sorted(alone_states, key=lambda r: r.start))
        steps = [f"| {suite} task | " + " | ".join(methods) + " |", "|---|" + "---|" * len(methods)]
        steps += [f"| {task} | " + " | ".join(_steps_to_success(single.get((suite, task, m), [])) for m in methods)
                  + " |" for task in tasks]
        parts += [f"One-task runs of {suite} roll out init states {ranges}.", "", *lines, "", STEPS_INTRO, "",
                  *steps, ""]
    return parts
