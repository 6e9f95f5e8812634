"""`t2s run`: a lifelong run of one algorithm over a suite's tasks, resumable."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.table import Table

from t2s import T2SError
from t2s.cli.console import console, print_table
from t2s.cli.settings import parse_algo_options, run_config


def run(
    suite: str = typer.Option(None, "--suite", "-s", help="libero_object, libero_goal, libero_spatial."),
    algo: str = typer.Option("t2s", "--algo", "-a", help="t2s, sequential, er, ewc, packnet, m2distill, lotus, "
                             "multitask (or package.module:Class)."),
    tasks: str = typer.Option(None, "--tasks", "-t", help="Task ids, e.g. 0-4 (default: all)."),
    order: str = typer.Option("default", "--order", help="default or shuffle."),
    order_seed: int = typer.Option(0, "--order-seed", help="Seed of --order shuffle."),
    profile: str = typer.Option("laptop", "--profile", "-p", help="paper, laptop or smoke."),
    seed: int = typer.Option(0, "--seed", help="Seeds initial values, batches and evaluation episodes."),
    data: Path = typer.Option(None, "--data", "-d", help="Demo directory with features (default: data/demos/<suite>)."),
    out: Path = typer.Option(None, "--out", "-o", help="Run directory to create."),
    resume: Path = typer.Option(None, "--resume", help="Continue this run directory from its last finished task."),
    option: list[str] = typer.Option(
        None, "--algo-option", help="Algorithm option name=value, e.g. ewc: lam=1e4; t2s: mu=0.9, "
        "guidance=task_id, naive_tokens=true (see the algorithm's option_defaults)."),
    overrides: list[str] = typer.Option(None, "--set", help="Override a setting: section.field=value."),
    video: bool = typer.Option(False, "--video", help="Record one MP4 per evaluation episode under RUN/videos."),
) -> None:
    """Learn the tasks one after another; evaluate, checkpoint and record everything."""
    from t2s.envs.suites import task_order
    from t2s.lifelong.runner import LifelongRun, RunRequest

    events = progress_events()
    if resume is not None:
        run = LifelongRun.open(resume, events, video)
        out = resume
    else:
        if suite is None or out is None:
            raise T2SError("give --suite and --out for a new run (or --resume RUN to continue one)")
        req = RunRequest(suite=suite, algo=algo, task_ids=task_order(suite, tasks, order, order_seed),
                         data=data or Path("data/demos") / suite, out=out, config=run_config(profile, seed, overrides),
                         algo_options=parse_algo_options(option), video=video)
        run = LifelongRun.start(req, events)
    print_summary(run.run(), out)


#: Off a terminal (a sweep cell's log.txt, a batch job's output) a task's epochs are lines, one
#: every this many epochs and the first, instead of a progress bar's frames.
LOG_EVERY_EPOCHS = 10


def progress_events(epochs: int | None = None):
    """The run's progress: a bar of epochs per task on a terminal (out of ``epochs`` where
    known), plain lines in a log."""
    from tqdm import tqdm

    from t2s.lifelong.runner import Events

    bar: dict[str, tqdm] = {}
    on_terminal = console.is_terminal

    def task_started(k: int, m: int, instruction: str) -> None:
        if "epochs" in bar:
            bar.pop("epochs").close()
        tqdm.write(f"task {k + 1}/{m}: {instruction}")
        if on_terminal:
            bar["epochs"] = tqdm(total=epochs, desc=f"task {k + 1}/{m}", unit="epoch")

    def epoch_done(k: int, stats) -> None:
        if "epochs" in bar:
            bar["epochs"].set_postfix(loss=f"{stats.loss:.3f}")
            bar["epochs"].update(stats.epoch - bar["epochs"].n)  # a resumed task's bar starts where it was cut short
            if epochs is not None and stats.epoch >= epochs:
                bar.pop("epochs").close()
        elif not on_terminal and (stats.epoch == 1 or stats.epoch % LOG_EVERY_EPOCHS == 0):
            tqdm.write(f"  epoch {stats.epoch}: loss {stats.loss:.4f} in {stats.seconds:.1f} s")

    def evaluated(e) -> None:
        when = f"epoch {e.epoch}" if e.epoch is not None else "after the task"
        how = (f"in {e.seconds:.0f} s" if e.reused_from is None
               else f"copied from {_source(e.reused_from)} (identical policy)")
        tqdm.write(f"  eval task {e.task + 1} ({when}): {e.successes}/{e.episodes} {how}")
        if "epochs" in bar:  # the bar's time and s/epoch are training's: an evaluation inside it is not an epoch
            bar["epochs"].unpause()

    def warned(message: str) -> None:
        console.print(f"[yellow]warning:[/yellow] {message}")

    return Events(task_started, epoch_done, evaluated, warned)


def _source(reused_from: dict) -> str:
    """Where a copied evaluation was rolled out, counting tasks from 1 as the tables do."""
    epoch = reused_from["epoch"]
    return f"after task {reused_from['after_task'] + 1}" + (f", epoch {epoch}" if epoch is not None else "")


def print_summary(results, out: Path) -> None:
    matrix = results.matrix()
    table = Table(title=f"{results.algo} on {results.suite}: success % after each task (rows)")
    table.add_column("after")
    for j in range(len(matrix)):
        table.add_column(f"task {j + 1}", justify="right")
    for i, row in enumerate(matrix):
        table.add_row(str(i + 1), *("" if v is None else f"{100 * v:.0f}" for v in row))
    print_table(table)
    console.print(results.cost_note())
    if results.joint:
        console.print(f"mean success {100 * results.final_success():.1f}% (multitask: no transfer metrics); "
                      f"results in {out / 'results.json'}")
    elif matrix:
        from t2s.report.summary import metrics_by_diag

        for diag, m in metrics_by_diag(results).items():
            if m is not None:
                nbt, fwt, auc = (f"{100 * v:.1f}" if (v := m[key]) is not None else "–"
                                 for key in ("nbt", "fwt", "auc"))
                console.print(f"diagonal {diag:6s}  FWT {fwt}  NBT {nbt}  AUC {auc}")
        console.print(f"results in {out / 'results.json'}")
