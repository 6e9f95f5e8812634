"""T2S: every parameter a pool token; each task selects tokens by language and trains fresh ones.

Nothing a finished task uses can change afterwards (the invariant, tested at policy
level), so the policy needs no replay, penalty or pruning: the runner's protocol with
``add_task`` before each task is the whole algorithm. Ablations (the paper's), as
``--algo-option name=value``: ``mu`` (the cap on shared tokens), ``guidance`` (``language``
or ``task_id`` selection) and ``naive_tokens`` (every task fresh tokens, nothing shared).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import Tensor

from t2s import T2SError
from t2s.data.dataset import WindowDataset
from t2s.data.features import TaskFeatures
from t2s.lifelong.algorithms.base import Algorithm, register
from t2s.lifelong.config import RunConfig
from t2s.models.policy import Policy, T2SPolicy


@register("t2s")
class T2S(Algorithm):
    policy: T2SPolicy
    option_defaults = {"mu": None, "guidance": None, "naive_tokens": False}

    def __init__(self, config: RunConfig, num_tasks: int, **options: Any) -> None:
        super().__init__(config, num_tasks, **options)
        #: Task k ≥ 1 -> whether every earlier task's outputs survived learning k bit for bit.
        self.unchanged: dict[int, bool] = {}
        #: Task k -> {"start"|"end": per-layer fresh vs shared tokens on the task's own windows}.
        self.balance: dict[int, dict[str, Any]] = {}
        self._before: list[dict[str, Tensor]] = []

    def configure(self, config: RunConfig) -> RunConfig:
        changes: dict[str, Any] = {}
        if self.options["mu"] is not None:
            changes["mu"] = float(self.options["mu"])
        if self.options["guidance"] is not None:
            changes["guidance"] = str(self.options["guidance"]).replace("-", "_")  # task-id as on the paper's page
        if self.options["naive_tokens"]:
            if changes.get("guidance") not in (None, "naive"):
                raise T2SError("the T2S option naive_tokens replaces the token guidance; do not combine it with "
                               "guidance")
            changes["guidance"] = "naive"
        return config.with_overrides(policy=changes) if changes else config

    def make_policy(self) -> Policy:
        return T2SPolicy(self.config.policy, num_tasks=self.num_tasks)

    def start_task(self, k: int, features: TaskFeatures) -> None:
        self._before = self._earlier_outputs(k)
        self.policy.add_task(k, features.language)
        self.balance[k] = {"start": self._balance(k, features)}

    def end_task(self, k: int, data: WindowDataset) -> None:
        self.balance[k]["end"] = self._balance(k, self.features[k])
        if k:
            after = self._earlier_outputs(k)
            self.unchanged[k] = all(torch.equal(b[key], a[key]) for b, a in zip(self._before, after) for key in b)

    def _earlier_outputs(self, k: int) -> list[dict[str, Tensor]]:
        """Tasks 0..k-1's outputs on a fixed probe batch: the run audits the invariant itself.

        The tests prove it for the policy; this check proves it for the run a user got, and
        is what lets an NBT above zero be read as evaluation noise, not forgetting.
        """
        probe = self.policy.dummy_batch(4, self.config.policy.history, seed=0)
        training = self.policy.training
        self.policy.eval()
        with torch.no_grad():
            outputs = [self.policy({**probe, "language": self._language(j).expand(4, -1)}, j) for j in range(k)]
        self.policy.train(training)
        return outputs

    def _balance(self, k: int, features: TaskFeatures) -> dict[str, dict[str, float]]:
        """Fresh vs shared tokens on 32 of the task's windows, spread over its demos (real features)."""
        windows = WindowDataset({k: features}, self.config.policy.history, self.config.policy.chunk)
        probe = windows.gather(np.linspace(0, len(windows) - 1, min(32, len(windows))).astype(int))
        return self.policy.token_balance(probe, k)

    def _language(self, j: int) -> Tensor:
        return torch.as_tensor(self.features[j].language, dtype=torch.float32)[None]

    def report(self) -> dict[str, Any]:
        return {"tokens": {str(task): {layer: vars(row) for layer, row in layers.items()}
                           for task, layers in self.policy.token_report().items()},
                "earlier_tasks_unchanged": {str(k): v for k, v in self.unchanged.items()},
                "token_balance": {str(k): v for k, v in self.balance.items()}}

    def state_dict(self) -> dict[str, Any]:
        return {**super().state_dict(), "unchanged": dict(self.unchanged), "balance": dict(self.balance)}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        super().load_state_dict(state)
        self.unchanged = dict(state.get("unchanged", {}))
        self.balance = dict(state.get("balance", {}))
