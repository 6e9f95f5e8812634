"""EWC: online elastic weight consolidation, as LIBERO's (``libero/lifelong/algos/ewc.py``).

After each task k the diagonal empirical Fisher F_k is estimated with one full pass over
the task's windows — every window once, in batches of ``train.batch_size`` (the last one
shorter) in a seeded random order, dropout on and the training input noise applied (LIBERO's
``compute_loss`` augments): per batch the squared gradient of the batch's mean loss, averaged
over the batches. It is folded into a running estimate, F ← γ·F + F_k, and the parameters
θ* are remembered; while later tasks train, each step adds ``lam · Σ F (θ − θ*)²`` (no ½,
as LIBERO's ``e_lambda · penalty``).

λ = 5e4 is LIBERO's, chosen for its GMM head's negative log-likelihood. With the MSE head
(the laptop and paper profiles' ``policy.head="mse"``) the loss, and so F, has another
scale, and the same λ weighs the penalty differently against the loss; t2s does not
recalibrate it: set ``lam`` to taste (``--algo-option lam=…``).
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

from t2s.data.dataset import WindowDataset
from t2s.lifelong.algorithms.base import register
from t2s.lifelong.algorithms.sequential import Sequential
from t2s.lifelong.trainer import perturb
from t2s.seeding import stream_rng, stream_seed


@register("ewc")
class EWC(Sequential):
    """Options: ``lam`` (λ, 5e4) and ``gamma`` (γ, 0.9), LIBERO's ``e_lambda`` and ``gamma``."""

    option_defaults = {"lam": 5e4, "gamma": 0.9}

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.fisher: dict[str, Tensor] = {}
        self.anchor: dict[str, Tensor] = {}

    def penalty(self) -> Tensor:
        """``lam · Σ F (θ − θ*)²`` over the remembered parameters (zero before any task ended)."""
        params = dict(self.policy.named_parameters())
        total = sum((self.fisher[n] * (params[n] - self.anchor[n]) ** 2).sum() for n in self.fisher)
        return float(self.options["lam"]) * torch.as_tensor(total)

    def extra_loss(self, k: int) -> Callable[[], Tensor] | None:
        return self.penalty if self.fisher else None

    def fisher_pass(self, k: int, data: WindowDataset) -> dict[str, Tensor]:
        """Task k's diagonal empirical Fisher: one pass over ``data`` (see the module doc).

        The window order comes from (seed, k, 11) and the input noise and dropout from a torch
        stream of the same, forked, so the pass draws nothing from (and changes nothing in)
        the training streams.
        """
        params = {n: p for n, p in self.policy.named_parameters() if p.requires_grad}
        fisher = {n: torch.zeros_like(p) for n, p in params.items()}
        rng = stream_rng(self.config.seed, "ewc.fisher", k)
        batches = 0
        self.policy.train()
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(stream_seed(self.config.seed, "ewc.fisher", k))
            for batch in data.batches(self.config.train.batch_size, rng):
                self.policy.zero_grad(set_to_none=True)
                self.policy.loss(perturb(batch, self.policy, self.config.train), k).backward()
                for n, p in params.items():
                    if p.grad is not None:
                        fisher[n] += p.grad.detach() ** 2
                batches += 1
        self.policy.zero_grad(set_to_none=True)
        return {n: f / max(batches, 1) for n, f in fisher.items()}

    def end_task(self, k: int, data: WindowDataset) -> None:
        fisher = self.fisher_pass(k, data)
        gamma = float(self.options["gamma"])
        self.fisher = {n: gamma * self.fisher[n] + f if n in self.fisher else f for n, f in fisher.items()}
        self.anchor = {n: p.detach().clone() for n, p in self.policy.named_parameters() if n in fisher}

    def state_dict(self) -> dict:
        return {**super().state_dict(), "fisher": self.fisher, "anchor": self.anchor}

    def load_state_dict(self, state: dict) -> None:
        super().load_state_dict(state)
        self.fisher, self.anchor = state["fisher"], state["anchor"]
