"""`t2s metrics`: FWT / NBT / AUC of a run (or of a plain success-matrix file)."""

from __future__ import annotations

import json
from pathlib import Path

import typer
from rich.table import Table

from t2s.cli.console import print_table


def _pct(value: float | None) -> str:
    return "–" if value is None else f"{100 * value:.1f}"


def metrics(
    path: Path = typer.Argument(..., help="A run directory, its results.json, or {\"success_matrix\": ...}."),
    diag: str = typer.Option("final", "--diag", help="r[m][m]: final, epoch1 (the T2S paper's FWT) or libero."),
    as_json: bool = typer.Option(False, "--json", help="Print JSON (rates as fractions)."),
) -> None:
    """Forward transfer, negative backward transfer and area under the success curve; for a run,
    each with its 95 % episode-noise interval (its evaluations' episodes resampled), and its time
    ledger (training, rolled-out and copied evaluations)."""
    from t2s import T2SError
    from t2s.lifelong.bootstrap import resample
    from t2s.lifelong.results import RunResults, metrics_of
    from t2s.report.summary import interval_record, row_intervals

    try:
        run: RunResults | None = RunResults.load(path)
    except T2SError:  # a plain success matrix, which has no episodes to resample (or no file: metrics_of says)
        run = None
    result = run.metrics(diag) if run else metrics_of(path, diag)
    bounds = interval_record(row_intervals(resample(run), diag)) if run else None
    if as_json:
        time = run.time_ledger() if run else None
        print(json.dumps({**result.to_dict(), "episode_interval": bounds, "time": time}, indent=2))
        return
    table = Table(title=f"{path} (diagonal: {result.diag}; success %)")
    for column in ("task", "FWT", "NBT", "AUC"):
        table.add_column(column, justify="right")
    for row in result.per_task:
        table.add_row(str(row.task + 1), _pct(row.fwt), _pct(row.nbt), _pct(row.auc))  # counted from 1, as every table
    table.add_row("[bold]all[/]", f"[bold]{_pct(result.fwt)}[/]", f"[bold]{_pct(result.nbt)}[/]",
                  f"[bold]{_pct(result.auc)}[/]")
    if bounds:
        table.add_row("95 % episode interval", *(_range(bounds[key]) for key in ("fwt", "nbt", "auc")))
    print_table(table)
    if run:
        print(run.cost_note())  # what the run cost: what a reader planning more runs asks next


def _range(bounds: list[float] | None) -> str:
    return "–" if bounds is None else f"[{100 * bounds[0]:.1f}, {100 * bounds[1]:.1f}]"
