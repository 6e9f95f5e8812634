"""T2S: every parameter a pool token; each task selects tokens by language and trains fresh ones.

Nothing a finished task uses can change afterwards (the invariant, tested at policy
level), so the policy needs no replay, penalty or pruning: the runner's protocol with
``add_task`` before each task is the whole algorithm. Ablations (the paper's): ``mu``
(the cap on shared tokens), ``guidance`` (language or task-id selection) and
``naive_tokens`` (every task fresh tokens, nothing shared).
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

from t2s import T2SError
from t2s.data.features import TaskFeatures
from t2s.lifelong.algorithms.base import Algorithm, register
from t2s.models.policy import Policy, T2SPolicy


@register("t2s")
class T2S(Algorithm):
    options = {"mu": None, "guidance": None, "naive_tokens": False}

    def make_policy(self) -> Policy:
        policy_config = self.config.policy
        changes: dict[str, Any] = {}
        if self.opts["mu"] is not None:
            changes["mu"] = float(self.opts["mu"])
        if self.opts["guidance"] is not None:
            changes["guidance"] = self.opts["guidance"]
        if self.opts["naive_tokens"]:
            if changes.get("guidance") not in (None, "naive"):
                raise T2SError("--naive-tokens replaces the token guidance; do not combine it with --guidance")
            changes["guidance"] = "naive"
        return T2SPolicy(replace(policy_config, **changes), num_tasks=self.num_tasks)

    def start_task(self, k: int, features: TaskFeatures) -> None:
        self.policy.add_task(k, features.language)

    def report(self) -> dict[str, Any]:
        return {"tokens": {str(task): {layer: vars(row) for layer, row in layers.items()}
                           for task, layers in self.policy.token_report().items()}}
