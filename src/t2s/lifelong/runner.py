"""A lifelong run (LIBERO's protocol): tasks in order, each trained, evaluated, checkpointed.

``LifelongRun`` owns one run directory — its algorithm, results, features and config — and
follows the algorithm's plan (``Algorithm.plan``: task by task, or multitask's one stage).
For a stage that trains task k: the algorithm's set-up → ``epochs`` epochs on the task's
cached features, evaluating it after epoch 1, every ``eval.every`` epochs and after the last
(``eval.select="libero"``: also at epoch 0, and reload the best of these) → the algorithm's
wrap-up → checkpoint → evaluate the stage's row (every task seen so far). The rollouts go
through an ``Evaluator`` (``t2s.lifelong.evaluation``): the simulator's by default.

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
evaluations. While task k trains, ``RUN/checkpoints/task_<k>.partial.pt`` keeps its last
epoch's weights and the training loop's state (at most every ``train.checkpoint_minutes``),
so a task cut short inside its epochs goes on from there, again as if never stopped; the
file goes once the task's checkpoint is written. Every other random draw derives from (seed,
task[, epoch, evaluated task]), never from how many draws came before, so a resumed run
repeats the uninterrupted one.
"""

from __future__ import annotations

import hashlib
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from t2s import T2SError
from t2s.data.dataset import WindowDataset
from t2s.data.features import TaskFeatures, VisualForm, load_features
from t2s.data.generate import dataset_spec
from t2s.files import atomic_path, directory_lock
from t2s.lifelong.algorithms import Algorithm, Stage, algorithm_class
from t2s.lifelong.config import RunConfig
from t2s.lifelong.evaluation import EvalJob, Evaluator, RolloutEvaluator
from t2s.lifelong.results import RESULTS_FILE, Evaluation, RunResults
from t2s.lifelong.trainer import EpochStats, TrainProgress, train_task
from t2s.provenance import provenance
from t2s.seeding import stream_rng, stream_seed
from t2s.threads import torch_threads

if TYPE_CHECKING:
    from t2s.envs.rollout import EpisodeResult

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

    def algorithm(self) -> Algorithm:
        """The algorithm asked for, built: an unknown name or a refused option fails here."""
        return algorithm_class(self.algo)(self.config, len(self.task_ids), **self.algo_options)


@dataclass
class Events:
    """What a run reports while it works (the CLI draws progress from these)."""

    task_started: Callable[[int, int, str], None] = lambda k, m, instruction: None
    epoch_done: Callable[[int, EpochStats], None] = lambda k, stats: None
    evaluated: Callable[[Evaluation], None] = lambda e: None
    warned: Callable[[str], None] = lambda message: None


def eval_epochs(config: RunConfig) -> set[int]:
    """After epoch 1, every ``every`` epochs and after the last (``every`` 0: the last only);
    LIBERO's selection adds epoch 0."""
    epochs, every = config.train.epochs, config.eval.every
    first = {0} if config.eval.select == "libero" else set()
    return {*first, epochs} if every == 0 else {*first, 1, epochs, *range(every, epochs + 1, every)}


def checkpoint_path(out: Path, k: int) -> Path:
    return Path(out) / CHECKPOINTS / f"task_{k}.pt"


def partial_path(out: Path, k: int) -> Path:
    """Task k's training so far, while it trains (the module doc)."""
    return Path(out) / CHECKPOINTS / f"task_{k}.partial.pt"


def saved_progress(out: Path, tasks: int) -> tuple[int, TrainProgress] | None:
    """(task index, its training so far: epochs saved, their seconds) of the task training or
    cut short in run ``out`` of ``tasks`` tasks; None while none is saved (or the one there
    cannot be read)."""
    for k in range(tasks):
        path = partial_path(out, k)
        if not path.is_file():
            continue
        try:
            progress = TrainProgress.from_dict(torch.load(path, map_location="cpu", weights_only=False)["progress"])
        except Exception:  # being written, or truncated: the run itself warns when it reads it
            continue
        return k, progress
    return None


