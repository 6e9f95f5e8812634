"""FWT, NBT and AUC from a success matrix (the T2S paper's definitions).

``r[i][j]``: success rate on task j after learning tasks 0..i (M tasks, 0-based here).

    FWT   = mean_m r[m][m]
    NBT_m = mean_{q>m} (r[m][m] − r[q][m])          averaged over m = 0..M−2
    AUC_m = (r[m][m] + Σ_{q>m} r[q][m]) / (M − m)    averaged over m = 0..M−1

The diagonal may be replaced (``diag``) by another reading of "how well task m was learnt":
its success after the first epoch (``epoch1``, the T2S paper's FWT) or LIBERO's average of
the in-training evaluations (``libero``); the off-diagonal entries are always the
evaluations after finishing each task. Rates are fractions; tables print percentages.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np

from t2s import T2SError

DIAGS = ("final", "epoch1", "libero")


@dataclass(frozen=True)
class TaskMetrics:
    task: int
    fwt: float  # the diagonal entry used
    nbt: float | None  # None for the last task (no later tasks)
    auc: float


@dataclass(frozen=True)
class Metrics:
    fwt: float
    nbt: float | None  # None with a single task
    auc: float
    per_task: list[TaskMetrics]
    diag: str

    def to_dict(self) -> dict:
        return asdict(self)


def check_matrix(matrix: Sequence[Sequence[float | None]]) -> np.ndarray:
    """A lower-triangular M×M matrix of rates in [0, 1] (None/NaN above the diagonal)."""
    m = len(matrix)
    if m == 0 or any(len(row) != m for row in matrix):
        raise T2SError(f"the success matrix must be square with one row per task (got rows of lengths "
                       f"{[len(r) for r in matrix]})")
    r = np.array([[np.nan if v is None else float(v) for v in row] for row in matrix])
    lower = np.tril(np.ones((m, m), dtype=bool))
    if np.isnan(r[lower]).any():
        i, j = np.argwhere(np.isnan(r) & lower)[0]
        raise T2SError(f"the success matrix has no value at row {i}, column {j} (on or below the diagonal)")
    if not np.isnan(r[~lower]).all():
        raise T2SError("the success matrix has values above the diagonal: row i holds tasks 0..i only")
    if (r[lower] < 0).any() or (r[lower] > 1).any():
        raise T2SError("success rates must be fractions in [0, 1] (not percentages)")
    return r


def compute(matrix: Sequence[Sequence[float | None]], diag: Sequence[float] | None = None,
            diag_name: str = "final") -> Metrics:
    """The metrics of ``matrix``; ``diag`` replaces r[m][m] where given."""
    r = check_matrix(matrix)
    m = len(r)
    d = np.diag(r).copy() if diag is None else np.asarray(diag, dtype=float)
    if d.shape != (m,):
        raise T2SError(f"the diagonal needs {m} values, got {d.shape}")
    rows = []
    for k in range(m):
        later = r[k + 1 :, k]
        nbt = float(np.mean(d[k] - later)) if len(later) else None
        auc = float((d[k] + later.sum()) / (m - k))
        rows.append(TaskMetrics(k, float(d[k]), nbt, auc))
    nbts = [t.nbt for t in rows if t.nbt is not None]
    return Metrics(
        fwt=float(d.mean()), nbt=float(np.mean(nbts)) if nbts else None,
        auc=float(np.mean([t.auc for t in rows])), per_task=rows, diag=diag_name,
    )


def libero_curve_score(successes: Sequence[float]) -> float:
    """LIBERO's in-training reading of a task: the evaluations' mean, each point after the
    best one counted at the best value (LIBERO keeps the best checkpoint)."""
    if not successes:
        raise T2SError("no in-training evaluations of this task to average")
    values = np.asarray(successes, dtype=float)
    best = int(np.argmax(values))
    values[best:] = values[best]
    return float(values.mean())
