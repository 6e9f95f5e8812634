"""The lifelong protocol (LIBERO's): tasks in order, each trained, evaluated, checkpointed.

For task k of M: the algorithm's set-up → ``epochs`` epochs on the task's cached features,
evaluating the current task after epoch 1, every ``eval.every`` epochs and after the last
(``eval.select="libero"``: also at epoch 0, and reload the best of these) → the algorithm's
wrap-up → checkpoint → evaluate every task seen so far (row k of the success matrix).

An evaluation that would repeat an earlier one exactly — the same policy fingerprint for the
task (a T2S task after later tasks were learnt; a task's final evaluation, which repeats its
last, or by LIBERO's rule its best, evaluated epoch), the same settings and seeds — is copied from it, marked as such
(``eval.reuse_identical``, on by default; off with ``--set eval.reuse_identical=false``).

``RUN/results.json`` is rewritten atomically after every evaluation. The checkpoint
``RUN/checkpoints/task_<k>.pt`` is written as soon as task k is trained, before its row is
evaluated (results.json then counts it in ``trained_tasks``), and task k counts as finished
once its row is complete; so ``resume`` restarts either at a task boundary or inside a row,
with the row's remaining evaluations, in both cases with exactly the state an uninterrupted
run had there — a long row cut short costs neither its training nor its finished
evaluations. Every random draw derives from (seed, task[, epoch, evaluated task]), never from
how many draws came before, so a resumed run repeats the uninterrupted one.
"""

from __future__ import annotations

import hashlib
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from t2s import T2SError
from t2s.data.dataset import WindowDataset
from t2s.data.features import TaskFeatures
from t2s.files import atomic_path
from t2s.lifelong.algorithms import Algorithm, algorithm_class
from t2s.lifelong.config import RunConfig
from t2s.lifelong.results import RESULTS_FILE, Evaluation, RunResults
from t2s.lifelong.single_task import find_task_features
from t2s.lifelong.trainer import EpochStats, train_task
from t2s.provenance import provenance
from t2s.seeding import derived_seed, task_batch_rng, task_torch_seed
from t2s.threads import torch_threads

CHECKPOINTS = "checkpoints"
VIDEOS = "videos"
RESUMED_ROW = "(trained before the run stopped: the rest of its row)"


@dataclass(frozen=True)
class RunRequest:
    suite: str
    algo: str
    task_ids: list[int]
    data: Path
    out: Path
    config: RunConfig
    algo_options: dict[str, Any] = field(default_factory=dict)
    video: bool = False  # one MP4 per evaluation episode under RUN/videos (t2s.envs.video)


@dataclass
class Events:
    """What the runner reports while it works (the CLI draws progress from these)."""

    task_started: Callable[[int, int, str], None] = lambda k, m, instruction: None
    epoch_done: Callable[[int, EpochStats], None] = lambda k, stats: None
    evaluated: Callable[[Evaluation], None] = lambda e: None
    warned: Callable[[str], None] = lambda message: None


def eval_epochs(config: RunConfig) -> set[int]:
    """After epoch 1, every ``every`` epochs and after the last; LIBERO's selection adds epoch 0."""
    epochs = config.train.epochs
    first = {0} if config.eval.select == "libero" else set()
    return {*first, 1, epochs, *range(config.eval.every, epochs + 1, config.eval.every)}


def checkpoint_path(out: Path, k: int) -> Path:
    return Path(out) / CHECKPOINTS / f"task_{k}.pt"


def start_run(req: RunRequest, events: Events = Events()) -> RunResults:
    """A new run in ``req.out``; refuses a directory that already holds one."""
    if (Path(req.out) / RESULTS_FILE).exists():
        raise T2SError(f"{req.out} already holds a run; continue it with `t2s run --resume {req.out}` "
                       "or choose another --out")
    algo = algorithm_class(req.algo)
    algo(req.config, len(req.task_ids), **req.algo_options)  # bad options fail now
    features = _task_features(req.suite, req.task_ids, req.data, req.config)
    results = RunResults(
        suite=req.suite, algo=req.algo, task_ids=list(req.task_ids),
        instructions=[features[k].instruction for k in range(len(req.task_ids))],
        config=req.config.to_dict(), seed=req.config.seed, provenance=provenance(),
        data=str(Path(req.data).resolve()), algo_options=dict(req.algo_options), joint=algo.joint,
    )
    return _continue(Path(req.out), results, features, events, req.video)


