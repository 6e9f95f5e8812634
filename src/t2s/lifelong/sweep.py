"""A sweep: a grid of lifelong runs (suites × algorithms × seeds × option values) in one directory.

Every cell is an ordinary resumable run directory, so a sweep is nothing but the plan of
its cells and the rule for running them::

    SWEEP/sweep.json                                the spec (a rerun must ask for the same one)
    SWEEP/<suite>/<algo>[_<option>-<value>…]/seed<S>/   one run each: results.json, checkpoints/,
                                                    log.txt (its output), failed.json (last failure)

Each suite's demos and features are made once (``t2s.data.prepare``) and shared by its
cells. A cell runs as its own ``t2s run`` process (``--resume`` when it has begun), so a
crash in one cell fails that cell alone, with its reason kept in ``failed.json``, and the
others go on; rerunning the sweep continues every unfinished cell and skips finished ones.
``--grid name=v1,v2`` adds cells only for algorithms that take option ``name``;
``--orders default,shuffle:0`` adds a cell per task order; the cells are the full product of
both, or with ``--one-at-a-time`` one setting varied at a time around the algorithm's
defaults (the paper's ablations: 1 + Σ values cells, not Π); ``--each-task`` makes one one-task
run per task id (single-task success, task by task). A cell is running when its run
directory's lock is held (``t2s.files.directory_lock``); a run in its directory counts as
the cell only if started with the cell's settings (``cell_status``).

Cells run here, ``max_parallel`` at a time (threads, each waiting on its cell's process), or
with ``ray`` as Ray tasks on a cluster (``t2s.cluster``): a task whose node dies is run again
on another node and continues the cell from its results.json.
"""

from __future__ import annotations

import fcntl
import itertools
import json
import os
import socket
import statistics
import subprocess
import sys
import time
from collections import defaultdict
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor, wait
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from t2s import T2SError
from t2s.files import LOCK_FILE, write_text
from t2s.lifelong.algorithms import algorithm_class
from t2s.lifelong.config import RunConfig
from t2s.lifelong.results import RESULTS_FILE, RunResults, stage_label
from t2s.lifelong.runner import RunRequest, eval_epochs, request_differences, saved_progress
from t2s.lifelong.trainer import TrainProgress

SPEC_FILE, LOG_FILE, FAILED_FILE = "sweep.json", "log.txt", "failed.json"
LOCK_WAIT_S = 120  # how long a retried cell waits for its lost attempt's process to let go


@dataclass(frozen=True)
class Cell:
    suite: str
    algo: str
    seed: int
    options: dict[str, Any] = field(default_factory=dict)
    task: int | None = None  # a one-task run of this task id (``--each-task``); None: the spec's tasks
    order: str = "default"  # the task order: ``default`` or ``shuffle:<seed>`` (``t2s run --order``)

    def tasks(self, spec: SweepSpec) -> str | None:
        """The cell's ``--tasks``: its one task, or the spec's (None: all)."""
        return spec.tasks if self.task is None else str(self.task)

    @property
    def name(self) -> str:
        """``<suite>[/task<K>]/<algo>[_<option>-<value>…][_order-shuffle<N>]/seed<S>``: the cell's directory."""
        opts = "".join(f"_{k}-{v}" for k, v in sorted(self.options.items()))
        opts += "" if self.order == "default" else f"_order-{self.order.replace(':', '')}"
        task = "" if self.task is None else f"/task{self.task}"
        return f"{self.suite}{task}/{self.algo}{opts}/seed{self.seed}"


