"""`t2s experts ...` commands."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.table import Table

from t2s import T2SError
from t2s.cli.console import console

app = typer.Typer(help="Scripted experts: run and measure them.", no_args_is_help=True)


@app.command()
def bench(
    suite: str = typer.Option(..., "--suite", "-s", help="libero_object, libero_goal, libero_spatial, ..."),
    tasks: str = typer.Option(None, "--tasks", "-t", help="Task ids, e.g. 0,3 (default: all)."),
    episodes: int = typer.Option(50, "--episodes", "-n", help="Episodes per task."),
    seed: int = typer.Option(0, "--seed", help="Episode e of task t uses a seed derived from (seed, t, e)."),
    cameras: bool = typer.Option(False, "--cameras/--no-cameras", help="Render observations too (slow)."),
    max_steps: int = typer.Option(600, "--max-steps", help="Step limit per episode."),
    json_path: Path = typer.Option(None, "--json", help="Write the results here (JSON)."),
) -> None:
    """Success rate of each task's expert from env-sampled placements (never the evaluation init states)."""
    from t2s.envs.experts.bench import run_bench
    from t2s.envs.suites import check_suite, parse_task_ids

    check_suite(suite)
    if episodes < 1:
        raise T2SError(f"--episodes must be at least 1 (got {episodes})")
    task_ids = parse_task_ids(suite, tasks)
    report = run_bench(suite, task_ids, episodes, seed, cameras=cameras, max_steps=max_steps,
                       json_path=json_path)
    console.print(results_table(report))
    if json_path is not None:
        console.print(f"wrote {json_path}")


def results_table(report: dict) -> Table:
    table = Table(title=f"{report['suite']} experts (seed {report['seed']})")
    for name in ("task", "instruction", "successes", "rate", "mean steps"):
        table.add_column(name, justify="left" if name == "instruction" else "right")
    for t in report["tasks"]:
        table.add_row(str(t["task_id"]), t["language"], f"{t['successes']}/{t['episodes']}",
                      f"{t['success_rate']:.0%}", f"{t['mean_steps']:.0f}")
    return table
