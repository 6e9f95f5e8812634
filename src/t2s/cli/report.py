"""`t2s report`: Table I, success matrices and plots from finished runs."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.console import Console

console = Console()


def report(
    runs: list[Path] = typer.Argument(..., help="Run directories (results.json inside)."),
    out: Path = typer.Option(..., "--out", "-o", help="Directory for report.md and the PNGs."),
) -> None:
    """Write report.md (FWT / NBT / AUC per suite and algorithm, under every diagonal reading),
    report.json (every run's record) and the plots."""
    from t2s.report import write_report

    path = write_report(runs, out)
    console.print(f"report written to {path}")
