"""M2Distill: experience replay plus multi-modal distillation from the previous task's policy.

Roy et al., "M2Distill: Multi-Modal Distillation for Lifelong Imitation Learning" (arXiv
2410.00064, ICRA 2025). No code is public; this follows the paper's description. While task
k > 0 trains, the policy as it was after task k−1 is a frozen teacher, and each step adds to
LIBERO's ER (``er.py``: the replay batch's behaviour-cloning loss) four distillation terms,
on the current batch and on the replay batch alike, each batch's terms and behaviour cloning
from one forward of the student (so one dropout draw, and no second forward):

- ``image``: squared L2 between teacher and student latents of each camera (agentview and
  eye-in-hand), summed over the two;
- ``text``: the same for the projected language embedding;
- ``extra``: the same for the proprioception (joint and gripper states; one input map here);
- ``policy``: with the GMM head, KL(π_old ‖ π_new) by Monte Carlo — ``kl_samples`` chunks
  drawn from the teacher's mixture per step, the mean of log π_old(a) − log π_new(a); with
  the MSE head, which has no distribution, the squared L2 between the two predicted chunks.

A latent is what the modality's input map makes of its frozen features (``Policy.encode``):
M2Distill's encoders are LIBERO's trained ResNets and its language projection, ours are the
maps after the frozen EfficientNet and MiniLM features. Each squared L2 is averaged over the
latent's dimensions and the batch's steps, so the terms' scale does not grow with the width.
The teacher acts in eval mode (no dropout); the student trains as usual.

The paper's text gives the terms but, as far as we could read, not their weights or the KL's
sample count: ``image``, ``text`` and ``extra`` (each 1.0), ``policy`` (0.1) and
``kl_samples`` (4) are options, not paper values. ``policy`` is the one tuned: 0.1 won a
sweep over 0.1, 1 and 10 on libero_goal's first three tasks and init states 20–29, which no
reported run rolls out (laptop profile, so the MSE head's L2 term; at 1 and 10 the student
learnt neither new task, 0 %); for the GMM head's KL it is untuned. The replay memory is
ER's (``n_memories``, ``memory``).
"""

from __future__ import annotations

import copy
from typing import Any

import torch
from torch import Tensor

from t2s import T2SError
from t2s.data.features import TaskFeatures
from t2s.lifelong.algorithms.base import register
from t2s.lifelong.algorithms.er import ExperienceReplay
from t2s.lifelong.trainer import StepLoss
from t2s.models.heads import GMMHead
from t2s.models.policy import Policy

#: The distillation terms, and which ``Policy.encode`` latents each compares.
LATENTS = {"image": ("agentview", "eye_in_hand"), "text": ("language",), "extra": ("proprio",)}


@register("m2distill")
class M2Distill(ExperienceReplay):
    """Options: the weights ``image``, ``text``, ``extra`` (1.0 each), ``policy`` (0.1),
    ``kl_samples`` (4, the GMM head's Monte-Carlo draws per step), and ER's ``n_memories``
    and ``memory``."""

    option_defaults = {**ExperienceReplay.option_defaults,
                       "image": 1.0, "text": 1.0, "extra": 1.0, "policy": 0.1, "kl_samples": 4}

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        for name in (*LATENTS, "policy"):
            if float(self.options[name]) < 0:
                raise T2SError(f"m2distill's {name} weight must be ≥ 0, not {self.options[name]!r}")
        if int(self.options["kl_samples"]) < 1:
            raise T2SError(f"m2distill's kl_samples must be at least 1, not {self.options['kl_samples']!r}")
        self.teacher: Policy | None = None

    def start_task(self, k: int, features: TaskFeatures) -> None:
        """The policy as it is now — after task k−1 — becomes the frozen teacher of task k."""
        self.teacher = None
        if k > 0:
            self.teacher = copy.deepcopy(self.policy).eval().requires_grad_(False)

    def step_loss(self, k: int) -> StepLoss:
        """Task 0: behaviour cloning. Later tasks: on the current batch and on ER's replay batch,
        behaviour cloning plus the distillation terms (ER's ``extra_loss`` is not used)."""
        if self.teacher is None:
            return super().step_loss(k)
        replayed = self.replay_batches(k) if self.kept else None

        def loss(current: dict[str, Tensor]) -> Tensor:
            total = self.distilled_loss(current, k)
            if replayed is not None:
                total = total + self.distilled_loss(next(replayed), k)
            return total

        return loss

    def distilled_loss(self, batch: dict[str, Tensor], k: int) -> Tensor:
        """Behaviour cloning plus the distillation terms on one batch, from one student forward."""
        new = self.policy(batch, k, latents=True)
        return self.policy.loss(batch, k, new) + self.distillation(batch, new, k)

    def distillation(self, batch: dict[str, Tensor], new: dict[str, Any], k: int) -> Tensor:
        """The weighted sum of the four terms (module docstring) on one batch, given the
        student's forward on it."""
        assert self.teacher is not None, "task 0 has no teacher: step_loss distils from task 1 on"
        with torch.no_grad():
            old = self.teacher(batch, k, latents=True)
        total = torch.zeros(())
        for term, keys in LATENTS.items():
            weight = float(self.options[term])
            if weight:
                total = total + weight * sum((new["latents"][key] - old["latents"][key]).pow(2).mean() for key in keys)
        weight = float(self.options["policy"])
        if weight:
            total = total + weight * self.policy_divergence(old, new)
        return total

    def policy_divergence(self, old: dict[str, Tensor], new: dict[str, Tensor]) -> Tensor:
        """KL(π_old ‖ π_new) by Monte Carlo (GMM), or the squared L2 of the predicted chunks (MSE)."""
        head = self.policy.head
        if not isinstance(head, GMMHead):
            return (new["actions"] - old["actions"]).pow(2).mean()
        with torch.no_grad():
            draws = [head.draw(old) for _ in range(int(self.options["kl_samples"]))]
            old_log_p = [head.log_prob(old, a) for a in draws]
        return torch.stack([lp - head.log_prob(new, a) for a, lp in zip(draws, old_log_p)]).mean()