@dataclass(frozen=True)
class SweepSpec:
    """What a sweep runs: the grid, the profile and settings every cell shares, and where the data is."""

    suites: list[str]
    algos: list[str]
    seeds: list[int]
    profile: str
    grid: dict[str, list[Any]] = field(default_factory=dict)
    tasks: str | None = None  # every suite's task ids (default: all)
    each_task: bool = False  # one one-task run per task id instead of one run over all of them
    overrides: list[str] = field(default_factory=list)  # --set for every cell
    data: dict[str, str] = field(default_factory=dict)  # suite -> its demo directory
    orders: list[str] = field(default_factory=lambda: ["default"])  # task orders: default, shuffle:<seed>
    one_at_a_time: bool = False  # vary one grid option or order at a time, not their product

    def cells(self) -> list[Cell]:
        """Suite by suite, algorithm by algorithm, each option combination and task order, seed by seed."""
        from t2s.envs.suites import parse_task_ids

        cells = []
        for suite in self.suites:
            tasks = parse_task_ids(suite, self.tasks) if self.each_task else [None]
            for task, algo in itertools.product(tasks, self.algos):
                takes = algorithm_class(algo).option_defaults
                axes = {name: values for name, values in self.grid.items() if name in takes}
                for options, order in self._variants(axes):
                    cells += [Cell(suite, algo, seed, options, task, order) for seed in self.seeds]
        return cells

    def _variants(self, axes: dict[str, list[Any]]) -> list[tuple[dict[str, Any], str]]:
        """(options, task order) of an algorithm's cells: every combination, or one at a time —
        the defaults in the default order, then each option value alone, then each other order."""
        if not self.one_at_a_time:
            combos = [dict(zip(axes, combo, strict=True)) for combo in itertools.product(*axes.values())]
            return [(options, order) for options in combos for order in self.orders]
        return [({}, "default"), *[({name: v}, "default") for name, values in axes.items() for v in values],
                *[({}, order) for order in self.orders if order != "default"]]

    def check(self) -> None:
        for order in self.orders:
            kind, _, seed = order.partition(":")
            if not (order == "default" or (kind == "shuffle" and seed.isdigit())):
                raise T2SError(f"--orders {order!r}: give default or shuffle:<seed>, e.g. --orders default,shuffle:0")
        if self.each_task and self.orders != ["default"]:
            raise T2SError("--each-task runs one task per cell: there is no task order to shuffle")
        unknown = [name for name in self.grid
                   if not any(name in algorithm_class(a).option_defaults for a in self.algos)]
        if unknown:
            raise T2SError(f"--grid {', '.join(unknown)}: no algorithm of --algos {','.join(self.algos)} takes "
                           "such an option (see `t2s run --help` and docs/protocol.md)")


def open_sweep(out: Path, spec: SweepSpec) -> SweepSpec:
    """``spec`` written to ``out/sweep.json``; an existing sweep continues only with the same spec.

    Every cell's algorithm is built first, so an unknown algorithm or task, or an option value
    one of them refuses, fails before the sweep or its demos are made.
    """
    spec.check()
    for cell in spec.cells():
        cell_request(spec, cell, out).algorithm()
    path = Path(out) / SPEC_FILE
    if path.exists():
        stored = load_spec(out)
        if stored != spec:
            mine, theirs = asdict(spec), asdict(stored)
            changed = [f"{k}: {mine[k]!r} → {theirs[k]!r}" for k in mine if mine[k] != theirs[k]]
            raise T2SError(f"{out} holds a sweep with other settings ({'; '.join(changed)}, requested → stored); "
                           f"rerun it as it is, or give another --out")
    else:
        write_text(path, json.dumps(asdict(spec), indent=2) + "\n")
    return spec


def load_spec(out: Path) -> SweepSpec:
    path = Path(out) / SPEC_FILE
    if not path.is_file():
        raise T2SError(f"{out} is not a sweep (no {SPEC_FILE}); start one with `t2s sweep --out {out} …`")
    try:
        return SweepSpec(**json.loads(path.read_text()))
    except (json.JSONDecodeError, TypeError) as err:
        raise T2SError(f"{path} is damaged or from another version of t2s ({err})") from None


