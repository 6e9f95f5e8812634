"""Training windows over cached features: what a behaviour-cloning step sees.

A sample is a window of up to ``history`` consecutive steps of one demo starting at any
step (as LIBERO's SequenceDataset with end padding): step i of the window sits at temporal
position i, as the newest step of a rolling rollout history does. Each step's target is
the chunk of the next ``chunk`` actions from that step. Steps and chunk entries past the
demo's end are padded (by repeating the last real value) and masked out of the loss.

With ``views`` > 0 each training sample's camera features come from one of that many
augmented views of its frames or from the clean frames, drawn uniformly per sample (the
whole window from the same view): LIBERO's image augmentation, cached (``t2s.data.augment``).

Batches are gathered with NumPy fancy indexing straight from the (memory-mapped) cache, so
an epoch costs no per-sample Python and no DataLoader workers.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence

import numpy as np
import torch
from torch import Tensor

from t2s import T2SError
from t2s.data.features import CAMERAS, TaskFeatures


class WindowDataset:
    """Every window of every demo of some cached tasks; ``batches`` yields shuffled batches.

    ``tasks`` maps the policy's task index to that task's features (several for multitask
    training or replay); each sample carries its task index in ``task``. ``index`` limits
    the windows to some rows of the full index (a replay memory). ``views``: how many
    augmented views ``batches`` and ``sample`` draw from (0: the clean frames only).
    """

    def __init__(self, tasks: dict[int, TaskFeatures], history: int, chunk: int,
                 index: np.ndarray | None = None, views: int = 0) -> None:
        if not tasks:
            raise T2SError("a training dataset needs at least one task's features")
        short = [f"{f.path} has {f.num_views}" for f in tasks.values() if f.num_views < views]
        if short:
            raise T2SError(f"training draws from {views} augmented views per frame but {'; '.join(short)}; "
                           f"build them with `t2s features build --views {views}`")
        self.tasks = tasks
        self.history, self.chunk, self.views = history, chunk, views
        self.index = self._all_windows() if index is None else np.asarray(index, dtype=np.int64)

    def _all_windows(self) -> np.ndarray:
        """Rows (task index, step index, last step index of its demo), one per window start."""
        rows = []
        for task, features in self.tasks.items():
            starts = features.episode_starts
            ends = starts + np.asarray(features.lengths) - 1
            for start, end in zip(starts, ends):
                steps = np.arange(start, end + 1)
                rows.append(np.stack([np.full_like(steps, task), steps, np.full_like(steps, end)], axis=1))
        return np.concatenate(rows)

    def __len__(self) -> int:
        return len(self.index)

    def batches(self, batch_size: int, rng: np.random.Generator,
                drop_last: bool = False) -> Iterator[dict[str, Tensor]]:
        """One epoch: every window once, in an order drawn from ``rng``."""
        for rows, views in self.batch_rows(batch_size, rng, drop_last):
            yield self.gather(rows, views)

    def batch_rows(self, batch_size: int, rng: np.random.Generator,
                   drop_last: bool = False) -> Iterator[tuple[np.ndarray, np.ndarray | None]]:
        """``batches``' draws without the batches: each batch's rows and views, so a stream
        can be wound forward to where a resumed run left it without gathering what it skips."""
        order = rng.permutation(len(self))
        stop = len(order) - (len(order) % batch_size if drop_last else 0)
        for first in range(0, stop, batch_size):
            rows = order[first : first + batch_size]
            yield rows, self._draw_views(len(rows), rng)

    def sample(self, batch_size: int, rng: np.random.Generator) -> dict[str, Tensor]:
        """One batch drawn with replacement (replay memories)."""
        return self.gather(rng.integers(0, len(self), batch_size), self._draw_views(batch_size, rng))

    def _draw_views(self, n: int, rng: np.random.Generator) -> np.ndarray | None:
        """Per sample, 0 for the clean frames or v for augmented view v − 1 (no draw without views,
        so a run without them sees the same batches as before views existed)."""
        return rng.integers(0, self.views + 1, n) if self.views else None

    def gather(self, rows: Sequence[int] | np.ndarray, views: np.ndarray | None = None) -> dict[str, Tensor]:
        """The windows ``rows`` of ``index`` as one batch (task ids may differ within it);
        ``views`` picks each sample's view as ``_draw_views`` does (None: the clean frames)."""
        picked = self.index[np.asarray(rows)]
        views = np.zeros(len(picked), dtype=np.int64) if views is None else np.asarray(views)
        tasks = np.unique(picked[:, 0])
        if len(tasks) == 1:
            return self._gather_task(tasks[0], picked, views)
        where = [np.flatnonzero(picked[:, 0] == t) for t in tasks]
        parts = [self._gather_task(t, picked[w], views[w]) for t, w in zip(tasks, where)]
        order = np.argsort(np.concatenate(where))  # back to the order asked for
        return {k: torch.cat([p[k] for p in parts])[order] for k in parts[0]}

    def _gather_task(self, task: int, rows: np.ndarray, views: np.ndarray) -> dict[str, Tensor]:
        features = self.tasks[int(task)]
        start, end = rows[:, 1:2], rows[:, 2:3]
        steps = start + np.arange(self.history)[None]  # (B, T)
        step_mask = steps <= end
        steps = np.minimum(steps, end)
        targets = steps[:, :, None] + np.arange(self.chunk)[None, None]  # (B, T, C)
        target_mask = (targets <= end[:, :, None]) & step_mask[:, :, None]
        targets = np.minimum(targets, end[:, :, None])
        batch = {cam: torch.from_numpy(_camera_rows(features, cam, steps, views)) for cam in CAMERAS}
        return {
            "language": torch.from_numpy(np.repeat(features.language[None], len(rows), axis=0)),
            "proprio": torch.from_numpy(features.proprio[steps]),
            **batch,
            "actions": torch.from_numpy(features.actions[targets]),
            "mask": torch.from_numpy(target_mask),
            "task": torch.full((len(rows),), int(task), dtype=torch.long),
            "step": torch.from_numpy(rows[:, 1].copy()),  # the window's first row in its task's features
        }


def _camera_rows(features: TaskFeatures, cam: str, steps: np.ndarray, views: np.ndarray) -> np.ndarray:
    """float32 features of ``steps`` (B, T): clean where ``views`` is 0, else augmented view − 1."""
    out = np.asarray(getattr(features, cam)[steps], dtype=np.float32)
    augmented = np.flatnonzero(views)
    if len(augmented):
        out[augmented] = features.views[cam][views[augmented, None] - 1, steps[augmented]]
    return out
