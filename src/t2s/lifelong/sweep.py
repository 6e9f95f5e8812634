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
``--each-task`` makes one one-task run per task id (single-task success, task by task). A
cell is running when its run directory's lock is held (``t2s.files.directory_lock``).
"""

from __future__ import annotations

import fcntl
import itertools
import json
import os
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from t2s import T2SError
from t2s.files import LOCK_FILE, write_text
from t2s.lifelong.algorithms import algorithm_class
from t2s.lifelong.results import RESULTS_FILE, RunResults

SPEC_FILE, LOG_FILE, FAILED_FILE = "sweep.json", "log.txt", "failed.json"


@dataclass(frozen=True)
class Cell:
    suite: str
    algo: str
    seed: int
    options: dict[str, Any] = field(default_factory=dict)
    task: int | None = None  # a one-task run of this task id (``--each-task``); None: the spec's tasks

    @property
    def name(self) -> str:
        """``<suite>[/task<K>]/<algo>[_<option>-<value>…]/seed<S>``: the cell's directory under the sweep."""
        opts = "".join(f"_{k}-{v}" for k, v in sorted(self.options.items()))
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

    def cells(self) -> list[Cell]:
        """Suite by suite, algorithm by algorithm, each option combination, seed by seed."""
        from t2s.envs.suites import parse_task_ids

        cells = []
        for suite in self.suites:
            tasks = parse_task_ids(suite, self.tasks) if self.each_task else [None]
            for task, algo in itertools.product(tasks, self.algos):
                takes = algorithm_class(algo).option_defaults
                axes = {name: values for name, values in self.grid.items() if name in takes}
                for combo in itertools.product(*axes.values()):
                    options = dict(zip(axes, combo, strict=True))
                    cells += [Cell(suite, algo, seed, options, task) for seed in self.seeds]
        return cells

    def check(self) -> None:
        unknown = [name for name in self.grid
                   if not any(name in algorithm_class(a).option_defaults for a in self.algos)]
        if unknown:
            raise T2SError(f"--grid {', '.join(unknown)}: no algorithm of --algos {','.join(self.algos)} takes "
                           "such an option (see `t2s run --help` and docs/protocol.md)")


def open_sweep(out: Path, spec: SweepSpec) -> SweepSpec:
    """``spec`` written to ``out/sweep.json``; an existing sweep continues only with the same spec."""
    spec.check()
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
    tasks = spec.tasks if cell.task is None else str(cell.task)
    command += ["--tasks", tasks] if tasks else []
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


@dataclass
class CellStatus:
    cell: Cell
    state: str  # done, running, failed, partial, pending
    finished_tasks: int = 0
    tasks: int = 0
    evaluations: int = 0
    reason: str = ""


def cell_status(out: Path, cell: Cell) -> CellStatus:
    run_dir = Path(out) / cell.name
    status = CellStatus(cell, "pending")
    if (run_dir / RESULTS_FILE).exists():
        results = RunResults.load(run_dir)
        status.finished_tasks, status.tasks = results.finished_tasks, len(results.task_ids)
        status.evaluations = len(results.evaluations)
        status.state = "done" if results.finished_tasks == len(results.task_ids) else "partial"
    if status.state != "done" and is_running(run_dir):
        status.state = "running"
    elif status.state != "done" and (run_dir / FAILED_FILE).exists():
        status.state, status.reason = "failed", json.loads((run_dir / FAILED_FILE).read_text())["reason"]
    return status


def run_cells(spec: SweepSpec, out: Path, max_parallel: int = 1, on_done=lambda status: None) -> list[CellStatus]:
    """Every cell not done yet, ``max_parallel`` at a time, each in its own ``t2s run`` process."""
    if max_parallel < 1:
        raise T2SError(f"--max-parallel must be at least 1, not {max_parallel}")
    todo = [c for c in spec.cells() if cell_status(out, c).state not in ("done", "running")]
    running: dict[subprocess.Popen, tuple[Cell, Any]] = {}
    while todo or running:
        while todo and len(running) < max_parallel:
            cell = todo.pop(0)
            run_dir = Path(out) / cell.name
            run_dir.mkdir(parents=True, exist_ok=True)
            log = open(run_dir / LOG_FILE, "a")  # noqa: SIM115 (closed when the process ends)
            process = subprocess.Popen(cell_command(spec, cell, out), stdout=log, stderr=subprocess.STDOUT,
                                       env={**os.environ, "COLUMNS": "120"})
            running[process] = (cell, log)
        for process in [p for p in running if p.poll() is not None]:
            cell, log = running.pop(process)
            log.close()
            _record_outcome(Path(out) / cell.name, process.returncode)
            on_done(cell_status(out, cell))
        time.sleep(0.2)
    return [cell_status(out, c) for c in spec.cells()]


def _record_outcome(run_dir: Path, returncode: int) -> None:
    """``failed.json`` with the error's last line for a failed cell; none for a finished one."""
    failed = run_dir / FAILED_FILE
    if returncode == 0:
        failed.unlink(missing_ok=True)
        return
    lines = [line.strip() for line in (run_dir / LOG_FILE).read_text(errors="replace").splitlines() if line.strip()]
    starts = [i for i, line in enumerate(lines) if line.startswith("error:")]  # t2s's message, maybe wrapped
    # t2s's message (maybe wrapped over lines), else a crash's last traceback line
    reason = " ".join(lines[starts[-1]:]) if starts else (lines[-1] if lines else f"exit status {returncode}")
    write_text(failed, json.dumps({"returncode": returncode, "reason": reason}) + "\n")


def finished_runs(out: Path) -> list[Path]:
    """The run directories of the sweep's finished cells, in the spec's order."""
    return [Path(out) / c.name for c in load_spec(out).cells() if cell_status(out, c).state == "done"]