# -- cells ------------------------------------------------------------------------------
def cell_command(spec: SweepSpec, cell: Cell, out: Path) -> list[str]:
    """The ``t2s run`` that runs (or continues) the cell."""
    run_dir = Path(out) / cell.name
    command = [sys.executable, "-m", "t2s.cli.main", "run"]
    if (run_dir / RESULTS_FILE).exists():
        return [*command, "--resume", str(run_dir)]
    command += ["--suite", cell.suite, "--algo", cell.algo, "--profile", spec.profile, "--seed", str(cell.seed),
                "--data", spec.data[cell.suite], "--out", str(run_dir)]
    tasks = cell.tasks(spec)
    command += ["--tasks", tasks] if tasks else []
    if cell.order != "default":
        command += ["--order", "shuffle", "--order-seed", cell.order.partition(":")[2]]
    command += [arg for item in spec.overrides for arg in ("--set", item)]
    command += [arg for k, v in sorted(cell.options.items()) for arg in ("--algo-option", f"{k}={json.dumps(v)}")]
    return command


def is_running(run_dir: Path) -> bool:
    """Whether a process holds the run directory's lock now."""
    lock = Path(run_dir) / LOCK_FILE
    if not lock.exists():
        return False
    with open(lock) as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            return True
        fcntl.flock(f, fcntl.LOCK_UN)
    return False


def cell_request(spec: SweepSpec, cell: Cell, out: Path) -> RunRequest:
    """The run a cell is: what its ``t2s run`` starts, and what a run found in its directory
    must have been started with to count as the cell's."""
    from t2s.cli.settings import run_config
    from t2s.envs.suites import task_order

    order, _, order_seed = cell.order.partition(":")
    return RunRequest(cell.suite, cell.algo, task_order(cell.suite, cell.tasks(spec), order, int(order_seed or 0)),
                      Path(spec.data[cell.suite]), Path(out) / cell.name,
                      run_config(spec.profile, cell.seed, spec.overrides), dict(cell.options))


@dataclass
class CellStatus:
    cell: Cell
    state: str  # done, running, failed, partial, pending; mismatched: its directory holds another run
    finished_tasks: int = 0
    tasks: int = 0
    evaluations: int = 0
    hours: float = 0.0  # training (its saved epochs too) and rolled-out evaluation stored so far
    projected: float | None = None  # the whole cell's hours as its own stored costs project them
    reason: str = ""
    now: str = ""  # the unfinished task's stage: trained with its row left to evaluate, or its saved epoch

    @property
    def unfinished(self) -> bool:
        """Left for a rerun to continue (pending, partial, running or failed); a mismatched
        cell is never run as the cell."""
        return self.state not in ("done", "mismatched")


def cell_status(spec: SweepSpec, out: Path, cell: Cell) -> CellStatus:
    """Where the cell stands. A run in its directory started with other settings than the
    cell's (copied in, or left by an edited sweep) is ``mismatched``: never continued as the
    cell, never reported as it."""
    run_dir = Path(out) / cell.name
    status = CellStatus(cell, "pending")
    if (run_dir / RESULTS_FILE).exists():
        results = RunResults.load(run_dir)
        status.finished_tasks, status.tasks = results.finished_tasks, len(results.task_ids)
        status.evaluations = len(results.evaluations)
        ledger = results.time_ledger()
        status.hours = (ledger["training_s"] + ledger["evaluation_s"]) / 3600
        status.state = "done" if results.finished_tasks == len(results.task_ids) else "partial"
        changed = request_differences(cell_request(spec, cell, out), results)
        if changed:
            status.state = "mismatched"
            status.reason = (f"holds a run started with other settings ({'; '.join(changed)}, cell → stored): "
                             "move it away to run the cell")
            return status
        if status.state == "partial":
            saved = saved_progress(run_dir, len(results.task_ids))
            status.now = unfinished_task(results, saved)
            status.hours += sum(e.seconds for e in saved[1].epochs) / 3600 if saved else 0.0
            status.projected = projected_hours(results, saved)
    if status.state != "done" and is_running(run_dir):
        status.state = "running"
    elif status.state != "done" and (run_dir / FAILED_FILE).exists():
        status.state, status.reason = "failed", json.loads((run_dir / FAILED_FILE).read_text())["reason"]
    return status


