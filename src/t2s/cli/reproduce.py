"""`t2s reproduce`: the whole pipeline in one command, each stage resuming what is done.

suite → demos (``t2s demos generate``) → features (``t2s features build``) → lifelong run
(``t2s run``, resumed if the run directory exists) → report (``t2s report``). Every stage
reads the previous stage's files and skips finished work, so rerunning the same command
after a crash or a kill continues where it stopped.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Iterator
from pathlib import Path

import typer
from rich.table import Table

from t2s.cli.console import console, print_table
from t2s.cli.run import print_summary, progress_events
from t2s.cli.settings import parse_algo_options, run_config
from t2s.envs.suites import task_order


def reproduce(
    suite: str = typer.Option("libero_goal", "--suite", "-s", help="libero_object, libero_goal, libero_spatial."),
    algo: str = typer.Option("t2s", "--algo", "-a",
                             help="t2s, sequential, er, ewc, packnet, m2distill, lotus, multitask."),
    tasks: str = typer.Option(None, "--tasks", "-t", help="Task ids (default: all)."),
    profile: str = typer.Option("laptop", "--profile", "-p", help="paper, laptop or smoke."),
    seed: int = typer.Option(0, "--seed", help="Run seed (demos use --data-seed)."),
    demos_per_task: int = typer.Option(50, "--demos-per-task", "-n", help="Demos generated per task."),
    data_seed: int = typer.Option(0, "--data-seed", help="Seed of the generated demos."),
    image_size: int = typer.Option(128, "--image-size", help="Camera images are N×N (LIBERO: 128)."),
    action_noise: float = typer.Option(0.1, "--action-noise", min=0.0,
                                       help="DART demos (see `t2s demos generate --help`); 0: plain expert demos."),
    workers: int = typer.Option(2, "--workers", "-w", help="Processes for generation."),
    data: Path = typer.Option(None, "--data", "-d", help="Demo directory (default: data/demos/<suite>; "
                              "data/demos_action_noise<STD>/<suite> with --action-noise)."),
    out: Path = typer.Option(None, "--out", "-o", help="Run directory (default: "
                             "runs/<suite>_<algo>_<profile>_s<seed>)."),
    overrides: list[str] = typer.Option(None, "--set", help="Override a setting: section.field=value."),
    option: list[str] = typer.Option(None, "--algo-option", help="Algorithm option name=value (as `t2s run`)."),
    video: bool = typer.Option(False, "--video", help="Record one MP4 per evaluation episode under RUN/videos."),
) -> None:
    """Demos → features → lifelong run → report, for one suite and algorithm."""
    from t2s.cli.features import print_features
    from t2s.data.prepare import DataRecipe, make_demos, make_features
    from t2s.envs.suites import check_suite
    from t2s.lifelong.runner import LifelongRun, RunRequest
    from t2s.report import write_report

    check_suite(suite)
    order = task_order(suite, tasks, "default", 0)
    recipe = DataRecipe(demos_per_task, data_seed, image_size, action_noise, workers)
    data = data or recipe.default_dir(suite)
    out = out or Path("runs") / f"{suite}_{algo}_{profile}_s{seed}"
    config = run_config(profile, seed, overrides)
    request = RunRequest(suite, algo, order, data, out, config, parse_algo_options(option), video=video)
    request.algorithm()  # an unknown algorithm or a refused option fails before the demos are made
    stages = _Stages()
    with stages(f"1/4 demos: {len(order)} tasks × {demos_per_task} in {data}"):
        make_demos(suite, order, recipe, data)
    with stages("2/4 features"):
        print_features(make_features(data, config.train.feature_views), "")
    with stages(f"3/4 {algo} run in {out}"):
        results = LifelongRun.start_or_continue(request, progress_events()).run()
        print_summary(results, out)
    with stages("4/4 report"):
        path = write_report([out], out / "report")
    stages.print_summary()
    console.print(f"[bold]report: {path}[/]")


class _Stages:
    """Times each stage of this invocation (a resumed stage shows only what was left to do)."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}

    @contextlib.contextmanager
    def __call__(self, title: str) -> Iterator[None]:
        console.rule(title)
        start = time.perf_counter()
        yield
        self.seconds[title] = time.perf_counter() - start

    def print_summary(self) -> None:
        table = Table(title="wall time of this invocation")
        table.add_column("stage")
        table.add_column("time", justify="right")
        for title, seconds in [*self.seconds.items(), ("total", sum(self.seconds.values()))]:
            table.add_row(title, f"{seconds / 60:.1f} min")
        print_table(table)
