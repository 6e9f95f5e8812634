"""``t2s train`` and ``t2s eval``: one task, as a one-task lifelong run.

``t2s train`` makes RUN a lifelong run of that one task (``t2s.lifelong.runner.LifelongRun``)
and trains it without evaluating; its policy is bit for bit what ``t2s run --tasks I``
trains, because it is the same run (tested). ``t2s eval`` rolls the trained policy out
through the run's own evaluator, with the seeds the run's final evaluation uses::

    RUN/results.json           the run: task, data, features, full resolved config, seed,
                               versions and commit, per-epoch losses and wall times
    RUN/checkpoints/task_0.pt  the trained algorithm (policy, token selections)
    RUN/eval.json              every evaluation episode (init state, seed, success, steps, failure)
    RUN/eval_states_K-M.json   the same for init states K..M when they do not start at 0:
                               a held-out check of a setting chosen on states 0.. keeps that result

``t2s run --resume RUN`` completes the directory as a one-task lifelong run (its row
evaluated into results.json). A T2S policy planned for one task holds that task's tokens
only; a run planned for more tasks gives its first task the j tokens most similar to its
instruction out of the larger pool instead. ``--policy linear`` trains the baselines'
``nn.Linear`` twin of the same sizes (SEQUENTIAL's policy).
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

from t2s import T2SError
from t2s.files import write_text
from t2s.lifelong.config import RunConfig
from t2s.lifelong.evaluation import RolloutEvaluator
from t2s.lifelong.results import RESULTS_FILE
from t2s.lifelong.runner import CHECKPOINTS, Events, LifelongRun, RunRequest
from t2s.provenance import provenance

EVAL_FILE = "eval.json"
#: ``t2s train --policy`` -> the algorithm whose policy it is
ARCHITECTURES = {"t2s": "t2s", "linear": "sequential"}


def train_single(
    suite: str, task_id: int, data: Path, out: Path, config: RunConfig,
    overwrite: bool = False, events: Events | None = None, architecture: str = "t2s",
) -> LifelongRun:
    """Train a one-task run of (suite, task) on ``data``'s features; returns the trained run.

    ``events``: the run's (``task_started`` once its data are read, ``epoch_done`` per epoch).
    """
    if architecture not in ARCHITECTURES:
        raise T2SError(f"unknown policy architecture {architecture!r}; choose one of: {', '.join(ARCHITECTURES)}")
    out = Path(out)
    if (out / RESULTS_FILE).exists():
        if not overwrite:
            raise T2SError(f"{out} already holds a run; pick another --out, or pass --overwrite to train it "
                           "again from scratch")
        _clear(out)
    run = LifelongRun.start(RunRequest(suite, ARCHITECTURES[architecture], [task_id], data, out, config), events)
    run.train_first_stage()
    return run


def _clear(out: Path) -> None:
    """What an earlier training left in ``out`` (asked for with --overwrite)."""
    (out / RESULTS_FILE).unlink()
    shutil.rmtree(out / CHECKPOINTS, ignore_errors=True)
    for stale in out.glob("eval*.json"):
        stale.unlink()


def open_trained(run_dir: Path) -> LifelongRun:
    """The one-task run in ``run_dir``, trained."""
    run_dir = Path(run_dir)
    if not (run_dir / RESULTS_FILE).is_file():
        older = (" (its run.json and policy.pt are an older t2s's: train it again)"
                 if (run_dir / "run.json").exists() else "")
        raise T2SError(f"{run_dir} is not a training run (no {RESULTS_FILE}){older}; train one with `t2s train`")
    run = LifelongRun.open(run_dir)
    results = run.results
    if len(results.task_ids) != 1:
        raise T2SError(f"{run_dir} is a lifelong run of {len(results.task_ids)} tasks: its evaluations are in "
                       f"{RESULTS_FILE} (`t2s metrics`, `t2s report`); `t2s eval` evaluates a `t2s train` run")
    if not max(results.trained_tasks, results.finished_tasks):
        raise T2SError(f"{run_dir} has not been trained to the end (no checkpoint): run `t2s train` again "
                       "with --overwrite")
    return run


def eval_file(first_state: int, episodes: int) -> str:
    return EVAL_FILE if first_state == 0 else f"eval_states_{first_state}-{first_state + episodes - 1}.json"


def evaluate_single(
    run_dir: Path, episodes: int | None = None, workers: int | None = None, seed: int | None = None,
    overwrite: bool = False, on_episode: Callable | None = None, video: Path | None = None,
    first_state: int = 0,
) -> dict[str, Any]:
    """Roll the run's policy from the suite's evaluation init states first_state.. (``episodes`` of them).

    ``video``: a folder for one MP4 per episode (``t2s.envs.video``).
    """
    from t2s.envs.suites import evaluation_init_states

    run = open_trained(run_dir)
    results, config = run.results, run.config
    task_id = results.task_ids[0]
    episodes = episodes or config.eval.episodes
    seed = config.seed if seed is None else seed
    available = len(evaluation_init_states(results.suite, task_id))
    if episodes < 1:
        raise T2SError(f"--episodes must be at least 1, not {episodes}")
    if first_state < 0 or first_state + episodes > available:
        raise T2SError(
            f"--first-state {first_state} with --episodes {episodes} asks for init states {first_state}.."
            f"{first_state + episodes - 1}, but the suite has 0..{available - 1}: lower one of them")
    out = Path(run_dir) / eval_file(first_state, episodes)
    if out.exists() and not overwrite:
        raise T2SError(f"{out} exists; pass --overwrite to replace it")
    run.evaluator = RolloutEvaluator(results.suite, run.features, config, video, workers, on_episode)
    episode_results, seconds = run.roll_out(0, first_state, episodes, seed)
    successes = sum(r.success for r in episode_results)
    report = {
        "suite": results.suite, "task_id": task_id, "episodes": episodes, "first_state": first_state,
        "successes": successes, "success_rate": successes / episodes, "seed": seed,
        "max_steps": config.eval.max_steps, "render_profile": run.features[0].render_profile,
        "eval_seconds": seconds, "results": [r.to_dict() for r in episode_results], **provenance(),
    }
    write_text(out, json.dumps(report, indent=2) + "\n")
    return {**report, "file": str(out)}
