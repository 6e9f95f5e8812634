"""`t2s` entry point: one Typer app, one sub-app per stage of the pipeline.

User mistakes raise :class:`t2s.T2SError`; they are printed as one readable message and
exit with status 2, never as a traceback.
"""

from __future__ import annotations

import re
import sys

import typer
from rich.console import Console
from rich.table import Table

from t2s import T2SError
from t2s.cli import demos, envs, experts, features, metrics, report, reproduce, run, sweep, train
from t2s.cli.console import print_table

app = typer.Typer(
    help="T2S: lifelong robot imitation learning on LIBERO.",
    no_args_is_help=True,
    pretty_exceptions_show_locals=False,
)
app.add_typer(envs.app, name="envs")
app.add_typer(experts.app, name="experts")
app.add_typer(demos.app, name="demos")
app.add_typer(features.app, name="features")
app.add_typer(sweep.app, name="sweep")
app.command("train")(train.train)
app.command("eval")(train.evaluate)
app.command("metrics")(metrics.metrics)
app.command("run")(run.run)
app.command("report")(report.report)
app.command("reproduce")(reproduce.reproduce)


@app.command()
def tasks(suite: str = typer.Option(None, "--suite", "-s", help="Only this suite.")) -> None:
    """List suites, task ids, names and language instructions."""
    from t2s.envs.suites import available_suites, check_suite, list_tasks

    suites = [check_suite(suite)] if suite else available_suites()
    for name in suites:
        table = Table(title=name, show_lines=False)
        table.add_column("id", justify="right")
        table.add_column("task")
        table.add_column("instruction")
        for task in list_tasks(name):
            table.add_row(str(task.task_id), task.name, task.language)
        print_table(table)


def check_overrides(argv: list[str]) -> None:
    """``--set a=1 b=2`` is a natural slip; typer would only say "unexpected extra argument"."""
    for i in range(2, len(argv)):
        if argv[i - 2] == "--set" and re.fullmatch(r"\w+\.\w+=.*", argv[i]):
            raise T2SError(f"{argv[i]!r} follows --set {argv[i - 1]} without its own --set: "
                           f"write one per setting, e.g. --set {argv[i - 1]} --set {argv[i]}")


def main() -> None:
    try:
        check_overrides(sys.argv)
        app()
    except T2SError as err:
        Console(stderr=True).print(f"[bold red]error:[/] {err}", highlight=False)
        raise SystemExit(2) from None


if __name__ == "__main__":
    main()