def projected_hours(results: RunResults, saved: tuple[int, TrainProgress] | None) -> float | None:
    """The whole run's hours (training and rolled-out evaluation) as its own stored costs
    project them, for a cell with no finished kin to go by.

    Each stage trains as long as the trained stages of its size did on average; with none of
    its size trained, as the stage in training if it has its size (its saved epochs' median ×
    the epochs), else as the trained stages' average per task × its tasks (a PackNet task's
    retraining shows only once one is trained). Each stage evaluates as the protocol says: its
    own tasks as often as those of the finished stages of its size were (else once per
    evaluated epoch and once after a one-task stage, once after a stage of several), and every
    earlier task once after it. Each evaluation costs what one of its kind (a task of its own
    stage, of a stage of that size where there is one, or an earlier task) has cost so far on
    average, a copy counting as nothing; until an earlier task has been evaluated, those are
    costed as rolled out: an upper bound for methods that copy them (T2S, PackNet). A method
    that forgets fails ever more episodes at the step cap, so its later evaluations cost more
    than its early ones: a lower bound then. None while nothing is evaluated or nothing says
    how long a stage trains.
    """
    groups, config = results.stage_groups(), RunConfig.from_dict(results.config)
    stage = {t: i for i, group in enumerate(groups) for t in group}
    own = [e for e in results.evaluations if stage[e.task] == stage[e.after_task]]
    earlier = [e for e in results.evaluations if stage[e.task] < stage[e.after_task]]
    trained = [sum(epoch["seconds"] for epoch in s) for s in results.train]
    finished = [g for g in groups if max(g) < results.finished_tasks]
    training = [_stage_training(len(g), groups, trained, saved, config) for g in groups[len(trained):]]
    if not own or None in training:
        return None
    # a copy's source is an earlier evaluation of the same task, so the first of `own` is rolled out
    earlier_s = statistics.mean(e.seconds for e in earlier or [e for e in own if e.reused_from is None])

    def own_s(size: int) -> float:
        """Seconds a stage of ``size`` tasks spends evaluating its own tasks."""
        own_kin = [e for e in own if len(groups[stage[e.task]]) == size] or own
        done_kin = [g for g in finished if len(g) == size]
        done_own = sum(stage[e.task] < len(finished) and len(groups[stage[e.task]]) == size for e in own)
        per_task = done_own / (len(done_kin) * size) if done_kin else len(eval_epochs(config)) + 1 if size == 1 else 1
        return size * per_task * statistics.mean(e.seconds for e in own_kin)

    own_by_size = {size: own_s(size) for size in {len(g) for g in groups}}
    evaluation_s = sum(own_by_size[len(g)] + sum(map(len, groups[:i])) * earlier_s for i, g in enumerate(groups))
    return (sum(trained) + sum(t for t in training if t is not None) + evaluation_s) / 3600


def _stage_training(size: int, groups: list[list[int]], trained: list[float],
                    saved: tuple[int, TrainProgress] | None, config: RunConfig) -> float | None:
    """Seconds an untrained stage of ``size`` tasks is projected to train (``projected_hours``)."""
    kin = [s for s, group in zip(trained, groups) if len(group) == size]
    if kin:
        return statistics.mean(kin)
    if saved is not None and len(groups[len(trained)]) == size:
        return statistics.median(e.seconds for e in saved[1].epochs) * config.train.epochs
    if trained:
        return sum(trained) / sum(map(len, groups[:len(trained)])) * size
    return None


def hours_left(statuses: list[CellStatus]) -> list[float | None]:
    """Cell-hours each cell still needs (None: not costed; 0 for a finished or mismatched one).

    An unfinished cell (pending, partial, running or failed: a rerun continues them all)
    costs what the sweep's finished cells of its suite and algorithm cost (their median),
    else what its own stored costs project (``projected_hours``), less what it has stored
    already. A cell with neither is not guessed at. A mismatched cell is never run as the
    cell, so it costs nothing.
    """
    finished: dict[tuple[str, str], list[float]] = defaultdict(list)
    for s in statuses:
        if s.state == "done":
            finished[(s.cell.suite, s.cell.algo)].append(s.hours)
    left: list[float | None] = []
    for s in statuses:
        kin = finished.get((s.cell.suite, s.cell.algo))
        total = statistics.median(kin) if kin else s.projected
        left.append(0.0 if not s.unfinished else None if total is None else max(total - s.hours, 0.0))
    return left


