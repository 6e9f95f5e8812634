"""Noise budget: how much of a success rate is the evaluation's episodes, how much the training seed.

Reads single-task runs (run directories, or report directories standing for the runs they keep)
that train the same task with several seeds, and splits the spread of their success rates in
two: the episodes' binomial noise, and the training seed's (the rates the seeds' policies would
have on infinitely many episodes differ). Then sizes the protocol: the standard error of a
suite's mean success over its tasks for S training seeds and E episodes per evaluation,
sqrt((σ²_seed + σ²_episode / E) / (tasks · S)), tasks taken as independent.

Estimators (unbiased, per algorithm): an episode's Bernoulli variance p(1−p)·n/(n−1), averaged
over every (task, seed); the seeds' variance on a task, the sample variance of its seeds' rates
less their mean episode variance p(1−p)/(n−1), averaged over tasks (clipped at 0 overall).
With two seeds a task it is a rough number, and the table says so.

Run:  .venv/bin/python benchmarks/noise_budget.py reports/libero_goal_single_task [--out FILE]
"""

from __future__ import annotations

import argparse
import statistics
from collections import defaultdict
from pathlib import Path

from t2s.lifelong.results import RunResults
from t2s.report.report import stored_runs
from t2s.report.single_task import is_single_task

RESULTS = Path(__file__).resolve().parent / "results"
SEEDS, EPISODES = (1, 2, 3, 5), (10, 20, 50)


def final_rates(paths: list[Path]) -> dict[tuple[str, str], dict[int, list[tuple[int, int]]]]:
    """(suite, algo) → suite task id → [(successes, episodes) of each seed's last evaluation]."""
    rates: dict[tuple[str, str], dict[int, list[tuple[int, int]]]] = defaultdict(lambda: defaultdict(list))
    for path in paths:
        for run_dir in stored_runs(path) or [path]:
            run = RunResults.load(run_dir)
            if is_single_task(run) and run.finished_tasks:
                last = [e for e in run.evaluations if e.epoch is None][-1]
                rates[(run.suite, run.label)][run.task_ids[0]].append((last.successes, last.episodes))
    return rates


def variances(tasks: dict[int, list[tuple[int, int]]]) -> tuple[float, float, int]:
    """(an episode's variance, the training seeds' variance of a rate, tasks with ≥ 2 seeds)."""
    def episode_var(s: int, n: int) -> float:  # unbiased p(1-p) of one episode
        p = s / n
        return p * (1 - p) * n / (n - 1)

    episode = statistics.mean(episode_var(s, n) for cells in tasks.values() for s, n in cells)
    seeded = [cells for cells in tasks.values() if len(cells) > 1]
    seed = statistics.mean(statistics.variance([s / n for s, n in cells])
                           - statistics.mean(episode_var(s, n) / n for s, n in cells) for cells in seeded)
    return episode, max(seed, 0.0), len(seeded)


def budget_md(rates: dict[tuple[str, str], dict[int, list[tuple[int, int]]]], command: str) -> str:
    lines = ["# Noise budget: episodes against training seeds", "",
             f"Command: `{command}`. Single-task runs, each task trained with several seeds and evaluated "
             "once after its last epoch (a one-task `sequential` run is the `nn.Linear` twin alone). Success in "
             "points (%).", ""]
    for (suite, algo), tasks in sorted(rates.items()):
        episode, seed, seeded = variances(tasks)
        episodes = sorted({n for cells in tasks.values() for _, n in cells})
        lines += [f"## {suite}, {algo}", "",
                  f"{len(tasks)} tasks, {seeded} of them with ≥ 2 training seeds, {'/'.join(map(str, episodes))} "
                  f"episodes an evaluation. One task's rate: standard deviation from the training seed "
                  f"**{100 * seed ** 0.5:.1f}** points, from the episodes {100 * (episode / 20) ** 0.5:.1f} at 20 "
                  f"episodes ({100 * (episode / 10) ** 0.5:.1f} at 10). The seed's share rests on "
                  f"{seeded} tasks' seed pairs: a rough number.", "",
                  "Standard error of the suite's mean success over its tasks, S training seeds × E episodes:", "",
                  "| seeds \\ episodes | " + " | ".join(str(e) for e in EPISODES) + " |",
                  "|---|" + "---|" * len(EPISODES)]
        for s in SEEDS:
            cells = [100 * ((seed + episode / e) / (len(tasks) * s)) ** 0.5 for e in EPISODES]
            lines.append(f"| {s} | " + " | ".join(f"{c:.1f}" for c in cells) + " |")
        lines.append("")
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("paths", nargs="+", type=Path, help="run or report directories")
    parser.add_argument("--out", type=Path, default=RESULTS / "noise_budget.md")
    args = parser.parse_args()
    rates = {key: tasks for key, tasks in final_rates(args.paths).items()
             if any(len(cells) > 1 for cells in tasks.values())}
    if not rates:
        raise SystemExit("no task trained with two or more seeds among these runs: nothing to split")
    command = "python benchmarks/noise_budget.py " + " ".join(str(p) for p in args.paths)
    text = budget_md(rates, command)
    args.out.write_text(text, encoding="utf-8")
    print(text)


if __name__ == "__main__":
    main()