def resume_run(out: Path, events: Events = Events(), video: bool = False,
               expected: RunConfig | None = None) -> RunResults:
    """Continue the run in ``out`` from its last finished task.

    ``expected``: the config the caller would start this run with; a run begun with other
    settings is refused rather than silently continued with its own.
    """
    results = RunResults.load(out)
    config = RunConfig.from_dict(results.config)
    changed = expected.differences(config) if expected is not None else []
    if changed:
        raise T2SError(f"{out} holds a run started with other settings ({'; '.join(changed)}, requested → stored); "
                       f"continue it as it is with `t2s run --resume {out}`, or give another --out")
    # The code that runs the rest may not be the code that began it: keep each resume's commit.
    results.provenance.setdefault("resumed", []).append(
        {"at_task": results.finished_tasks, "git_commit": provenance()["git_commit"]})
    features = _task_features(results.suite, results.task_ids, Path(results.data), config)
    return _continue(Path(out), results, features, events, video)


def step_cap_warnings(features: dict[int, TaskFeatures], max_steps: int) -> list[str]:
    """Tasks whose own demos run past the evaluation cap: their failures may be for want of time."""
    return [f"task {k + 1} ({f.instruction!r}): its demos take up to {max(f.lengths)} steps "
            f"(mean {np.mean(f.lengths):.0f}), more than eval.max_steps={max_steps}, so its evaluations can "
            f"fail for want of time; LIBERO caps at 600 (--set eval.max_steps=600)"
            for k, f in features.items() if max(f.lengths) > max_steps]


def _task_features(suite: str, task_ids: list[int], data: Path, config: RunConfig) -> dict[int, TaskFeatures]:
    features = {k: find_task_features(data, suite, t, config.policy.visual) for k, t in enumerate(task_ids)}
    profiles = {f.render_profile for f in features.values()}
    if len(profiles) > 1:
        raise T2SError(f"the demos of these tasks were rendered with different profiles {sorted(profiles)}; "
                       "one run evaluates with one render profile: regenerate them with one --render-profile")
    return features


def _continue(out: Path, results: RunResults, features: dict[int, TaskFeatures], events: Events,
              video: bool) -> RunResults:
    config = RunConfig.from_dict(results.config)
    results.config = config.to_dict()  # settings added since the run began, at their defaults
    results.warnings = step_cap_warnings(features, config.eval.max_steps)
    for message in results.warnings:
        events.warned(message)
    results.save(out)  # a new run's first file; a resumed one gains what newer code records (warnings, commit)
    algo = algorithm_class(results.algo)(config, len(results.task_ids), **results.algo_options)
    algo.features = features
    # Runs from before trained_tasks existed count only finished tasks.
    trained = results.trained_tasks = max(results.trained_tasks, results.finished_tasks)
    if trained:
        algo.load_state_dict(_load_checkpoint(checkpoint_path(out, trained - 1)))
    # A task cut short while training is trained again, from its start.
    results.evaluations = [e for e in results.evaluations if e.after_task < trained]
    results.train = results.train[:trained]
    evaluator = Evaluator(results, features, config, out / VIDEOS if video else None)
    # The algorithms' own hooks (EWC's Fisher, PackNet's pruning, a user's) run torch outside
    # the trainer too: pin the whole run, not only the training loop.
    try:
        with torch_threads(config.train.threads):
            if algo.joint:
                _learn_jointly(algo, results, features, config, evaluator, out, events)
            else:
                k = results.finished_tasks
                if trained > k:
                    events.task_started(k, len(results.task_ids), f"{features[k].instruction} {RESUMED_ROW}")
                    _evaluate_row(k, _row(k), algo, results, evaluator, out, events)
                for k in range(results.finished_tasks, len(results.task_ids)):
                    _learn_task(k, algo, results, features, config, evaluator, out, events)
    finally:
        evaluator.close()
    return results


