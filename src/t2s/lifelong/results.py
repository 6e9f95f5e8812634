"""``RUN/results.json``: every evaluation of a lifelong run, and the matrices read off it.

One file per run, rewritten atomically after each evaluation, holds the run's identity
(suite, algorithm, task order, instructions), its full resolved config, seed, versions and
commit, per-task training statistics, and every evaluation ever made:

    {"after_task": i, "epoch": e, "task": j, "episodes": n, "successes": s, "episode_results": [...]}

``after_task`` and ``task`` are positions in the run's task order (0-based); ``epoch`` is
the epoch an in-training evaluation of the current task followed, or ``null`` for the
evaluations made after task i was finished (the rows of the success matrix).
An evaluation whose ``fingerprint`` (policy as the task sees it, task, settings) equals an
earlier one's is copied from it and says so in ``reused_from`` (``EvalConfig.reuse_identical``).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from t2s import T2SError
from t2s.files import write_text
from t2s.lifelong.metrics import DIAGS, Metrics, compute, libero_curve_score

RESULTS_FILE = "results.json"
FORMAT = "t2s-run/1"


@dataclass
class Evaluation:
    after_task: int
    epoch: int | None
    task: int
    episodes: int
    successes: int
    episode_results: list[dict[str, Any]] = field(default_factory=list)
    seconds: float = 0.0
    #: What the outcome depends on (``LifelongRun.identity``); "" in runs of t2s before it.
    fingerprint: str = ""
    #: {"after_task": i, "epoch": e} of the evaluation this one copies (same fingerprint).
    reused_from: dict[str, int | None] | None = None

    @property
    def rate(self) -> float:
        return self.successes / self.episodes


@dataclass
class RunResults:
    suite: str
    algo: str
    task_ids: list[int]
    instructions: list[str]
    config: dict[str, Any]
    seed: int
    provenance: dict[str, Any]
    data: str = ""
    #: how the demos were made (the demo directory's manifest: action noise, dataset seed,
    #: expert revision...); {} for LIBERO's own files, or runs from before it was recorded
    data_spec: dict[str, Any] = field(default_factory=dict)
    #: per task: its feature cache (path, key) and the demo file's sha256 it was built from
    features: list[dict[str, str | None]] = field(default_factory=list)  # source_content_sha256: None before
    algo_options: dict[str, Any] = field(default_factory=dict)  # as asked for: what labels the run
    #: every option the algorithm ran with, its defaults filled in ({} in runs from before it was
    #: recorded): what the run means stays fixed when a later t2s changes a default, and a resume
    #: goes on with these
    algo_settings: dict[str, Any] = field(default_factory=dict)
    finished_tasks: int = 0  # tasks whose row of the success matrix is complete
    trained_tasks: int = 0  # tasks trained and checkpointed (finished_tasks, or one more mid-row)
    train: list[list[dict[str, Any]]] = field(default_factory=list)  # per task: epoch stats
    evaluations: list[Evaluation] = field(default_factory=list)
    extra: dict[str, Any] = field(default_factory=dict)  # per-algorithm reports (token usage)
    warnings: list[str] = field(default_factory=list)  # what may make a number mean less (runner's)
    #: Trained on all tasks at once (multitask, or a user's joint algorithm): one row, no
    #: transfer metrics. Stored, so reading a run never needs the algorithm's code.
    joint: bool = False
    #: The plan's stages, each the tasks it trained together (empty: one task per stage, as
    #: runs before this field). A stage of several tasks is one row of the stage matrix.
    stages: list[list[int]] = field(default_factory=list)

    @property
    def label(self) -> str:
        """The algorithm as a table names it: with its options, so runs of a sweep stay apart."""
        options = ", ".join(f"{k}={v}" for k, v in sorted(self.algo_options.items()))
        return f"{self.algo} ({options})" if options else self.algo

    @property
    def options_ran(self) -> dict[str, Any]:
        """The options to build this run's algorithm with: ``algo_settings``, or in a run from
        before they were recorded, the ones asked for (today's defaults filling the rest)."""
        return self.algo_settings or self.algo_options

    def identity(self) -> str:
        """What tells this run from any other, however often it is saved again: who it is and
        its first evaluation (a resume appends to ``evaluations`` and to ``provenance`` and may
        add config fields, never rewrites an evaluation)."""
        first = asdict(self.evaluations[0]) if self.evaluations else None
        return json.dumps([self.suite, self.algo, self.algo_options, self.seed, self.task_ids, self.data, first],
                          sort_keys=True)

    # -- reading the matrix ------------------------------------------------------------
    def matrix(self) -> list[list[float | None]]:
        """r[i][j] after finishing task i (rows of finished tasks only)."""
        m = self.finished_tasks
        r: list[list[float | None]] = [[None] * m for _ in range(m)]
        for e in self.evaluations:
            if e.epoch is None and e.after_task < m and e.task <= e.after_task:
                r[e.after_task][e.task] = e.rate
        return r

    def rate(self, after: int, task: int) -> float:
        """r[after][task]; a T2SError where the run has no such evaluation (yet)."""
        rate = self.matrix()[after][task] if after < self.finished_tasks and task <= after else None
        if rate is None:
            raise T2SError(f"{self.label} on {self.suite} has no evaluation of task {task + 1} after task {after + 1}")
        return rate

    def stage_groups(self) -> list[list[int]]:
        """The tasks of each stage: the stored plan, or one task per stage (all in one if joint)."""
        if self.stages:
            return [list(s) for s in self.stages]
        return [list(range(len(self.task_ids)))] if self.joint else [[t] for t in range(len(self.task_ids))]

    def filled_rows(self) -> list[tuple[str, int]]:
        """(label, row of ``matrix``) of each finished stage: a joint stage fills only the row of
        its last task, labelled by the tasks it trained ("3" alone, "1–6" together; 1-based)."""
        groups = [g for g in self.stage_groups() if max(g) < self.finished_tasks]
        return [(stage_label(g), max(g)) for g in groups]

    def stage_of(self, task: int) -> list[int]:
        """The tasks trained in one stage with ``task`` (a position in the task order)."""
        return next(g for g in self.stage_groups() if task in g)

    def stage_matrix(self) -> list[list[float | None]]:
        """R[i][j]: the mean success on stage j's tasks after finishing stage i — the task
        matrix itself when every stage is one task (LOTUS's protocol starts with a stage of six)."""
        groups = self.stage_groups()
        if all(len(g) == 1 for g in groups):
            return self.matrix()
        r = self.matrix()
        done = [g for g in groups if max(g) < self.finished_tasks]
        out: list[list[float | None]] = [[None] * len(done) for _ in done]
        for i, gi in enumerate(done):
            for j, gj in enumerate(done[:i + 1]):
                rates = [rate for t in gj if (rate := r[max(gi)][t]) is not None]
                out[i][j] = sum(rates) / len(rates) if len(rates) == len(gj) else None
        return out

    def curve(self, task: int) -> list[Evaluation]:
        """In-training evaluations of ``task`` while it was learnt, by epoch."""
        return sorted((e for e in self.evaluations if e.epoch is not None and e.after_task == task == e.task),
                      key=lambda e: e.epoch or 0)

    def diagonal(self, diag: str) -> list[float] | None:
        """r[m][m] as ``diag`` reads it (None: the matrix's own)."""
        if diag not in DIAGS:
            raise T2SError(f"unknown --diag {diag!r}; choose one of {', '.join(DIAGS)}")
        if diag == "final":
            return None
        if any(len(g) > 1 for g in self.stage_groups()):
            raise T2SError(f"a stage that trains several tasks together has no in-training evaluations: "
                           f"--diag {diag} is undefined for this run; use --diag final")
        values = []
        for m in range(self.finished_tasks):
            curve = self.curve(m)
            if diag == "epoch1":
                first = [e for e in curve if e.epoch == 1]
                if not first:
                    raise T2SError(f"task {m} has no evaluation after epoch 1; use --diag final")
                values.append(first[0].rate)
            else:
                values.append(libero_curve_score([e.rate for e in curve]))
        return values

    def time_ledger(self) -> dict[str, float]:
        """Seconds of training and of rolled-out evaluations, and how many evaluations were rolled
        out or copied; summed from the stored timings, so it holds for a run resumed across sessions."""
        rolled = [e for e in self.evaluations if e.reused_from is None]
        return {"training_s": sum(epoch["seconds"] for task in self.train for epoch in task),
                "evaluation_s": sum(e.seconds for e in rolled), "rolled_out": len(rolled),
                "copied": len(self.evaluations) - len(rolled)}

    def cost_note(self) -> str:
        """Where the run's time went, and how many evaluations were copied, not rolled out."""
        ledger = self.time_ledger()
        note = (f"Training {ledger['training_s'] / 60:.0f} min; evaluation {ledger['evaluation_s'] / 60:.0f} min "
                f"for the {ledger['rolled_out']} evaluations rolled out")
        copied = ledger["copied"]
        if copied:
            note += (f"; {copied} of {len(self.evaluations)} evaluations were copied from an earlier one of the "
                     "same task with an identical policy fingerprint and settings (eval.reuse_identical)")
        return note + "."

    def final_success(self) -> float:
        """Mean success over all tasks after the whole run (the last row)."""
        last = [e.rate for e in self.evaluations if e.epoch is None and e.after_task == len(self.task_ids) - 1]
        if len(last) != len(self.task_ids):
            raise T2SError("the run has not finished: no final row of evaluations yet")
        return sum(last) / len(last)

    def metrics(self, diag: str = "final") -> Metrics:
        if self.joint:
            raise T2SError(f"a {self.algo} run learns all tasks at once: it has no FWT/NBT/AUC; "
                           f"its mean success is {100 * self.final_success():.1f}%")
        if self.finished_tasks == 0:
            raise T2SError("the run has not finished its first task yet: no success matrix to measure")
        return compute(self.stage_matrix(), self.diagonal(diag), diag)

    # -- files -------------------------------------------------------------------------
    def save(self, run_dir: Path) -> None:
        data = {"format": FORMAT, **asdict(self)}
        write_text(Path(run_dir) / RESULTS_FILE, json.dumps(data, indent=1) + "\n")

    @classmethod
    def load(cls, path: Path) -> RunResults:
        path = results_file(path)
        data = _read_json(path)
        if data.get("format") != FORMAT:
            raise T2SError(f"{path} is not a t2s run's results file (format {FORMAT})")
        data.pop("format")
        try:
            data["evaluations"] = [Evaluation(**e) for e in data["evaluations"]]
            return cls(**data)
        except TypeError as err:
            raise T2SError(f"{path} was written by another version of t2s ({err})") from None


def stage_label(group: list[int]) -> str:
    """A stage by its tasks, 1-based: "3" alone, "1–6" together."""
    return f"{min(group) + 1}–{max(group) + 1}" if len(group) > 1 else str(group[0] + 1)


def eval_states(evaluation: dict) -> range:
    """The init states a stored ``eval`` config rolls out (``first_state`` absent: 0)."""
    first = evaluation.get("first_state", 0)
    return range(first, first + evaluation["episodes"])


def results_file(path: Path) -> Path:
    """A run directory's results.json, or ``path`` itself when it names the file."""
    path = Path(path)
    return path / RESULTS_FILE if path.is_dir() else path


def metrics_of(path: Path, diag: str = "final") -> Metrics:
    """Metrics of a run directory, its results.json, or a plain ``{"success_matrix": ...}`` file."""
    file = results_file(path)
    data = _read_json(file)
    if "success_matrix" in data:
        if diag != "final":
            raise T2SError(f"{file} holds only a success matrix: --diag {diag} needs a run's results.json")
        return compute(data["success_matrix"], diag_name="final")
    return RunResults.load(file).metrics(diag)


def _read_json(path: Path) -> dict[str, Any]:
    if not path.is_file():
        raise T2SError(f"{path}: no such file; give a run directory or a results JSON file")
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise T2SError(f"{path} is not valid JSON ({err})") from None
    if not isinstance(data, dict):
        raise T2SError(f"{path} does not hold a JSON object")
    return data
