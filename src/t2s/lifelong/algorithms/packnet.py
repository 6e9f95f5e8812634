"""PackNet: after each task prune most of its free weights, retrain the rest, freeze them.

Every weight matrix of the ``nn.Linear`` twin gets an owner per entry (−1: free). Task k
takes all free entries; after training it releases the ``prune`` fraction with the smallest
magnitude (set to zero, free again), retrains its kept entries for ``retrain_epochs`` and
freezes them. Evaluating task j uses the entries owned by tasks ≤ j only. Vectors (biases)
are learnt with the first task and frozen with it, as in the original PackNet. Owners are
buffers of the checkpoint, so a resumed run packs the same way.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import numpy as np
import torch

from t2s.data.dataset import WindowDataset
from t2s.lifelong.algorithms.base import Algorithm, register
from t2s.lifelong.trainer import train_task


@register("packnet")
class PackNet(Algorithm):
    options = {"prune": 0.75, "retrain_epochs": None}

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.packed = {n: p for n, p in self.policy.named_parameters() if p.dim() >= 2}
        self.owner = {n: torch.full(p.shape, -1, dtype=torch.int16) for n, p in self.packed.items()}
        self.current = -1

    def start_task(self, k: int, features) -> None:
        self.current = k
        for owner in self.owner.values():
            owner[owner == -1] = k
        for n, p in self.policy.named_parameters():
            if n not in self.packed:
                p.requires_grad_(k == 0)
        self._frozen = {n: p.detach().clone() for n, p in self.packed.items()}

    def after_step(self) -> None:
        """Undo any change (gradient or weight decay) to entries the current task does not own."""
        with torch.no_grad():
            for n, p in self.packed.items():
                keep = self.owner[n] != self.current
                p[keep] = self._frozen[n][keep]

    def end_task(self, k: int, data: WindowDataset) -> None:
        with torch.no_grad():
            for n, p in self.packed.items():
                mine = self.owner[n] == k
                values = p[mine].abs()
                if values.numel() == 0:
                    continue
                cut = torch.quantile(values.float(), float(self.opts["prune"])) if values.numel() > 1 else values[0]
                release = mine & (p.abs() <= cut)
                self.owner[n][release] = -1
                p[release] = 0.0
                self._frozen[n] = p.detach().clone()
        epochs = self.opts["retrain_epochs"] or max(1, self.config.train.epochs // 5)
        retrain = type(self.config.train)(**{**vars(self.config.train), "epochs": int(epochs)})
        rng = np.random.default_rng(np.random.SeedSequence([self.config.seed, k, 13]))
        train_task(self.policy, k, data, retrain, rng, after_step=self.after_step)

    @contextlib.contextmanager
    def evaluating(self, j: int) -> Iterator[None]:
        """Entries owned by tasks after j (or free) are zero while task j is evaluated."""
        saved = {n: p.detach().clone() for n, p in self.packed.items()}
        with torch.no_grad():
            for n, p in self.packed.items():
                p[(self.owner[n] > j) | (self.owner[n] == -1)] = 0.0
        try:
            yield
        finally:
            with torch.no_grad():
                for n, p in self.packed.items():
                    p.copy_(saved[n])

    def state_dict(self) -> dict:
        return {**super().state_dict(), "owner": self.owner}

    def load_state_dict(self, state: dict) -> None:
        super().load_state_dict(state)
        self.owner = state["owner"]
