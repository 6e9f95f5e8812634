"""Expert success rates per task over seeded, env-sampled placements (`t2s experts bench`)."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

from t2s.envs.experts import DEFAULT_MAX_STEPS, REVISION, rollout_expert
from t2s.envs.libero_env import EnvConfig, make_env
from t2s.envs.suites import get_task
from t2s.provenance import versions
from t2s.seeding import demo_attempt_seed


@dataclass
class TaskResult:
    task_id: int
    language: str
    episodes: int = 0
    successes: int = 0
    success_rate: float = 0.0
    mean_steps: float = 0.0  # over all episodes, failed ones count with their length
    failures: list[dict] = field(default_factory=list)  # {"seed", "reason"} per failure
    resampled: int = 0  # episodes whose sampled placement was broken and replaced


def bench_task(suite: str, task_id: int, episodes: int, seed: int, *, cameras: bool,
               max_steps: int, robot_init_noise: float = EnvConfig.robot_init_noise,
               progress: Progress | None = None, bar=None) -> TaskResult:
    result = TaskResult(task_id=task_id, language=get_task(suite, task_id).language)
    lengths = []
    with make_env(suite, task_id, cameras=cameras, seed=seed,
                  robot_init_noise=robot_init_noise) as env:
        for e in range(episodes):
            ep_seed = demo_attempt_seed(seed, task_id, e)
            ep = rollout_expert(env, ep_seed, max_steps=max_steps)
            lengths.append(ep.num_steps)
            result.resampled += int(ep.seed != ep_seed)
            result.successes += int(ep.success)
            if not ep.success:
                result.failures.append({"seed": ep_seed, "reason": ep.failure_reason})
            if progress is not None:
                progress.advance(bar)
    result.episodes = episodes
    result.success_rate = result.successes / episodes if episodes else 0.0
    result.mean_steps = float(np.mean(lengths)) if lengths else 0.0
    return result


def run_bench(suite: str, task_ids: list[int], episodes: int, seed: int, *,
              cameras: bool = False, max_steps: int = DEFAULT_MAX_STEPS,
              robot_init_noise: float = EnvConfig.robot_init_noise,
              json_path: Path | None = None) -> dict:
    """Roll every task's expert ``episodes`` times; the report is rewritten after each task.

    The report records the arm's start noise (std, rad, of robosuite's joint noise at each
    reset) and the scripts' revision with the stack: success rates measured from one exact
    start pose and from noisy ones, or of other scripts, are not the same table.
    """
    report: dict[str, Any] = {"suite": suite, "seed": seed, "cameras": cameras, "max_steps": max_steps,
                              "robot_init_noise": robot_init_noise, "expert_revision": REVISION,
                              "stack": versions(), "tasks": []}
    columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
               TimeRemainingColumn())
    with Progress(*columns) as progress:
        bar = progress.add_task(f"{suite} experts", total=len(task_ids) * episodes)
        for task_id in task_ids:
            progress.update(bar, description=f"{suite} task {task_id}")
            result = bench_task(suite, task_id, episodes, seed, cameras=cameras,
                                max_steps=max_steps, robot_init_noise=robot_init_noise,
                                progress=progress, bar=bar)
            report["tasks"].append(asdict(result))
            progress.console.print(
                f"{suite} task {task_id}: {result.successes}/{result.episodes} successes, "
                f"mean {result.mean_steps:.0f} steps", highlight=False)
            if json_path is not None:
                write_report(json_path, report)
    return report


def write_report(path: Path, report: dict) -> None:
    from t2s.files import write_text

    write_text(Path(path), json.dumps(report, indent=2) + "\n")
