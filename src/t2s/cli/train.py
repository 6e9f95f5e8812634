"""`t2s train` and `t2s eval`: one task, behaviour cloning from cached features, then rollouts."""

from __future__ import annotations

from pathlib import Path

import typer

from t2s.cli.console import console


def train(
    suite: str = typer.Option(..., "--suite", "-s", help="libero_object, libero_goal, libero_spatial, ..."),
    task: int = typer.Option(..., "--task", "-t", help="Task id within the suite."),
    data: Path = typer.Option(..., "--data", "-d", help="Demo directory with a built feature cache."),
    out: Path = typer.Option(..., "--out", "-o", help="Run directory to create."),
    profile: str = typer.Option("laptop", "--profile", "-p", help="paper, laptop or smoke."),
    seed: int = typer.Option(0, "--seed", help="Seeds initial values, batch order and evaluation."),
    overrides: list[str] = typer.Option(None, "--set", help="Override a setting: section.field=value."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace a policy already in --out."),
    architecture: str = typer.Option("t2s", "--policy", help="t2s, or linear: the baselines' nn.Linear twin."),
) -> None:
    """Train one task's policy by behaviour cloning on cached features."""
    from t2s.cli.run import progress_events
    from t2s.cli.settings import run_config
    from t2s.envs.suites import get_task
    from t2s.lifelong.single_task import train_single

    get_task(suite, task)  # an unknown suite or a task id out of range: refused by name first
    config = run_config(profile, seed, overrides)
    # t2s run's progress, drawn once the data are read: bad data or a taken --out fail before it
    events = progress_events(config.train.epochs)
    trained = train_single(suite, task, data, out, config, overwrite, events, architecture)
    (epochs,) = trained.results.train
    console.print(
        f"trained {len(trained.features[0].lengths)} demos ({sum(e['samples'] for e in epochs) // len(epochs)} "
        f"windows) for {len(epochs)} epochs in {sum(e['seconds'] for e in epochs):.0f} s; final loss "
        f"{epochs[-1]['loss']:.3f}; a one-task run in {out}. Next: t2s eval {out}"
    )


def evaluate(
    run: Path = typer.Argument(..., help="A one-task run directory made by `t2s train`."),
    episodes: int = typer.Option(None, "--episodes", "-n", help="Evaluation episodes (default: the profile's)."),
    workers: int = typer.Option(None, "--workers", "-w", help="Env processes (default: the profile's)."),
    seed: int = typer.Option(None, "--seed", help="Evaluation seed (default: the run's)."),
    render_profile: str = typer.Option(None, "--render-profile", help="Must match the demos' (default: theirs)."),
    first_state: int = typer.Option(
        0, "--first-state", help="Start at this evaluation init state (e.g. 20 for a held-out check of "
        "a setting chosen on 0-19); written to eval_states_K-M.json instead of eval.json."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing result file."),
    video: Path = typer.Option(None, "--video", help="Folder for one MP4 per episode (both cameras)."),
) -> None:
    """Roll the run's policy from the suite's evaluation init states and report the success rate."""
    from tqdm import tqdm

    from t2s.envs.render_profiles import check_same_render_profile
    from t2s.lifelong.single_task import evaluate_single, open_trained

    trained = open_trained(run)  # not a run, or not trained: refused before any progress is drawn
    if render_profile is not None:
        check_same_render_profile(trained.features[0].render_profile, render_profile)
    # A bar on a terminal; off it (a log) a line an episode, as `t2s run` logs its epochs.
    bar = tqdm(total=episodes or trained.config.eval.episodes, desc="evaluation", unit="episode",
               disable=not console.is_terminal)
    wins = []

    def on_episode(result) -> None:
        wins.append(result.success)
        bar.set_postfix(success=f"{sum(wins)}/{len(wins)}")
        bar.update(1)
        if bar.disable:
            outcome = f"success in {result.steps} steps" if result.success else (result.failure or "failure")
            tqdm.write(f"  episode {result.episode}: {outcome} ({sum(wins)}/{len(wins)} so far)")

    report = evaluate_single(run, episodes, workers, seed, overwrite, on_episode, video, first_state)
    bar.close()
    failures = [f"{r['episode']}: {r['failure']}" for r in report["results"] if not r["success"]]
    console.print(
        f"{report['suite']} task {report['task_id']}: {report['successes']}/{report['episodes']} "
        f"({report['success_rate']:.0%}) in {report['eval_seconds']:.0f} s; written to {report['file']}"
        + (f"\nfailed episodes: {', '.join(failures)}" if failures else "")
        + (f"\nvideos in {video}" if video is not None else "")
    )
