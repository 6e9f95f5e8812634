"""Choosing an algorithm option's value from a sweep over it, off the reported episodes.

A baseline whose paper leaves a weight open (M2Distill's distillation weights) gets it from
a small sweep, and the number reported for it must not be selected on its own episodes. So
the sweep rolls out other init states (``--set eval.first_state=20``: states 20–29, where
every reported run rolls out 0–9), and the value is read off it by a rule fixed before its
results are: the highest AUC (``final`` reading, mean over the value's cells), a tie going to
the value nearest a given one (the option's default). ``choose_option`` refuses a sweep that
is not finished or whose cells rolled out any of the reported states. Each value's AUC comes
with its episode-noise interval (``t2s.lifelong.bootstrap``), so a reader sees whether the
sweep could tell the values apart or the rule only broke a tie of noise.
"""

from __future__ import annotations

import statistics
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from t2s import T2SError
from t2s.lifelong.algorithms import algorithm_class
from t2s.lifelong.bootstrap import DRAWS, interval, resample
from t2s.lifelong.config import profile as named_profile
from t2s.lifelong.results import RunResults, eval_states
from t2s.lifelong.sweep import cell_status, load_spec

TIE = 1e-9  # AUCs closer than this are a tie (they are means of the same episode fractions)


@dataclass(frozen=True)
class Choice:
    option: str
    values: dict[Any, list[float]]  # each value -> the AUC (final reading) of each of its cells
    chosen: Any
    states: range  # the init states the sweep's cells rolled out
    reported: range  # the init states the reported runs roll out, which the sweep's did not
    intervals: dict[Any, tuple[float, float]]  # each value -> its mean AUC's 95 % episode-noise interval
    defaults: dict[str, Any]  # each algorithm of the sweep -> the option's default in it (None: it has none)

    def mean(self, value: Any) -> float:
        return statistics.fmean(self.values[value])


def choose_option(sweep: Path, option: str, near: float | None = None) -> Choice:
    """The value of ``option`` the finished sweep ``sweep`` chooses (module doc). A tie goes to
    the numeric value nearest ``near`` (the smaller of two as near); without ``near``, or
    between values that are not numbers, a tie is refused."""
    spec = load_spec(sweep)
    statuses = [cell_status(spec, sweep, cell) for cell in spec.cells()]
    unfinished = [s.cell.name for s in statuses if s.state != "done"]
    if unfinished:
        raise T2SError(f"{len(unfinished)} cell(s) of {sweep} are not finished ({', '.join(unfinished)}): a value "
                       "chosen on part of the sweep could change; finish it first (rerun its `t2s sweep` command)")
    reported = range(named_profile(spec.profile).eval.episodes)
    runs: dict[Any, list[RunResults]] = defaultdict(list)
    states: set[range] = set()
    for s in statuses:
        if s.cell.task is not None:
            raise T2SError(f"{sweep} is a sweep of one-task runs (--each-task): choose on lifelong cells")
        run = RunResults.load(Path(sweep) / s.cell.name)
        states.add(eval_states(run.config["eval"]))
        value = s.cell.options.get(option, algorithm_class(s.cell.algo).option_defaults.get(option))
        runs[value].append(run)
    rolled = _held_out(states, reported, sweep)
    values = {value: [run.metrics("final").auc for run in of_value] for value, of_value in runs.items()}
    if len(values) < 2:
        raise T2SError(f"{sweep} has no cells that differ in {option!r} (values: {sorted(values, key=str)}): "
                       f"sweep it with --grid {option}=v1,v2,…")
    best = max(statistics.fmean(aucs) for aucs in values.values())
    tied = [v for v, aucs in values.items() if statistics.fmean(aucs) > best - TIE]
    numeric = all(isinstance(v, int | float) and not isinstance(v, bool) for v in tied)
    if len(tied) > 1 and (near is None or not numeric):
        raise T2SError(f"{option} values {', '.join(map(str, tied))} tie at AUC {100 * best:.1f}: break the tie "
                       "by a rule fixed beforehand (--near V: the numeric value nearest V)")
    chosen = min(tied, key=lambda v: (abs(v - near), v)) if len(tied) > 1 else tied[0]
    intervals = {value: _auc_interval(of_value) for value, of_value in runs.items()}
    defaults = {algo: algorithm_class(algo).option_defaults.get(option) for algo in spec.algos}
    return Choice(option, values, chosen, rolled, reported, intervals, defaults)


def _auc_interval(runs: list[RunResults]) -> tuple[float, float]:
    """The 95 % episode-noise interval of the runs' mean AUC (``final`` reading)."""
    draws = [resample(run) for run in runs]
    return interval([statistics.fmean(d[b].metrics("final").auc for d in draws) for b in range(DRAWS)])


def _held_out(states: set[range], reported: range, sweep: Path) -> range:
    """The one range of init states every cell rolled out, refused if it meets ``reported``."""
    if len(states) != 1:
        raise T2SError(f"the cells of {sweep} rolled out different init states "
                       f"({', '.join(f'{r.start}–{r.stop - 1}' for r in states)}): compare values on the same ones")
    (rolled,) = states
    if set(rolled) & set(reported):
        raise T2SError(f"the cells of {sweep} rolled out init states {rolled.start}–{rolled.stop - 1}, which include "
                       f"the reported runs' {reported.start}–{reported.stop - 1}: a value chosen there would be "
                       "selected on the reported episodes; sweep with --set eval.first_state=20")
    return rolled
