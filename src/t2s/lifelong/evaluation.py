"""How a run's policy is evaluated: the ``Evaluator`` interface and its simulator implementation.

A lifelong run (``t2s.lifelong.runner.LifelongRun``) decides *what* to evaluate and when,
and whether an evaluation may be copied from an identical earlier one; an evaluator only
rolls a policy out and says what happened in each episode. Keeping the two apart lets a
test stand a cheap evaluator in for the simulator, and lets ``t2s eval`` roll out a trained
run's policy through exactly the code its own evaluations use.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Protocol

import numpy as np

from t2s.data.features import TaskFeatures
from t2s.lifelong.config import RunConfig

if TYPE_CHECKING:
    from t2s.envs.rollout import EnvPool, EpisodeResult
    from t2s.models.policy import Policy


@dataclass(frozen=True)
class EvalJob:
    """One evaluation: which task, which init states, which seeds, and a label for its files."""

    task: int  # position in the run's task order (what the policy is told)
    task_id: int  # the suite's task id (what the simulator builds)
    language: np.ndarray  # the task instruction's embedding
    first_state: int  # evaluation init states first_state .. first_state + episodes - 1
    episodes: int
    seed: int  # the episodes' reset seeds derive from it
    sampling_seed: int  # a sampling head's draws derive from it, never from training's stream
    label: str  # e.g. "after03/task01-final": where this evaluation's videos go


class Evaluator(Protocol):
    """Rolls a policy out; the run around it has already put the policy in its acting state."""

    #: False while every rollout must really happen (videos are recorded): nothing is copied then.
    may_copy: bool

    def evaluate(self, policy: Policy, job: EvalJob) -> tuple[list[EpisodeResult], float]:
        """The episodes' results and the seconds they took."""
        ...

    def close(self) -> None:
        ...


class RolloutEvaluator:
    """Closed-loop rollouts in the LIBERO simulator, one env pool at a time (the task being evaluated).

    The pool is kept while consecutive evaluations are of the same task (a task's epochs,
    then the first evaluation of its row). ``video``: a folder that gets one MP4 per episode
    under the job's label, e.g. ``after03/task01-final/ep000-fail.mp4``. ``on_episode``: called
    with each episode's result as it ends (a progress bar).
    """

    def __init__(self, suite: str, features: dict[int, TaskFeatures], config: RunConfig,
                 video: Path | None = None, workers: int | None = None,
                 on_episode: Callable[[EpisodeResult], None] | None = None) -> None:
        self.suite, self.features, self.config, self.video = suite, features, config, video
        self.workers = workers or config.eval.workers
        self.on_episode = on_episode
        self.may_copy = video is None
        self.pool: EnvPool | None = None

    def evaluate(self, policy: Policy, job: EvalJob) -> tuple[list[EpisodeResult], float]:
        from t2s.envs.rollout import PolicyActor
        from t2s.envs.suites import evaluation_init_states
        from t2s.envs.video import VideoRecorder

        states = evaluation_init_states(self.suite, job.task_id)
        episodes = range(job.first_state, min(job.first_state + job.episodes, len(states)))
        actor = PolicyActor(policy, job.task, job.language, greedy=self.config.eval.greedy,
                            threads=self.config.eval.threads, seed=job.sampling_seed)
        recorder = VideoRecorder(self.video / job.label) if self.video is not None else None

        def episode_done(result: EpisodeResult) -> None:
            if recorder is not None:
                recorder.finish(result)
            if self.on_episode is not None:
                self.on_episode(result)

        pool = self._pool(job.task_id, len(episodes))
        start = time.perf_counter()
        with actor:
            results = pool.evaluate(actor, states, episodes, self.config.eval.max_steps, job.seed, episode_done,
                                    recorder.frame if recorder else None)
        return results, time.perf_counter() - start

    def _pool(self, task_id: int, episodes: int) -> EnvPool:
        from t2s.envs.rollout import EnvPool, EnvSpec

        f = next(f for f in self.features.values() if f.task_id == task_id)
        spec = EnvSpec(self.suite, task_id, f.meta["image_size"][0], f.render_profile, self.config.policy.visual,
                       images=self.video is not None)  # the policy reads features; videos need the frames
        if self.pool is None or self.pool.spec != spec:
            self.close()
            self.pool = EnvPool(spec, min(self.workers, episodes), self.config.eval.backend)
        return self.pool

    def close(self) -> None:
        if self.pool is not None:
            self.pool.close()
            self.pool = None