def _learn_jointly(algo: Algorithm, results: RunResults, features: dict[int, TaskFeatures],
                   config: RunConfig, evaluator: Evaluator, out: Path, events: Events) -> None:
    """Multitask: one training stage on every task's windows, then every task evaluated."""
    last = len(results.task_ids) - 1
    row = list(range(last + 1))
    if results.trained_tasks == last + 1:
        if results.finished_tasks < last + 1:
            events.task_started(0, 1, f"all {last + 1} tasks at once {RESUMED_ROW}")
        _evaluate_row(last, row, algo, results, evaluator, out, events)
        return
    events.task_started(0, 1, f"all {last + 1} tasks at once")
    torch.manual_seed(task_torch_seed(config.seed, 0))
    algo.policy.fit_proprio_normalisation(np.concatenate([f.proprio for f in features.values()]))
    everything = WindowDataset(features, config.policy.history, config.policy.chunk)
    stats = train_task(algo.policy, 0, everything, config.train, task_batch_rng(config.seed, 0),
                       lambda s: events.epoch_done(0, s))
    _finish_stage(last, row, [stats], algo, results, evaluator, out, events)


def _finish_stage(k: int, evaluate: list[int], stats: list, algo: Algorithm, results: RunResults,
                  evaluator: Evaluator, out: Path, events: Events) -> None:
    """Checkpoint the trained stage, then evaluate row k (the checkpoint first: see the module doc)."""
    with atomic_path(checkpoint_path(out, k)) as tmp:
        torch.save(algo.state_dict(), tmp)
    results.train.extend([vars(s) for s in run] for run in stats)
    results.trained_tasks = k + 1
    results.save(out)
    _evaluate_row(k, evaluate, algo, results, evaluator, out, events)


def _row(k: int) -> list[int]:
    """The tasks of row k in evaluation order: k first, while its envs are still up."""
    return [k, *range(k)]


def _evaluate_row(k: int, evaluate: list[int], algo: Algorithm, results: RunResults, evaluator: Evaluator,
                  out: Path, events: Events) -> None:
    """The evaluations of row k not yet stored, then stage k counts as finished."""
    done = {e.task for e in results.evaluations if e.after_task == k and e.epoch is None}
    for j in evaluate:
        if j in done:
            continue
        evaluation = evaluator.run(algo, after_task=k, epoch=None, task=j)
        results.evaluations.append(evaluation)
        results.save(out)
        events.evaluated(evaluation)
    results.extra = algo.report()
    results.finished_tasks = k + 1
    results.save(out)


def _learn_task(k: int, algo: Algorithm, results: RunResults, features: dict[int, TaskFeatures],
                config: RunConfig, evaluator: Evaluator, out: Path, events: Events) -> None:
    events.task_started(k, len(results.task_ids), features[k].instruction)
    torch.manual_seed(task_torch_seed(config.seed, k))
    if k == 0:
        algo.policy.fit_proprio_normalisation(features[0].proprio)
    algo.start_task(k, features[k])
    current = WindowDataset({k: features[k]}, config.policy.history, config.policy.chunk)
    best: dict[str, Any] = {"rate": -1.0, "state": None}
    when = eval_epochs(config)

    def evaluate(epoch: int) -> None:
        evaluation = evaluator.run(algo, after_task=k, epoch=epoch, task=k)
        results.evaluations.append(evaluation)
        results.save(out)
        events.evaluated(evaluation)
        if config.eval.select == "libero" and evaluation.rate > best["rate"]:  # strictly better only
            best.update(rate=evaluation.rate, state=algo.snapshot())

    def after_epoch(stats: EpochStats) -> None:
        events.epoch_done(k, stats)
        if stats.epoch in when:
            evaluate(stats.epoch)

    if 0 in when:
        evaluate(0)
    stats = train_task(algo.policy, k, algo.training_data(k, current), config.train,
                       task_batch_rng(config.seed, k), after_epoch, algo.extra_loss(k),
                       algo.after_step)
    if best["state"] is not None:
        algo.restore(best["state"])
    algo.end_task(k, current)
    _finish_stage(k, _row(k), [stats], algo, results, evaluator, out, events)


def _load_checkpoint(path: Path) -> dict[str, Any]:
    if not path.is_file():
        raise T2SError(f"{path} is missing: the run cannot resume without the last finished task's checkpoint")
    try:
        return torch.load(path, map_location="cpu", weights_only=False)
    except Exception as err:  # truncation, foreign pickles
        raise T2SError(f"cannot read {path} ({err}); delete the run or restore the file") from None


