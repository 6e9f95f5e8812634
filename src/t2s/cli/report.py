"""`t2s report`: Table I, success matrices and plots from finished runs."""

from __future__ import annotations

from pathlib import Path

import typer

from t2s.cli.console import console


def report(
    runs: list[Path] = typer.Argument(..., help="Run directories (results.json inside), sweep directories "
                                      "(their finished cells) or report directories (the runs they keep; a kept run "
                                      "given too, itself or in a sweep, is read from there)."),
    out: Path = typer.Option(None, "--out", "-o", help="Directory for report.md and the PNGs "
                             "(default: SWEEP/report for one sweep; the report itself for one report)."),
) -> None:
    """Write report.md (FWT / NBT / AUC per suite and algorithm, under every diagonal reading),
    report.json (every run's record) and the plots."""
    from t2s import T2SError
    from t2s.lifelong.sweep import SPEC_FILE, finished_runs, load_spec
    from t2s.report import stored_runs, with_runs_for_their_copies, write_report

    sweeps = {path: finished_runs(path) for path in runs if (path / SPEC_FILE).is_file()}
    reports = {path: kept for path in runs if path not in sweeps and (kept := stored_runs(path)) is not None}
    expanded = [run for path in runs for run in {**sweeps, **reports}.get(path, [path])]
    if reports:  # a report's copy of a run given too (directly or in a sweep): the run itself is read
        expanded = with_runs_for_their_copies(expanded, {copy for kept in reports.values() for copy in kept})
    for path, finished in sweeps.items():
        left = len(load_spec(path).cells()) - len(finished)
        if left:
            console.print(f"{path}: {left} cell(s) not finished are left out (`t2s sweep status {path}`)")
    if not expanded:
        raise T2SError("no finished run to report: finish the sweep's cells first (`t2s sweep status DIR`)")
    if out is None:
        if len(runs) != 1 or not (sweeps or reports):
            raise T2SError("give --out (the defaults are for one sweep, SWEEP/report, or one report, rewritten)")
        out = next(iter(sweeps)) / "report" if sweeps else runs[0]
    path = write_report(expanded, out)
    console.print(f"report written to {path}")
