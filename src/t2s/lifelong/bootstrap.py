"""How much of a run's numbers is episode noise: its evaluations' episodes drawn again.

Ten episodes per evaluation put a single success rate's standard error near 15 points, and
FWT, NBT and AUC average a few dozen such rates. A reader comparing two rows of Table I needs
to know whether their difference is larger than that noise. The bootstrap answers it without
any model of the tasks: each resample draws every evaluation's episodes again with
replacement (its success count becomes Binomial(episodes, rate)) and recomputes the metrics;
the spread of the resamples is the spread that rolling the same policies out on other
episodes would give. It is blind to training noise (another seed trains other policies):
only runs of several seeds measure that.

An evaluation and its copies (``reused_from``: the same policy fingerprint, so the same
episodes) are one draw, so T2S's frozen tasks keep NBT at exactly 0 in every resample, as
they would on any episodes. Each run's resamples are seeded by the run's identity, so a run's
interval is the same in every report, whichever runs it is reported beside.
"""

from __future__ import annotations

import hashlib
from dataclasses import replace

import numpy as np

from t2s.lifelong.results import Evaluation, RunResults

DRAWS = 1000  # resamples per run: a 95 % percentile interval's ends settle to about a point
LEVEL = 0.95


def resample(run: RunResults, draws: int = DRAWS) -> list[RunResults]:
    """``draws`` copies of ``run``, each with every evaluation's success count drawn again."""
    rng = np.random.default_rng(_seed(run))
    keys = [_draw_key(e) for e in run.evaluations]
    first = {key: e for key, e in zip(keys, run.evaluations)}
    unique = list(first)
    counts = rng.binomial([first[k].episodes for k in unique], [first[k].rate for k in unique],
                          size=(draws, len(unique)))
    column = {key: i for i, key in enumerate(unique)}
    return [replace(run, evaluations=[replace(e, successes=int(row[column[key]]))
                                      for key, e in zip(keys, run.evaluations)])
            for row in counts]


def interval(values: list[float] | np.ndarray, level: float = LEVEL) -> tuple[float, float]:
    """The central ``level`` percentile interval of ``values`` (nan, nan if there are none)."""
    finite = np.asarray(values, dtype=float)
    finite = finite[np.isfinite(finite)]
    if not len(finite):
        return np.nan, np.nan
    tail = 100 * (1 - level) / 2
    low, high = np.percentile(finite, [tail, 100 - tail])
    return float(low), float(high)


def _draw_key(e: Evaluation) -> tuple:
    """What one draw covers: an evaluation's policy fingerprint (copies share it), or for runs
    from before fingerprints the evaluation it copies (``reused_from``), else itself."""
    if e.fingerprint:
        return ("fingerprint", e.fingerprint)
    source = e.reused_from or {"after_task": e.after_task, "epoch": e.epoch}
    return ("position", source["after_task"], source["epoch"], e.task)


def _seed(run: RunResults) -> int:
    return int.from_bytes(hashlib.sha256(run.identity().encode()).digest()[:8], "little")
