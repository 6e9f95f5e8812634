"""ER: experience replay. Keep windows of every finished task; each step also fits a replay batch.

LIBERO's ER keeps ``n_memories`` samples per task and concatenates a replay batch with
every new batch; here the replay batch (the same size, drawn with replacement from all
memories) adds its loss to the current batch's, which is the concatenated batch's mean
loss doubled: the same gradient direction, and AdamW is invariant to the scale.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from torch import Tensor

from t2s.data.dataset import WindowDataset
from t2s.lifelong.algorithms.base import Algorithm, register


@register("er")
class ExperienceReplay(Algorithm):
    options = {"n_memories": 1000}

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.kept: dict[int, np.ndarray] = {}  # finished task -> its remembered window rows
        self.rng = np.random.default_rng(np.random.SeedSequence([self.config.seed, 7]))

    def extra_loss(self, k: int) -> Callable[[], Tensor] | None:
        if not self.kept:
            return None
        memory = WindowDataset(
            {t: self.features[t] for t in self.kept}, self.config.policy.history, self.config.policy.chunk,
            index=np.concatenate(list(self.kept.values())),
        )

        def replay() -> Tensor:
            batch = memory.sample(self.config.train.batch_size, self.rng)
            return self.policy.loss(batch, k)  # the Linear twin ignores the task index

        return replay

    def end_task(self, k: int, data: WindowDataset) -> None:
        own = data.index[data.index[:, 0] == k]
        order = np.random.default_rng(np.random.SeedSequence([self.config.seed, k])).permutation(len(own))
        self.kept[k] = own[order[: int(self.opts["n_memories"])]]

    def state_dict(self) -> dict:
        return {**super().state_dict(), "kept": {str(t): rows.tolist() for t, rows in self.kept.items()},
                "rng": self.rng.bit_generator.state}

    def load_state_dict(self, state: dict) -> None:
        super().load_state_dict(state)
        self.kept = {int(t): np.asarray(rows, dtype=np.int64) for t, rows in state["kept"].items()}
        self.rng.bit_generator.state = state["rng"]
