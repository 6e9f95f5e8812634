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
    """Forward transfer, negative backward transfer and area under the success curve."""
    from t2s.lifelong.results import metrics_of

    result = metrics_of(path, diag)
    if as_json:
        print(json.dumps(result.to_dict(), indent=2))
        return
    table = Table(title=f"{path} (diagonal: {result.diag}; success %)")
    for column in ("task", "FWT", "NBT", "AUC"):
        table.add_column(column, justify="right")
    for row in result.per_task:
        table.add_row(str(row.task + 1), _pct(row.fwt), _pct(row.nbt), _pct(row.auc))  # counted from 1, as every table
    table.add_row("[bold]all[/]", f"[bold]{_pct(result.fwt)}[/]", f"[bold]{_pct(result.nbt)}[/]",
                  f"[bold]{_pct(result.auc)}[/]")
    print_table(table)