def unfinished_task(results: RunResults, saved: tuple[int, TrainProgress] | None) -> str:
    """Where a partial cell's unfinished stage stands, as ``t2s run`` counts it: "task k/m" is
    the k-th of the run's m tasks (a one-task cell of suite task 3 is at task 1/1), "tasks
    1–6/10" a stage that trains six together (LOTUS's protocol)."""
    m = len(results.task_ids)

    def tasks(k: int) -> str:
        group = results.stage_of(k)
        return f"{'tasks' if len(group) > 1 else 'task'} {stage_label(group)}/{m}"

    k = results.trained_tasks
    if k > results.finished_tasks:
        evaluated = {e.task for e in results.evaluations if e.epoch is None and e.after_task == k - 1}
        return f"{tasks(k - 1)}: trained, {len(evaluated)}/{k} of its row evaluated"
    if saved is None:
        return f"{tasks(k)}: no epoch saved yet"
    epochs = RunConfig.from_dict(results.config).train.epochs
    return f"{tasks(saved[0])}: epoch {saved[1].last_epoch}/{epochs} saved"


def run_cell(spec: SweepSpec, cell: Cell, out: Path, env: dict[str, str] | None = None, where: str = "") -> int:
    """Run (or continue) ``cell`` in a ``t2s run`` process on this machine; its exit status.

    Whatever hosts it (a thread of the local sweep, a Ray task on some node), the outcome is
    in the cell's directory: ``log.txt`` (headed by ``where`` it ran, if given) and, for a
    failure, ``failed.json``. The process dies with its host, so a cell whose host was lost
    holds no lock when it is retried elsewhere; a retry that finds the lock still held waits
    for the dying process to let go.
    """
    out = Path(out)
    if not (out / SPEC_FILE).is_file():
        raise T2SError(f"{socket.gethostname()} cannot see the sweep directory {out} (no {SPEC_FILE} there): "
                       "on a cluster the sweep directory and the demos must be on a filesystem every node "
                       "mounts at the same path")
    run_dir = out / cell.name
    run_dir.mkdir(parents=True, exist_ok=True)
    _wait_for_unlock(run_dir, LOCK_WAIT_S)
    with open(run_dir / LOG_FILE, "a") as log:
        if where:
            log.write(f"[sweep] {cell.name} {where}, {time.strftime('%Y-%m-%d %H:%M:%S')}\n")
            log.flush()
        process = subprocess.Popen(cell_command(spec, cell, out), stdout=log, stderr=subprocess.STDOUT,
                                   env={**os.environ, "COLUMNS": "120", **(env or {})}, preexec_fn=_die_with_parent)
        returncode = process.wait()
    _record_outcome(run_dir, returncode)
    return returncode