def find_task_features(data: Path, suite: str, task_id: int, vision_form: VisualForm, views: int = 0) -> TaskFeatures:
    """The cached features of (suite, task) among the demo files under ``data``."""
    found = [f for f in load_features(data, vision_form=vision_form, views=views)
             if (f.suite, f.task_id) == (suite, task_id)]
    if not found:
        raise T2SError(f"{data} holds no demos of {suite} task {task_id}; generate them with "
                       f"`t2s demos generate --suite {suite} --tasks {task_id} --out {data}`")
    return found[0]


def step_cap_warnings(features: dict[int, TaskFeatures], max_steps: int) -> list[str]:
    """Tasks whose own demos run past the evaluation cap: their failures may be for want of time."""
    return [f"task {k + 1} ({f.instruction!r}): its demos take up to {max(f.lengths)} steps "
            f"(mean {np.mean(f.lengths):.0f}), more than eval.max_steps={max_steps}, so its evaluations can "
            f"fail for want of time; LIBERO caps at 600 (--set eval.max_steps=600)"
            for k, f in features.items() if max(f.lengths) > max_steps]


class LifelongRun:
    """One run directory at work: its algorithm, results, features, config and evaluator.

    Make one with :meth:`start` (a new directory) or :meth:`open` (an existing one), then
    :meth:`run` it to the end; ``t2s train`` calls :meth:`train_first_stage` instead, and
    ``t2s eval`` :meth:`roll_out`.
    """

    def __init__(self, out: Path, results: RunResults, features: dict[int, TaskFeatures],
                 events: Events | None = None, evaluator: Evaluator | None = None, video: bool = False) -> None:
        self.out, self.results, self.features = Path(out), results, features
        self.events = events or Events()
        self.config = RunConfig.from_dict(results.config)
        self.algo = algorithm_class(results.algo)(self.config, len(results.task_ids), **results.options_ran)
        self.algo.features = features
        self.plan: list[Stage] = self.algo.plan(len(results.task_ids))
        self.evaluator = evaluator or RolloutEvaluator(results.suite, features, self.config,
                                                       self.out / VIDEOS if video else None)
        self._resumed = False
        self._partial: dict[str, Any] | None = None  # the next stage's training state, if it was cut short

    # -- making one ----------------------------------------------------------------------
    @classmethod
    def start(cls, req: RunRequest, events: Events | None = None, evaluator: Evaluator | None = None) -> LifelongRun:
        """A new run in ``req.out``; refuses a directory that already holds one."""
        if (Path(req.out) / RESULTS_FILE).exists():
            raise T2SError(f"{req.out} already holds a run; continue it with `t2s run --resume {req.out}` "
                           "or choose another --out")
        algo = req.algorithm()  # bad options fail now
        features = _task_features(req.suite, req.task_ids, req.data, req.config)
        plan = algo.plan(len(req.task_ids))
        results = RunResults(
            suite=req.suite, algo=req.algo, task_ids=list(req.task_ids),
            instructions=[features[k].instruction for k in range(len(req.task_ids))],
            config=algo.config.to_dict(), seed=req.config.seed, provenance=provenance(),
            data=str(Path(req.data).resolve()), data_spec=dataset_spec(req.data),
            algo_options=dict(req.algo_options), algo_settings=dict(algo.options),
            features=[{"path": str(Path(f.path).resolve()), "key": f.meta["key"],
                       "source_sha256": f.meta["source_sha256"],
                       "source_content_sha256": f.meta.get("source_content_sha256")}  # None: a cache from before
                      for f in features.values()],
            joint=len(plan) == 1 and len(plan[0].trains) > 1, stages=[list(stage.trains) for stage in plan],
        )
        return cls(req.out, results, features, events, evaluator, req.video)

    @classmethod
    def open(cls, out: Path, events: Events | None = None, video: bool = False, evaluator: Evaluator | None = None,
             expected: RunRequest | None = None) -> LifelongRun:
        """The run in ``out``, to continue from where it stopped.

        ``expected``: what the caller would start this run with; a run begun with other
        settings is refused rather than silently continued with its own.
        """
        results = RunResults.load(out)
        if expected is not None:
            changed = request_differences(expected, results)
            if changed:
                raise T2SError(f"{out} holds a run started with other settings ({'; '.join(changed)}, "
                               f"requested → stored); continue it as it is with `t2s run --resume {out}`, "
                               "or give another --out")
        config = RunConfig.from_dict(results.config)
        features = _task_features(results.suite, results.task_ids, Path(results.data), config)
        _refuse_other_demos(out, results, features)
        run = cls(out, results, features, events, evaluator, video)
        run._resumed = True
        return run

    @classmethod
    def start_or_continue(cls, req: RunRequest, events: Events | None = None) -> LifelongRun:
        """``req``'s run: continued if ``req.out`` holds it already (refused if with other settings)."""
        if (Path(req.out) / RESULTS_FILE).exists():
            return cls.open(req.out, events, req.video, expected=req)
        return cls.start(req, events)

    # -- running it ----------------------------------------------------------------------
    def run(self) -> RunResults:
        """Every stage of the plan not finished yet: trained (unless it was), then its row evaluated."""
        # The algorithms' own hooks (EWC's Fisher, PackNet's pruning, a user's) run torch outside
        # the trainer too: pin the whole run, not only the training loop.
        try:
            with directory_lock(self.out, "t2s run"), torch_threads(self.config.train.threads):
                self._prepare()
                for s, stage in enumerate(self.plan):
                    if stage.row < self.results.finished_tasks:
                        continue
                    if stage.row < self.results.trained_tasks:
                        self.events.task_started(s, len(self.plan), f"{self._describe(stage)} {RESUMED_ROW}")
                    else:
                        self.events.task_started(s, len(self.plan), self._describe(stage) + self._resumed_epochs())
                        self._train(s, stage, evaluate=True)
                    self._evaluate_row(stage)
        finally:
            self.evaluator.close()
        return self.results

    def train_first_stage(self) -> RunResults:
        """Train the plan's first stage and checkpoint it, evaluating nothing (``t2s train``).

        The weights are those of the full run (evaluations draw from no training stream);
        ``t2s run --resume`` on the directory then evaluates its row.
        """
        with directory_lock(self.out, "t2s train"), torch_threads(self.config.train.threads):
            self._prepare()
            if not self.results.trained_tasks:
                self.events.task_started(0, len(self.plan), self._describe(self.plan[0]))
                self._train(0, self.plan[0], evaluate=False)
        return self.results

    def roll_out(self, task: int, first_state: int = 0, episodes: int | None = None,
                 seed: int | None = None) -> tuple[list[EpisodeResult], float]:
        """The trained policy (after the last trained stage) evaluated on ``task`` from init
        states first_state.. with the seeds the run's own final evaluation of it uses (``seed``:
        another run seed in their place). For ``t2s eval``: stores nothing, and its videos go
        straight into the evaluator's folder."""
        self._load_trained()
        job = replace(self._job(self.results.trained_tasks - 1, None, task, first_state, episodes, seed), label="")
        try:
            with self.algo.evaluating(task):
                return self.evaluator.evaluate(self.algo.policy, job)
        finally:
            self.evaluator.close()

    # -- the protocol --------------------------------------------------------------------
    def _prepare(self) -> None:
        """Resolve what the stored results lack, record this invocation, load the last checkpoint."""
        results = self.results
        results.config = self.config.to_dict()  # settings added since the run began, at their defaults
        if self._resumed:  # the code that runs the rest may not be the code that began it
            results.provenance.setdefault("resumed", []).append(
                {"at_task": results.finished_tasks, "git_commit": provenance()["git_commit"]})
        results.warnings = step_cap_warnings(self.features, self.config.eval.max_steps)
        for message in results.warnings:
            self.events.warned(message)
        results.save(self.out)  # a new run's first file; a resumed one gains what newer code records
        self._load_trained()
        self._load_cut_short()
        for stage in self.plan:  # left by a stage cut short right after its checkpoint was written
            if stage.row < results.trained_tasks:
                partial_path(self.out, stage.row).unlink(missing_ok=True)

    def _load_trained(self) -> None:
        """The state after the last trained stage."""
        results = self.results
        # Runs from before trained_tasks existed count only finished tasks.
        trained = results.trained_tasks = max(results.trained_tasks, results.finished_tasks)
        if trained:
            self.algo.load_state_dict(_load_checkpoint(checkpoint_path(self.out, trained - 1)))

    def _load_cut_short(self) -> None:
        """The next stage's saved epoch if it was cut short while training: its evaluations
        after that epoch are dropped, as are those of a stage cut short before saving one."""
        results, trained = self.results, self.results.trained_tasks
        stage = next((s for s, st in enumerate(self.plan) if st.row >= trained), None)
        self._partial = None if stage is None else self._load_partial(stage)
        row = -1 if stage is None or self._partial is None else self.plan[stage].row
        done = -1 if self._partial is None else self._partial["progress"].last_epoch
        results.evaluations = [e for e in results.evaluations if e.after_task < trained
                               or (e.after_task == row and e.epoch is not None and e.epoch <= done)]
        results.train = results.train[:sum(stage.row < trained for stage in self.plan)]

    def _load_partial(self, stage: int) -> dict[str, Any] | None:
        """The training state stage ``stage`` saved before it was cut short, if any (one that
        cannot be read is set aside with a warning: the stage trains from its start)."""
        row = self.plan[stage].row
        path = partial_path(self.out, row)
        if not path.is_file():
            return None
        try:
            state = torch.load(path, map_location="cpu", weights_only=False)
            if state["stage"] != stage:
                raise ValueError(f"it is stage {state['stage']}'s, not stage {stage}'s")
            state["progress"] = TrainProgress.from_dict(state["progress"])
        except Exception as err:  # truncation, foreign pickles, another layout
            self.events.warned(f"cannot read {path} ({err}): task {row + 1} trains again from its start")
            return None
        return state

    def _resumed_epochs(self) -> str:
        if self._partial is None:
            return ""
        return f" (goes on after epoch {self._partial['progress'].last_epoch}, where it was cut short)"

    def _describe(self, stage: Stage) -> str:
        if len(stage.trains) == 1:
            return self.features[stage.row].instruction
        return f"all {len(stage.trains)} tasks at once"

    def _train(self, s: int, stage: Stage, evaluate: bool) -> None:
        """Train stage s (from its last saved epoch, if it was cut short inside them), then
        checkpoint it (before its row is evaluated: see the module doc).

        A stage of one task evaluates that task while it trains; a joint stage (multitask)
        has no current task to follow and trains as task ``stage.row``.
        """
        k, algo, config = stage.row, self.algo, self.config
        torch.manual_seed(stream_seed(config.seed, "train.torch", s))
        if s == 0:
            algo.policy.fit_proprio_normalisation(np.concatenate([self.features[t].proprio for t in stage.trains]))
        for t in stage.trains:
            algo.start_task(t, self.features[t])
        data = WindowDataset({t: self.features[t] for t in stage.trains}, config.policy.history, config.policy.chunk,
                             views=config.train.feature_views)
        when = eval_epochs(config) if evaluate and len(stage.trains) == 1 else set()
        best: list[tuple[float, dict]] = []  # LIBERO's rule: the strictly best evaluation's weights
        partial, self._partial = self._partial, None
        if partial is not None:
            algo.restore(partial["weights"])
            algo.load_training_state(partial["algorithm"])
            best = partial["best"]

        def evaluate_epoch(epoch: int) -> None:
            evaluation = self._record(self._evaluate(k, epoch, k))
            if config.eval.select == "libero" and (not best or evaluation.rate > best[0][0]):
                best[:] = [(evaluation.rate, algo.snapshot())]

        def after_epoch(stats: EpochStats) -> None:
            self.events.epoch_done(s, stats)
            if stats.epoch in when:
                evaluate_epoch(stats.epoch)

        saved = time.monotonic()

        def checkpoint(progress: TrainProgress) -> None:
            nonlocal saved
            if time.monotonic() - saved < 60 * config.train.checkpoint_minutes:
                return
            with atomic_path(partial_path(self.out, k)) as tmp:
                torch.save({"stage": s, "progress": progress.to_dict(), "weights": algo.snapshot(), "best": best,
                            "algorithm": algo.training_state()}, tmp)
            saved = time.monotonic()

        if 0 in when and partial is None:
            evaluate_epoch(0)
        stats = train_task(algo.policy, k, data, config.train, stream_rng(config.seed, "train.batches", s), after_epoch,
                           algo.step_loss(k), algo.after_step, checkpoint=checkpoint,
                           resume=partial["progress"] if partial else None)
        if best:
            algo.restore(best[0][1])
        algo.epoch_done = lambda epoch: self.events.epoch_done(s, epoch)
        for t in stage.trains:
            stats += algo.end_task(t, data) or []
        with atomic_path(checkpoint_path(self.out, k)) as tmp:
            torch.save(algo.state_dict(), tmp)
        self.results.train.append([vars(epoch) for epoch in stats])
        self.results.trained_tasks = k + 1
        self.results.save(self.out)
        partial_path(self.out, k).unlink(missing_ok=True)

    def _evaluate_row(self, stage: Stage) -> None:
        """The evaluations of the stage's row not yet stored, then the stage counts as finished."""
        k = stage.row
        done = {e.task for e in self.results.evaluations if e.after_task == k and e.epoch is None}
        for j in stage.evaluates:
            if j not in done:
                self._record(self._evaluate(k, None, j))
        self.results.extra = self.algo.report()
        self.results.finished_tasks = k + 1
        self.results.save(self.out)

    def _record(self, evaluation: Evaluation) -> Evaluation:
        self.results.evaluations.append(evaluation)
        self.results.save(self.out)
        self.events.evaluated(evaluation)
        return evaluation

    # -- one evaluation ------------------------------------------------------------------
    def _evaluate(self, after_task: int, epoch: int | None, task: int) -> Evaluation:
        """Task ``task``'s evaluation at this point: rolled out, or copied from an identical one."""
        identity = self.identity(after_task, epoch, task)
        earlier = self._identical(identity)
        if earlier is not None:
            source = earlier.reused_from or {"after_task": earlier.after_task, "epoch": earlier.epoch}
            return replace(earlier, after_task=after_task, epoch=epoch, seconds=0.0, reused_from=source)
        with self.algo.evaluating(task):
            episodes, seconds = self.evaluator.evaluate(self.algo.policy, self._job(after_task, epoch, task))
        return Evaluation(
            after_task=after_task, epoch=epoch, task=task, episodes=len(episodes),
            successes=sum(r.success for r in episodes), episode_results=[r.to_dict() for r in episodes],
            seconds=seconds, fingerprint=identity,
        )

    def _job(self, after_task: int, epoch: int | None, task: int, first_state: int | None = None,
             episodes: int | None = None, seed: int | None = None) -> EvalJob:
        seed = self.config.seed if seed is None else seed
        first_state = self.config.eval.first_state if first_state is None else first_state
        stage = "final" if epoch is None else f"epoch{epoch:03d}"
        return EvalJob(
            task=task, task_id=self.results.task_ids[task], language=self.features[task].language,
            first_state=first_state, episodes=episodes or self.config.eval.episodes, seed=seed,
            sampling_seed=_sampling_seed(seed, after_task, epoch, task),
            label=f"after{after_task:02d}/task{task:02d}-{stage}",
        )

    def identity(self, after_task: int, epoch: int | None, task: int) -> str:
        """A hash of what an evaluation's episodes depend on: the policy as task ``task`` acts
        (``Algorithm.fingerprint``), the task, the settings, and the sampling seed if the policy samples."""
        e = self.config.eval
        parts = [self.algo.fingerprint(task), task, self.results.task_ids[task], self.results.suite,
                 e.episodes, e.max_steps, e.greedy, self.config.seed]
        if self.algo.policy.samples(e.greedy):
            parts.append(_sampling_seed(self.config.seed, after_task, epoch, task))
        if e.first_state:  # absent from older runs' fingerprints, which all started at state 0
            parts.append(("first_state", e.first_state))
        return hashlib.sha256(repr(parts).encode()).hexdigest()

    def _identical(self, identity: str) -> Evaluation | None:
        if not self.config.eval.reuse_identical or not self.evaluator.may_copy:
            return None
        return next((e for e in self.results.evaluations if e.fingerprint == identity), None)


