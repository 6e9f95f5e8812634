"""`t2s sweep`: a grid of lifelong runs in one directory, resumable cell by cell; `t2s sweep status`."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import typer
from rich.table import Table

from t2s import T2SError
from t2s.cli.console import console, print_table

if TYPE_CHECKING:
    from t2s.lifelong.selection import Choice

app = typer.Typer(help="A grid of lifelong runs (suites × algorithms × seeds × options), resumable.")


def _split(text: str, flag: str) -> list[str]:
    items = [item.strip() for item in text.split(",") if item.strip()]
    if not items:
        raise T2SError(f"{flag} is empty: give a comma-separated list")
    return items


def _seeds(text: str) -> list[int]:
    try:
        return [int(s) for s in _split(text, "--seeds")]
    except ValueError:
        raise T2SError(f"--seeds {text!r}: give whole numbers, e.g. --seeds 0,1,2") from None


@app.callback(invoke_without_command=True)
def sweep(
    ctx: typer.Context,
    suites: str = typer.Option(None, "--suites", help="Comma-separated suites, e.g. libero_goal,libero_object."),
    algos: str = typer.Option(None, "--algos", help="Comma-separated algorithms, e.g. t2s,sequential,er."),
    seeds: str = typer.Option("0", "--seeds", help="Comma-separated run seeds."),
    grid: list[str] = typer.Option(None, "--grid", help="An option's values, name=v1,v2 (e.g. mu=0.5,0.9); "
                                   "cells only for algorithms that take it."),
    orders: str = typer.Option("default", "--orders", help="Comma-separated task orders: default, "
                               "shuffle:<seed> (e.g. default,shuffle:0,shuffle:1)."),
    one_at_a_time: bool = typer.Option(False, "--one-at-a-time", help="Vary each --grid value and each other "
                                       "--orders alone around the algorithm's defaults (the paper's ablations), "
                                       "instead of every combination."),
    profile: str = typer.Option("laptop", "--profile", "-p", help="paper, laptop or smoke."),
    tasks: str = typer.Option(None, "--tasks", "-t", help="Task ids of every suite (default: all)."),
    each_task: bool = typer.Option(False, "--each-task", help="One one-task run per task id (single-task "
                                   "success task by task) instead of one lifelong run over them."),
    overrides: list[str] = typer.Option(None, "--set", help="A setting of every cell: section.field=value."),
    out: Path = typer.Option(None, "--out", "-o", help="The sweep directory."),
    max_parallel: int = typer.Option(None, "--max-parallel", help="Cells run at once, each its own process "
                                     "(default: 1 here; with --ray, as many as the cluster's CPUs take)."),
    ray: str = typer.Option(None, "--ray", help="Run the cells as Ray tasks on the cluster at this address "
                            "(auto: $RAY_ADDRESS or the one `ray start --head` began here); the sweep "
                            "directory and demos must be on a filesystem every node shares."),
    cpus_per_cell: float = typer.Option(None, "--cpus-per-cell", help="CPUs a cell reserves on its Ray node "
                                        "(default: its eval.workers, 1 with eval.backend=ray)."),
    data_root: Path = typer.Option(None, "--data-root", help="Demos of suite S in ROOT/S (default: "
                                   "data/demos_action_noise<STD>, as t2s reproduce)."),
    demos_per_task: int = typer.Option(50, "--demos-per-task", "-n", help="Demos generated per task."),
    data_seed: int = typer.Option(0, "--data-seed", help="Seed of the generated demos."),
    image_size: int = typer.Option(128, "--image-size", help="Camera images are N×N (LIBERO: 128)."),
    action_noise: float = typer.Option(0.1, "--action-noise", min=0.0, help="DART demos; 0: plain expert demos."),
) -> None:
    """Make each suite's demos and features once, then run every cell not finished yet."""
    if ctx.invoked_subcommand is not None:
        return
    from t2s.cli.settings import parse_grid, parse_overrides
    from t2s.data.prepare import DataRecipe, prepare_suite
    from t2s.envs.suites import check_suite, task_order
    from t2s.lifelong.config import profile as named_profile
    from t2s.lifelong.sweep import SweepSpec, open_sweep, run_cells

    if suites is None or algos is None or out is None:
        raise T2SError("give --suites, --algos and --out (or `t2s sweep status DIR`)")
    suite_list = [check_suite(s) for s in _split(suites, "--suites")]
    config = named_profile(profile).with_overrides(**parse_overrides(overrides))  # bad settings fail before any work
    recipe = DataRecipe(demos_per_task, data_seed, image_size, action_noise)
    data = {s: str((data_root / s) if data_root else recipe.default_dir(s)) for s in suite_list}
    spec = SweepSpec(suites=suite_list, algos=_split(algos, "--algos"),
                     seeds=_seeds(seeds), profile=profile, grid=parse_grid(grid),
                     tasks=tasks, each_task=each_task, overrides=list(overrides or []), data=data,
                     orders=_split(orders, "--orders"), one_at_a_time=one_at_a_time)
    spec = open_sweep(out, spec)
    for suite in spec.suites:
        console.rule(f"{suite}: demos and features in {spec.data[suite]}")
        prepare_suite(suite, task_order(suite, tasks, "default", 0), recipe, Path(spec.data[suite]),
                      config.train.feature_views)
    cells = spec.cells()
    console.rule(f"{len(cells)} cells in {out}")

    def done(status) -> None:
        what = status.reason if status.state == "failed" else f"{status.finished_tasks}/{status.tasks} tasks"
        console.print(f"{status.cell.name}: {status.state} ({what})", highlight=False)

    if cpus_per_cell is None:  # the env processes a cell runs here; its env actors reserve their own
        cpus_per_cell = 1 if config.eval.backend == "ray" else config.eval.workers
    statuses = run_cells(spec, out, max_parallel, done, ray=ray, cpus_per_cell=cpus_per_cell)
    print_status(statuses)
    mismatched = [s.cell.name for s in statuses if s.state == "mismatched"]
    if mismatched:
        raise T2SError(f"{len(mismatched)} cell(s) hold a run started with other settings and were left alone: "
                       f"{', '.join(mismatched)} (the table says how they differ); move each away and rerun")
    failed = [s for s in statuses if s.state == "failed"]
    if failed:
        raise T2SError(f"{len(failed)} of {len(statuses)} cells failed (reasons above, each cell's log.txt beside "
                       f"its run); fix the cause and rerun the same command: finished cells are skipped")


