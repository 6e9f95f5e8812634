"""EWC: online elastic weight consolidation (LIBERO's defaults: lambda 5e4, gamma 0.9).

After each task the diagonal empirical Fisher (squared gradients of the task's loss,
averaged over batches) is folded into a running estimate, F ← γ·F + F_k, and the
parameters are remembered; later tasks pay λ/2 · Σ F (θ − θ*)² for moving them.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch
from torch import Tensor

from t2s.data.dataset import WindowDataset
from t2s.lifelong.algorithms.base import Algorithm, register


@register("ewc")
class EWC(Algorithm):
    options = {"lam": 5e4, "gamma": 0.9, "fisher_batches": 50}

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.fisher: dict[str, Tensor] = {}
        self.anchor: dict[str, Tensor] = {}

    def extra_loss(self, k: int) -> Callable[[], Tensor] | None:
        if not self.fisher:
            return None
        params = dict(self.policy.named_parameters())
        lam = float(self.opts["lam"])

        def penalty() -> Tensor:
            return 0.5 * lam * sum((self.fisher[n] * (params[n] - self.anchor[n]) ** 2).sum() for n in self.fisher)

        return penalty

    def end_task(self, k: int, data: WindowDataset) -> None:
        params = {n: p for n, p in self.policy.named_parameters() if p.requires_grad}
        fisher = {n: torch.zeros_like(p) for n, p in params.items()}
        rng = np.random.default_rng(np.random.SeedSequence([self.config.seed, k, 11]))
        batches = int(self.opts["fisher_batches"])
        self.policy.train()
        for _ in range(batches):
            self.policy.zero_grad(set_to_none=True)
            self.policy.loss(data.sample(self.config.train.batch_size, rng), k).backward()
            for n, p in params.items():
                if p.grad is not None:
                    fisher[n] += p.grad.detach() ** 2 / batches
        self.policy.zero_grad(set_to_none=True)
        gamma = float(self.opts["gamma"])
        self.fisher = {n: gamma * self.fisher[n] + f if n in self.fisher else f for n, f in fisher.items()}
        self.anchor = {n: p.detach().clone() for n, p in params.items()}

    def state_dict(self) -> dict:
        return {**super().state_dict(), "fisher": self.fisher, "anchor": self.anchor}

    def load_state_dict(self, state: dict) -> None:
        super().load_state_dict(state)
        self.fisher, self.anchor = state["fisher"], state["anchor"]