def _sampling_seed(seed: int, after_task: int, epoch: int | None, task: int) -> int:
    """A sampling head's stream for one evaluation; a row's evaluation (epoch None) is apart
    from every in-training one, epoch 0 included."""
    return stream_seed(seed, "eval.sampling", after_task, 0 if epoch is None else epoch + 1, task)


def request_differences(req: RunRequest, results: RunResults) -> list[str]:
    """``what: requested → stored`` for every way the stored run differs from ``req``."""
    stored = RunConfig.from_dict(results.config)
    algo = req.algorithm()
    changed = [f"{name}: {mine!r} → {theirs!r}" for name, mine, theirs in (
        ("suite", req.suite, results.suite), ("algo", req.algo, results.algo),
        ("tasks", list(req.task_ids), results.task_ids), ("algo options", dict(req.algo_options), results.algo_options),
    ) if mine != theirs]
    if not changed and results.algo_settings and algo.options != results.algo_settings:  # a default changed since
        changed.append(f"algo settings (defaults filled in): {algo.options!r} → {results.algo_settings!r}")
    return changed + algo.config.differences(stored, unread=algo.unread)


def _task_features(suite: str, task_ids: list[int], data: Path, config: RunConfig) -> dict[int, TaskFeatures]:
    features = {k: find_task_features(data, suite, t, config.policy.visual, config.train.feature_views)
                .with_proprio(config.policy.proprio) for k, t in enumerate(task_ids)}
    profiles = {f.render_profile for f in features.values()}
    if len(profiles) > 1:
        raise T2SError(f"the demos of these tasks were rendered with different profiles {sorted(profiles)}; "
                       "one run evaluates with one render profile: regenerate them with one --render-profile")
    return features