def _wait_for_unlock(run_dir: Path, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while is_running(run_dir) and time.monotonic() < deadline:
        time.sleep(1.0)


def _die_with_parent() -> None:
    """In the child, before exec: Linux kills it when its parent (the sweep, a Ray worker) dies."""
    if sys.platform.startswith("linux"):
        import ctypes
        import signal

        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG


Submit = Callable[[Cell], Future]


def _local_submitter(spec: SweepSpec, out: Path, pool: ThreadPoolExecutor) -> Submit:
    return lambda cell: pool.submit(run_cell, spec, cell, out)


def _ray_submitter(spec: SweepSpec, out: Path, address: str, cpus_per_cell: float, retries: int) -> Submit:
    """Each cell a Ray task that asks for ``cpus_per_cell`` CPUs; a task whose node dies is
    run again elsewhere (``retries`` times), continuing the cell from its results.json."""
    from t2s.cluster import cluster_address, connect

    ray = connect(address)
    remote = ray.remote(num_cpus=cpus_per_cell, max_retries=retries)(_run_cell_on_node)
    env = {"RAY_ADDRESS": cluster_address()}  # a cell with eval.backend=ray joins this cluster
    return lambda cell: remote.remote(spec, cell, str(out), env).future()


def _run_cell_on_node(spec: SweepSpec, cell: Cell, out: str, env: dict[str, str]) -> int:
    from t2s.cluster import node_id

    return run_cell(spec, cell, Path(out), env, where=f"on Ray node {node_id()} ({socket.gethostname()})")


def run_cells(spec: SweepSpec, out: Path, max_parallel: int | None = None, on_done=lambda status: None,
              ray: str | None = None, cpus_per_cell: float = 1, retries: int = 3) -> list[CellStatus]:
    """Every cell not done yet, each in its own ``t2s run`` process: on this machine,
    ``max_parallel`` at a time (default 1), or with ``ray`` (a cluster address or ``auto``) as
    Ray tasks, ``max_parallel`` at a time (default: as many as the cluster's CPUs take)."""
    if max_parallel is not None and max_parallel < 1:
        raise T2SError(f"--max-parallel must be at least 1, not {max_parallel}")
    todo = [c for c in spec.cells() if cell_status(spec, out, c).state not in ("done", "running", "mismatched")]
    limit = max_parallel or (len(todo) if ray else 1)
    with ThreadPoolExecutor(max_workers=max(1, limit)) as threads:
        submit = (_ray_submitter(spec, out, ray, cpus_per_cell, retries) if ray
                  else _local_submitter(spec, out, threads))
        running: dict[Future, Cell] = {}
        while todo or running:
            while todo and len(running) < limit:
                cell = todo.pop(0)
                running[submit(cell)] = cell
            done, _ = wait(running, return_when=FIRST_COMPLETED)
            for future in done:
                cell = running.pop(future)
                if (error := future.exception()) is not None:
                    _record_failure(Path(out) / cell.name, error)
                on_done(cell_status(spec, out, cell))
    return [cell_status(spec, out, c) for c in spec.cells()]


def _record_outcome(run_dir: Path, returncode: int) -> None:
    """``failed.json`` with the error's last line for a failed cell; none for a finished one."""
    failed = run_dir / FAILED_FILE
    if returncode == 0:
        failed.unlink(missing_ok=True)
        return
    lines = [line.strip() for line in (run_dir / LOG_FILE).read_text(errors="replace").splitlines() if line.strip()]
    # t2s's message (maybe wrapped over lines, maybe after a progress bar's last frame on its
    # line), else a crash's last traceback line
    starts = [i for i, line in enumerate(lines) if "error:" in line]
    if starts:
        first = lines[starts[-1]]
        reason = " ".join([first[first.rindex("error:"):], *lines[starts[-1] + 1:]])
    else:
        reason = lines[-1] if lines else f"exit status {returncode}"
    write_text(failed, json.dumps({"returncode": returncode, "reason": reason}) + "\n")


def _record_failure(run_dir: Path, error: BaseException) -> None:
    """``failed.json`` for a cell its host failed (not its own run), e.g. a node that cannot
    see the sweep directory, or a cell whose nodes died more often than its retries."""
    cause = getattr(error, "cause", None) or error  # Ray wraps the task's own exception
    lines = [line.strip() for line in str(cause).splitlines() if line.strip()]
    reason = " ".join(lines) if isinstance(cause, T2SError) else (lines[-1] if lines else type(cause).__name__)
    run_dir.mkdir(parents=True, exist_ok=True)
    write_text(run_dir / FAILED_FILE, json.dumps({"returncode": None, "reason": reason}) + "\n")


def finished_runs(out: Path) -> list[Path]:
    """The run directories of the sweep's finished cells, in the spec's order."""
    spec = load_spec(out)
    return [Path(out) / c.name for c in spec.cells() if cell_status(spec, out, c).state == "done"]
