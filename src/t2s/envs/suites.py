"""The LIBERO suites and tasks t2s knows, read from the installed benchmark package."""

from __future__ import annotations

import contextlib
import io
import os
from dataclasses import dataclass
from functools import cache

import numpy as np

from t2s import T2SError

#: The suites of the T2S paper, in the paper's order.
PAPER_SUITES = ("libero_object", "libero_goal", "libero_spatial")
#: Listed too when the installed package has them.
EXTRA_SUITES = ("libero_10", "libero_90")


@dataclass(frozen=True)
class TaskSpec:
    """One LIBERO task: where its BDDL and evaluation init states live."""

    suite: str
    task_id: int
    name: str
    language: str
    bddl_file: str

    @property
    def bddl_content(self) -> str:
        with open(self.bddl_file, encoding="utf-8") as f:
            return f.read()


@cache
def _benchmark(suite: str):
    # The package prints an "[info]" line per benchmark instance; keep our output clean.
    from libero.libero import benchmark

    check_suite(suite)
    with contextlib.redirect_stdout(io.StringIO()):
        return benchmark.get_benchmark_dict()[suite]()


def available_suites() -> list[str]:
    """Paper suites first, then libero_10 / libero_90 when installed."""
    from libero.libero import benchmark

    known = benchmark.get_benchmark_dict()
    return [s for s in PAPER_SUITES + EXTRA_SUITES if s in known]


def check_suite(suite: str) -> str:
    if suite not in available_suites():
        raise T2SError(
            f"unknown suite {suite!r}; choose one of: {', '.join(available_suites())}"
        )
    return suite


def num_tasks(suite: str) -> int:
    return _benchmark(suite).n_tasks


def get_task(suite: str, task_id: int) -> TaskSpec:
    from libero.libero import get_libero_path

    n = num_tasks(suite)
    if not 0 <= task_id < n:
        raise T2SError(f"task id {task_id} is out of range for {suite} (0..{n - 1})")
    task = _benchmark(suite).get_task(task_id)
    bddl = os.path.join(get_libero_path("bddl_files"), task.problem_folder, task.bddl_file)
    return TaskSpec(suite, task_id, task.name, task.language, os.path.normpath(bddl))


def list_tasks(suite: str) -> list[TaskSpec]:
    return [get_task(suite, i) for i in range(num_tasks(suite))]


def parse_task_ids(suite: str, tasks: str | None) -> list[int]:
    """'0,3,5' or '0-4' or None (all) → validated task ids."""
    if not tasks:
        return list(range(num_tasks(suite)))
    ids: list[int] = []
    for part in tasks.split(","):
        part = part.strip()
        try:
            if "-" in part:
                lo, hi = (int(x) for x in part.split("-", 1))
                ids.extend(range(lo, hi + 1))
            else:
                ids.append(int(part))
        except ValueError:
            raise T2SError(f"cannot read task list {tasks!r}: use ids like 0,3,5 or a range 0-4") from None
    for i in ids:
        get_task(suite, i)  # range check with a clear message
    return ids


def task_order(suite: str, tasks: str | None, order: str = "default", order_seed: int = 0) -> list[int]:
    """The task ids (``parse_task_ids``) in the order they are learnt: as given, or shuffled
    with ``order_seed`` (``t2s run --order shuffle``)."""
    from t2s.seeding import stream_rng

    ids = parse_task_ids(suite, tasks)
    if order == "shuffle":
        return [ids[i] for i in stream_rng(order_seed, "run.order").permutation(len(ids))]
    if order != "default":
        raise T2SError(f"--order must be default or shuffle, got {order!r}")
    return ids


def evaluation_init_states(suite: str, task_id: int) -> np.ndarray:
    """The suite's fixed evaluation init states (50 × state_dim); never used for demos."""
    get_task(suite, task_id)
    return np.asarray(_benchmark(suite).get_task_init_states(task_id))