def _refuse_other_demos(out: Path, results: RunResults, features: dict[int, TaskFeatures]) -> None:
    """A run continues only on the demos it began with.

    The data directory is found again by its path, and demos made again there (another
    processor, another commit of the generator, another seed) can differ in content: the
    rest of the run would then learn and be evaluated on other demos than its first tasks
    were, and its numbers would mix two datasets. Demos made again with the same content
    pass (``DemoFile.content_sha256`` ignores paths and provenance).
    """
    for k, stored in enumerate(results.features):
        began, found = stored.get("source_content_sha256"), features[k].meta.get("source_content_sha256")
        if began and found and began != found:  # None: a run or cache from before content hashes
            raise T2SError(
                f"{out} was started on demos of task {k + 1} ({features[k].instruction!r}) whose content differs from "
                f"those now under {results.data} (content sha256 {began[:12]}… then, {found[:12]}… now): "
                "the demos were made again or changed. Restore the demos the run began with, or start the "
                "run again on these with another --out")


def _load_checkpoint(path: Path) -> dict[str, Any]:
    if not path.is_file():
        raise T2SError(f"{path} is missing: the run cannot resume without the last finished task's checkpoint")
    try:
        return torch.load(path, map_location="cpu", weights_only=False)
    except Exception as err:  # truncation, foreign pickles
        raise T2SError(f"cannot read {path} ({err}); delete the run or restore the file") from None
