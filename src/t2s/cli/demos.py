"""`t2s demos ...`: generate LIBERO-format demonstrations and inspect demo files."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import typer
from rich.markup import escape

from t2s import T2SError
from t2s.cli.console import console

if TYPE_CHECKING:
    from t2s.data.hdf5 import DemoFile

app = typer.Typer(help="Generate and inspect LIBERO-format demonstration datasets.", no_args_is_help=True)


@app.command()
def generate(
    suite: str = typer.Option(..., "--suite", "-s", help="libero_object, libero_goal, libero_spatial, ..."),
    tasks: str = typer.Option(None, "--tasks", "-t", help="Task ids, e.g. 0,3 or 0-4 (default: all)."),
    demos_per_task: int = typer.Option(..., "--demos-per-task", "-n", help="Successful demos per task."),
    out: Path = typer.Option(..., "--out", "-o", help="Directory for <task>_demo.hdf5 files."),
    workers: int = typer.Option(1, "--workers", "-w", help="Worker processes (each holds one env)."),
    render_profile: str = typer.Option("fast", "--render-profile", help="fast or upstream."),
    image_size: int = typer.Option(128, "--image-size", help="Camera images are N×N (LIBERO: 128)."),
    seed: int = typer.Option(0, "--seed", help="Dataset seed; each attempt's placement seed derives from it."),
    action_noise: float = typer.Option(
        0.0, "--action-noise", min=0.0,
        help="DART: execute the expert's arm actions with Gaussian noise of this std (action units, "
        "e.g. 0.1), recording its clean actions; demos then show corrections back to its path."),
) -> None:
    """Roll the scripted expert (no cameras), then render the recorded states; resumable."""
    from t2s.data.generate import DatasetSpec, GenerateRequest
    from t2s.data.generate import generate as run_generate
    from t2s.envs.suites import check_suite, parse_task_ids

    check_suite(suite)
    req = GenerateRequest(
        suite=suite,
        task_ids=parse_task_ids(suite, tasks),
        demos_per_task=demos_per_task,
        out_dir=out,
        spec=DatasetSpec(render_profile=render_profile, image_size=image_size, seed=seed, action_noise=action_noise),
        workers=workers,
    )
    report = run_generate(req)
    console.print(
        f"{report.rollouts} rollouts ({report.failed_rollouts} failed), {report.rendered} demos rendered; "
        f"{len(report.files)} files in {out}"
    )


@app.command()
def info(
    path: Path = typer.Argument(..., help="A *_demo.hdf5 file or a directory of them."),
    deep: bool = typer.Option(False, "--deep", help="Also decode every image (slower; finds damaged data)."),
) -> None:
    """Validate demo files and print demos, lengths, instruction, render profile, image size."""
    from t2s.data.hdf5 import DemoFile, find_demo_files  # noqa: F811 (lazy: h5py)

    _print_partial(path)
    errors = []
    for file in find_demo_files(path):
        try:
            with DemoFile(file, deep=deep) as f:
                _print_file(f)
        except T2SError as err:
            errors.append(str(err))
    if errors:
        raise T2SError(f"{len(errors)} invalid file(s):\n" + "\n".join(errors))


def _print_file(f: DemoFile) -> None:
    lengths = f.lengths
    made_by = f"t2s {f.meta.extras['t2s_version']}" if f.meta.made_by_t2s else "LIBERO (official layout)"
    console.print(f"[bold]{escape(str(f.path))}[/]", highlight=False, soft_wrap=True)
    console.print(f"  instruction: {f.meta.language}", highlight=False, soft_wrap=True)
    console.print(
        f"  demos: {len(f)}  lengths min/mean/max: {min(lengths)}/{sum(lengths) / len(lengths):.1f}/{max(lengths)}"
        f"  steps: {sum(lengths)}  render profile: {f.meta.render_profile}"
        f"  image: {'x'.join(map(str, f.image_size))}  made by: {made_by}",
        highlight=False, soft_wrap=True,
    )


def _print_partial(path: Path) -> None:
    """Mention unfinished generation work, so a user knows to rerun `generate`."""
    from t2s.data.generate import PARTIAL_DIR

    partial = path / PARTIAL_DIR
    if path.is_dir() and partial.is_dir():
        for task_dir in sorted(p for p in partial.iterdir() if p.is_dir()):
            rollouts = len(list(task_dir.glob("attempt_*.npz")))
            rendered = len(list(task_dir.glob("demo_*.hdf5")))
            console.print(
                f"unfinished: {task_dir.name}: {rollouts} rollouts, {rendered} rendered demos "
                "(rerun the same `t2s demos generate` command to finish)"
            )