class Evaluator:
    """Evaluations of a run: one env pool at a time (the task being evaluated).

    ``video``: a folder that gets one MP4 per episode, grouped by evaluation:
    ``after03/task01-final/ep000-fail.mp4`` (row 3 of the success matrix) or
    ``after03/task03-epoch020/…`` (task 3 while it trains).
    """

    def __init__(self, results: RunResults, features: dict[int, TaskFeatures], config: RunConfig,
                 video: Path | None = None) -> None:
        self.results, self.features, self.config, self.video = results, features, config, video
        self.pool = None

    def run(self, algo: Algorithm, after_task: int, epoch: int | None, task: int) -> Evaluation:
        identity = self.identity(algo, after_task, epoch, task)
        earlier = self._identical(identity)
        if earlier is not None:
            source = earlier.reused_from or {"after_task": earlier.after_task, "epoch": earlier.epoch}
            return replace(earlier, after_task=after_task, epoch=epoch, seconds=0.0, reused_from=source)
        return self._roll_out(algo, after_task, epoch, task, identity)

    def identity(self, algo: Algorithm, after_task: int, epoch: int | None, task: int) -> str:
        """A hash of what an evaluation's episodes depend on: the policy as task ``task`` acts
        (``Algorithm.fingerprint``), the task, the settings, and the sampling seed if the head samples."""
        e = self.config.eval
        parts = [algo.fingerprint(task), task, self.results.task_ids[task], self.results.suite,
                 e.episodes, e.max_steps, e.greedy, self.config.seed]
        if algo.policy.head.samples(e.greedy):
            parts.append(self._sampling_seed(after_task, epoch, task))
        return hashlib.sha256(repr(parts).encode()).hexdigest()

    def _identical(self, identity: str) -> Evaluation | None:
        if not self.config.eval.reuse_identical or self.video is not None:
            return None
        return next((e for e in self.results.evaluations if e.fingerprint == identity), None)

    def _sampling_seed(self, after_task: int, epoch: int | None, task: int) -> int:
        return derived_seed(self.config.seed, after_task, epoch or 0, task)

    def _roll_out(self, algo: Algorithm, after_task: int, epoch: int | None, task: int, identity: str) -> Evaluation:
        from t2s.envs.rollout import PolicyActor
        from t2s.envs.suites import evaluation_init_states
        from t2s.envs.video import VideoRecorder

        task_id = self.results.task_ids[task]
        pool = self._pool(task_id)
        states = evaluation_init_states(self.results.suite, task_id)
        episodes = min(self.config.eval.episodes, len(states))
        actor = PolicyActor(algo.policy, algo.policy_task(task), self.features[task].language,
                            greedy=self.config.eval.greedy, threads=self.config.eval.threads,
                            seed=self._sampling_seed(after_task, epoch, task))  # never training's stream
        stage = "final" if epoch is None else f"epoch{epoch:03d}"
        recorder = VideoRecorder(self.video / f"after{after_task:02d}" / f"task{task:02d}-{stage}") if self.video else None
        start = time.perf_counter()
        with algo.evaluating(task), actor:  # the actor gathers the tokens as evaluation sees them
            episode_results = pool.evaluate(actor, states, range(episodes), self.config.eval.max_steps,
                                            self.config.seed, recorder.finish if recorder else None,
                                            recorder.frame if recorder else None)
        return Evaluation(
            after_task=after_task, epoch=epoch, task=task, episodes=episodes,
            successes=sum(r.success for r in episode_results),
            episode_results=[r.to_dict() for r in episode_results],
            seconds=time.perf_counter() - start, fingerprint=identity,
        )

    def _pool(self, task_id: int):
        from t2s.envs.rollout import EnvPool, EnvSpec

        f = next(f for f in self.features.values() if f.task_id == task_id)
        spec = EnvSpec(self.results.suite, task_id, f.meta["image_size"][0], f.render_profile, self.config.policy.visual)
        if self.pool is None or self.pool.spec != spec:
            self.close()
            self.pool = EnvPool(spec, min(self.config.eval.workers, self.config.eval.episodes))
        return self.pool

    def close(self) -> None:
        if self.pool is not None:
            self.pool.close()
            self.pool = None
