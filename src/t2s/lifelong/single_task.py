"""Single-task behaviour cloning and its evaluation: ``t2s train`` and ``t2s eval``.

A run directory holds everything one needs to trust and redo its numbers::

    RUN/run.json     what was trained: task, data, feature cache key, full resolved config,
                     seed, versions and commit, per-epoch losses and wall times
    RUN/policy.pt    the trained policy (config and token selections inside)
    RUN/eval.json    every evaluation episode (init state, seed, success, steps, failure)
    RUN/eval_states_K-M.json   the same for init states K..M when they do not start at 0:
                     a held-out check of a setting chosen on states 0.. keeps that result

The policy is a T2S policy planned for one task (its pools hold that task's tokens only),
trained with the seeds of a run's task 0, so it is bit for bit what a one-task lifelong run
(``t2s run --tasks I``) trains (tested); a run planned for more tasks gives its first task
the j tokens most similar to its instruction out of the larger pool instead. Or, with
``architecture="linear"``, the baselines' ``nn.Linear`` twin of the same sizes.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from t2s import T2SError
from t2s.data.dataset import WindowDataset
from t2s.data.features import TaskFeatures, load_features
from t2s.files import write_text
from t2s.lifelong.config import RunConfig
from t2s.lifelong.trainer import EpochStats, train_task
from t2s.provenance import provenance
from t2s.seeding import task_batch_rng, task_torch_seed

RUN_FILE, POLICY_FILE, EVAL_FILE = "run.json", "policy.pt", "eval.json"


def find_task_features(data: Path, suite: str, task_id: int, vision_form: str) -> TaskFeatures:
    """The cached features of (suite, task) among the demo files under ``data``."""
    found = [f for f in load_features(data, vision_form=vision_form) if (f.suite, f.task_id) == (suite, task_id)]
    if not found:
        raise T2SError(f"{data} holds no demos of {suite} task {task_id}; generate them with "
                       f"`t2s demos generate --suite {suite} --tasks {task_id} --out {data}`")
    return found[0]


def train_single(
    suite: str, task_id: int, data: Path, out: Path, config: RunConfig,
    overwrite: bool = False, progress: Callable[[EpochStats], None] | None = None,
    architecture: str = "t2s",
) -> dict[str, Any]:
    """Train a one-task policy on ``data``'s features of (suite, task); returns run.json."""
    from t2s.models.policy import T2SPolicy, make_policy

    out = Path(out)
    if (out / POLICY_FILE).exists() and not overwrite:
        raise T2SError(f"{out} already holds a trained policy; pick another --out or pass --overwrite")
    features = find_task_features(data, suite, task_id, config.policy.visual)
    torch.manual_seed(task_torch_seed(config.seed, 0))  # as task 0 of a run: the same draws
    policy = make_policy(architecture, config.policy, num_tasks=1)
    policy.fit_proprio_normalisation(features.proprio)
    if isinstance(policy, T2SPolicy):
        policy.add_task(0, features.language)
    dataset = WindowDataset({0: features}, config.policy.history, config.policy.chunk)
    start = time.perf_counter()
    history = train_task(policy, 0, dataset, config.train, task_batch_rng(config.seed, 0), progress=progress)
    run = {
        "kind": "single-task",
        "suite": suite,
        "task_id": task_id,
        "instruction": features.instruction,
        "architecture": architecture,
        "data": str(Path(data).resolve()),
        "features": {"path": str(features.path), "key": features.meta["key"],
                     "source_sha256": features.meta["source_sha256"]},
        "render_profile": features.render_profile,
        "image_size": features.meta["image_size"][0],
        "demos": len(features.lengths),
        "windows": len(dataset),
        "config": config.to_dict(),
        "seed": config.seed,
        "train": [vars(h) for h in history],
        "train_seconds": time.perf_counter() - start,
        **provenance(),
    }
    policy.save(out / POLICY_FILE)
    write_text(out / RUN_FILE, json.dumps(run, indent=2) + "\n")
    return run


def read_run(run_dir: Path) -> dict[str, Any]:
    path = Path(run_dir) / RUN_FILE
    if not path.is_file():
        raise T2SError(f"{run_dir} is not a training run (no {RUN_FILE}); train one with `t2s train`")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise T2SError(f"{path} is damaged ({err}); train the run again") from None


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
    from t2s.envs.rollout import EnvPool, EnvSpec, EpisodeResult, PolicyActor
    from t2s.envs.suites import evaluation_init_states
    from t2s.envs.video import VideoRecorder
    from t2s.models.policy import Policy

    run_dir = Path(run_dir)
    run = read_run(run_dir)
    config = RunConfig.from_dict(run["config"])
    episodes = episodes or config.eval.episodes
    seed = config.seed if seed is None else seed
    init_states = evaluation_init_states(run["suite"], run["task_id"])
    if episodes < 1:
        raise T2SError(f"--episodes must be at least 1, not {episodes}")
    if first_state < 0 or first_state + episodes > len(init_states):
        raise T2SError(
            f"--first-state {first_state} with --episodes {episodes} asks for init states {first_state}.."
            f"{first_state + episodes - 1}, but the suite has 0..{len(init_states) - 1}: lower one of them")
    out = run_dir / eval_file(first_state, episodes)
    if out.exists() and not overwrite:
        raise T2SError(f"{out} exists; pass --overwrite to replace it")
    policy = Policy.load(run_dir / POLICY_FILE)
    language = np.load(Path(run["features"]["path"]) / "language.npy")
    actor = PolicyActor(policy, 0, language, greedy=config.eval.greedy, threads=config.eval.threads, seed=seed)
    spec = EnvSpec(run["suite"], run["task_id"], run["image_size"], run["render_profile"], config.policy.visual)
    recorder = VideoRecorder(video) if video is not None else None
    start = time.perf_counter()

    def episode_done(result: EpisodeResult) -> None:
        if recorder is not None:
            recorder.finish(result)
        if on_episode is not None:
            on_episode(result)

    with EnvPool(spec, workers or config.eval.workers) as pool, actor:
        results = pool.evaluate(actor, init_states, range(first_state, first_state + episodes),
                                config.eval.max_steps, seed, episode_done,
                                recorder.frame if recorder is not None else None)
    successes = sum(r.success for r in results)
    report = {
        "suite": run["suite"], "task_id": run["task_id"], "episodes": episodes, "first_state": first_state,
        "successes": successes,
        "success_rate": successes / episodes, "seed": seed, "max_steps": config.eval.max_steps,
        "render_profile": run["render_profile"], "eval_seconds": time.perf_counter() - start,
        "results": [r.to_dict() for r in results], **provenance(),
    }
    write_text(out, json.dumps(report, indent=2) + "\n")
    return {**report, "file": str(out)}