@app.command()
def status(out: Path = typer.Argument(..., help="A sweep directory.")) -> None:
    """Every cell: done, running, failed or mismatched (with the reason), partial or pending, and its progress."""
    from t2s.lifelong.sweep import cell_status, load_spec

    spec = load_spec(out)
    print_status([cell_status(spec, out, cell) for cell in spec.cells()])


@app.command()
def choose(
    out: Path = typer.Argument(..., help="A finished sweep over the option (e.g. --grid policy=0.1,1,10)."),
    option: str = typer.Option(..., "--option", help="The algorithm option to choose, e.g. policy."),
    near: float = typer.Option(None, "--near", help="A tie goes to the value nearest this (e.g. the default)."),
) -> None:
    """The option value with the highest AUC on the sweep's held-out init states (never the reported ones)."""
    from t2s.lifelong.selection import choose_option

    choice = choose_option(out, option, near)
    table = Table(title=f"{option}: AUC (final reading) on init states {choice.states.start}–{choice.states.stop - 1}")
    for column in (option, "cells", "AUC %", "95 % episode interval", ""):
        table.add_column(column)
    for value in sorted(choice.values, key=lambda v: (str(type(v)), v)):
        low, high = choice.intervals[value]
        table.add_row(str(value), str(len(choice.values[value])), f"{100 * choice.mean(value):.1f}",
                      f"[{100 * low:.1f}, {100 * high:.1f}]", "chosen" if value == choice.chosen else "")
    print_table(table)
    console.print(f"chosen: {option}={choice.chosen} (the reported runs roll out init states "
                  f"{choice.reported.start}–{choice.reported.stop - 1}, which this sweep did not); "
                  + _how_to_run(choice))


def _how_to_run(choice: Choice) -> str:
    """What to run with the chosen value: the algorithm as it is where that is its default,
    else with the option set, which labels the run's row with it (and keeps it out of the
    report's checks against the paper's ordering, made on rows without options)."""
    if all(default == choice.chosen for default in choice.defaults.values()):
        return f"it is the default already: `--algos {','.join(choice.defaults)}` runs it"
    defaults = ", ".join(f"{algo}'s is {default}" for algo, default in choice.defaults.items())
    return (f"the default differs ({defaults}): run it with --algo-option {choice.option}={choice.chosen}, or in a "
            f"sweep --grid {choice.option}={choice.chosen} (a row run with an option is labelled with it)")


def print_status(statuses) -> None:
    from t2s.lifelong.sweep import hours_left

    left = hours_left(statuses)
    table = Table(title="sweep cells")
    table.add_column("cell", no_wrap=True)
    for column in ("state", "tasks done", "unfinished task", "evaluations", "hours", "hours left", "reason"):
        table.add_column(column)
    for s, cell_left in zip(statuses, left):
        table.add_row(s.cell.name, s.state, f"{s.finished_tasks}/{s.tasks}" if s.tasks else "", s.now,
                      str(s.evaluations), f"{s.hours:.1f}" if s.tasks else "",
                      f"≈ {cell_left:.1f}" if s.unfinished and cell_left is not None else "", s.reason)
    print_table(table)
    counts = {state: sum(s.state == state for s in statuses)
              for state in ("done", "running", "failed", "mismatched", "partial", "pending")}
    hours = sum(s.hours for s in statuses)
    console.print(", ".join(f"{n} {state}" for state, n in counts.items() if n)
                  + f"; {hours:.1f} cell-hours stored so far (training and rolled-out evaluations)")
    unfinished_left = [h for s, h in zip(statuses, left) if s.unfinished]
    costed = [h for h in unfinished_left if h is not None]
    if costed:
        console.print(f"about {sum(costed):.1f} cell-hours left for the {len(costed)} unfinished cell(s) costed "
                      "(each as its suite and algorithm's finished cells here, their median, else as its own "
                      "stored costs project it; less what it has stored)"
                      + (f"; {len(unfinished_left) - len(costed)} more with nothing to go by"
                         if len(costed) < len(unfinished_left) else ""))
    elif unfinished_left:
        console.print(f"{len(unfinished_left)} unfinished cell(s), with no finished cell of the same suite and "
                      "algorithm here and nothing evaluated yet to say how long they will take")
