"""`t2s envs ...` commands."""

from __future__ import annotations

import typer
from rich.table import Table

from t2s.cli.console import console, print_table

app = typer.Typer(help="LIBERO environments: check this machine's set-up.", no_args_is_help=True)


@app.command()
def check(
    render_profile: str = typer.Option("fast", "--render-profile", "-p", help="fast or upstream."),
    suite: str = typer.Option(None, "--suite", "-s", help="Only this suite (default: the paper's three)."),
    steps: int = typer.Option(20, "--steps", help="Env steps timed per measurement."),
    image_size: int = typer.Option(128, "--image-size", help="Camera image size."),
) -> None:
    """Build task 0 of each suite, render both cameras, step; print GL back-end, renderer, steps/s.

    Run it when environments or rendering misbehave: a failure says what to install or set.
    """
    from t2s.envs.check import check_environments
    from t2s.envs.suites import PAPER_SUITES, check_suite

    suites = (check_suite(suite),) if suite else PAPER_SUITES
    report = check_environments(
        render_profile, suites, steps, image_size, progress=lambda m: console.print(f"[dim]{m}[/]")
    )
    console.print(f"GL back-end: [bold]{report.backend}[/]   renderer: [bold]{report.renderer}[/]")
    if report.render_profile == "fast":
        from t2s.envs.render_profiles import mesh_cache_dir

        console.print(f"decimated-mesh cache: {mesh_cache_dir()} (set T2S_CACHE_DIR to move it)")
    table = Table(title=f"render profile {report.render_profile}, {report.image_size}x{report.image_size}")
    for name in ("suite", "task", "build s (cameras)", "steps/s no cameras", "steps/s 2 cameras"):
        table.add_column(name, justify="left" if name == "suite" else "right")
    for r in report.suites:
        table.add_row(r.suite, str(r.task_id), f"{r.build_s:.1f}", f"{r.steps_per_s:.1f}",
                      f"{r.steps_per_s_cameras:.1f}")
    print_table(table)
    console.print("[green]all environments built, rendered non-blank frames and stepped.[/]")
