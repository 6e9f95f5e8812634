"""ER: experience replay. Keep windows of every finished task; each step also fits a replay batch.

As LIBERO's ER (``libero/lifelong/algos/er.py``): after task k its first ``n_memories``
windows in demo order are kept (LIBERO's ``TruncatedSequenceDataset``: the first
``n_memories`` samples of the task's dataset, not a random subset; ``memory="random"``
keeps a seeded random ``n_memories`` instead). While a later task trains, every step also
fits one replay batch of ``train.batch_size`` windows from all memories together, drawn as
LIBERO's cycled ``RandomSampler`` draws them: pass after pass over the memories, each pass
in a fresh random order (the last batch of a pass shorter), the passes starting afresh with
each task from a stream of (seed, task). Replay batches get the same input noise as the
current batch (``trainer.perturb``: LIBERO's augmentation applies to the merged batch).

LIBERO concatenates the replay batch with the current one and takes one mean over both.
The hooks add a term to the current batch's loss rather than change its batch, so here the
replay batch's mean loss is added to the current batch's mean. When both
means are over the same number of loss terms (two full batches of windows whose targets are
all real: the usual case) that sum is exactly twice the concatenated mean, so the gradient
has the same direction and AdamW's step is the same up to its ``eps`` (Adam is invariant to
a constant scale of the loss). Three things differ: gradient clipping sees twice the norm
(``train.grad_clip`` acts as half LIBERO's threshold; at LIBERO's 100 it rarely binds); a
short batch (the last of an epoch or of a replay pass) or windows with padded targets near
a demo's end weigh the two halves equally instead of per term; and the epoch loss the run
records includes the replay term.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
from torch import Tensor

from t2s import T2SError
from t2s.data.dataset import WindowDataset
from t2s.lifelong.algorithms.base import ExtraLoss, register
from t2s.lifelong.algorithms.sequential import Sequential
from t2s.lifelong.trainer import perturb
from t2s.seeding import stream_rng

MEMORIES = ("first", "random")


@register("er")
class ExperienceReplay(Sequential):
    """Options: ``n_memories`` windows kept per task (1000); ``memory``: which ones —
    ``first`` (LIBERO's: the task's first windows in demo order) or ``random`` (a seeded
    random subset)."""

    option_defaults = {"n_memories": 1000, "memory": "first"}

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        if self.options["memory"] not in MEMORIES:
            raise T2SError(f"er's memory option must be one of {', '.join(MEMORIES)}, not {self.options['memory']!r}")
        if int(self.options["n_memories"]) < 1:
            raise T2SError(f"er's n_memories must be at least 1, not {self.options['n_memories']!r}")
        self.kept: dict[int, np.ndarray] = {}  # finished task -> its remembered window rows
        self.replayed = 0  # replay batches drawn while the current task trains
        self._resume_at = 0  # how many of them a task resumed inside its epochs had drawn

    def extra_loss(self, k: int) -> ExtraLoss | None:
        if not self.kept:
            return None
        replayed = self.replay_batches(k)
        return lambda current: self.policy.loss(next(replayed), k)  # the Linear twin ignores the task index

    def replay_batches(self, k: int) -> Iterator[dict[str, Tensor]]:
        """While task k trains: replay batches from every memory, input noise applied, endlessly."""
        memory = WindowDataset(
            {t: self.features[t] for t in self.kept}, self.config.policy.history, self.config.policy.chunk,
            index=np.concatenate([self.kept[t] for t in sorted(self.kept)]), views=self.config.train.feature_views,
        )
        # Task k's replay stream: a task resumed inside its epochs winds it forward past the
        # batches it had drawn before it stopped (``load_training_state``).
        rng = stream_rng(self.config.seed, "er.replay", k)
        train, skip = self.config.train, self._resume_at
        self.replayed, self._resume_at = skip, 0
        while True:
            for rows, views in memory.batch_rows(train.batch_size, rng):
                if skip:
                    skip -= 1
                    continue
                self.replayed += 1
                yield perturb(memory.gather(rows, views), self.policy, train)

    def training_state(self) -> dict:
        return {"replayed": self.replayed}

    def load_training_state(self, state: dict) -> None:
        self._resume_at = int(state["replayed"])

    def end_task(self, k: int, data: WindowDataset) -> None:
        own = data.index[data.index[:, 0] == k]  # in demo order, each demo's windows in step order
        n = int(self.options["n_memories"])
        if self.options["memory"] == "random":
            order = stream_rng(self.config.seed, "er.memory", k).permutation(len(own))
            self.kept[k] = own[order[:n]]
        else:
            self.kept[k] = own[:n].copy()

    def state_dict(self) -> dict:
        return {**super().state_dict(), "kept": {str(t): rows.tolist() for t, rows in self.kept.items()}}

    def load_state_dict(self, state: dict) -> None:
        super().load_state_dict(state)  # checkpoints of older versions also hold an "rng": no longer used
        self.kept = {int(t): np.asarray(rows, dtype=np.int64) for t, rows in state["kept"].items()}
