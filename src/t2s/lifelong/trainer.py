"""Behaviour cloning of one task on cached features: LIBERO's optimiser and schedule.

Per task a fresh AdamW over exactly what the policy says the task may change
(``trainable_parameters``), a cosine schedule to ``lr_min`` over the task's steps, gradient
clipping, dropout on. ``step_loss`` lets an algorithm say what a step minimises (EWC's
penalty added, a replay batch's loss, a distillation on the step's batch) without another
copy of this loop. ``checkpoint`` hands out a :class:`TrainProgress` after every epoch and
``resume`` takes one back, so a task cut short goes on from its last saved epoch exactly as
if it had never stopped.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from torch import Tensor, nn

from t2s.data.dataset import WindowDataset
from t2s.lifelong.config import TrainConfig
from t2s.threads import flush_denormals, torch_threads

if TYPE_CHECKING:
    from t2s.models.policy import Policy

#: A training step's whole loss, from its batch (input noise applied).
StepLoss = Callable[[dict[str, Tensor]], Tensor]


@dataclass
class EpochStats:
    epoch: int  # 1-based
    loss: float
    seconds: float
    samples: int


@dataclass
class TrainProgress:
    """Where ``train_task`` stands after an epoch, besides the weights: what it needs to go on
    as the uninterrupted loop would (the optimiser's moments, the schedule's step, both random
    streams a step draws from)."""

    epochs: list[EpochStats]
    optimizer: dict[str, Any]
    schedule: dict[str, Any]
    batch_rng: Mapping[str, Any]  # the numpy generator's state: the batch order
    torch_rng: Tensor  # torch's global generator: dropout and input noise

    @property
    def last_epoch(self) -> int:
        return self.epochs[-1].epoch

    def to_dict(self) -> dict[str, Any]:
        return {**vars(self), "epochs": [asdict(e) for e in self.epochs]}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainProgress:
        return cls(**{**data, "epochs": [EpochStats(**e) for e in data["epochs"]]})


def make_optimizer(params: list[nn.Parameter], config: TrainConfig, total_steps: int):
    # fused: one kernel over all tensors; the default per-tensor loops took 7.9 ms of a
    # 40.9 ms laptop T2S step, fused 2.5 (benchmarks/results/training_step.md)
    optimizer = torch.optim.AdamW(params, lr=config.lr, weight_decay=config.weight_decay, fused=True)
    floor = config.lr_min / config.lr

    def factor(step: int) -> float:  # cosine from 1 to lr_min/lr
        progress = min(step / max(total_steps, 1), 1.0)
        return floor + (1.0 - floor) * 0.5 * (1.0 + math.cos(math.pi * progress))

    return optimizer, torch.optim.lr_scheduler.LambdaLR(optimizer, factor)


def perturb(batch: dict[str, Tensor], policy: Policy, config: TrainConfig) -> dict[str, Tensor]:
    """The batch with the configured input noise (drawn from torch's seeded generator)."""
    if config.feature_noise <= 0 and config.proprio_noise <= 0:
        return batch
    batch = dict(batch)
    for key in ("agentview", "eye_in_hand"):
        batch[key] = batch[key] + config.feature_noise * torch.randn_like(batch[key])
    batch["proprio"] = batch["proprio"] + config.proprio_noise * policy.proprio_std * torch.randn_like(batch["proprio"])
    return batch


def train_task(
    policy: Policy,
    task: int,
    data: WindowDataset,
    config: TrainConfig,
    rng: np.random.Generator,
    after_epoch: Callable[[EpochStats], None] | None = None,
    step_loss: StepLoss | None = None,
    after_step: Callable[[], None] | None = None,
    progress: Callable[[EpochStats], None] | None = None,
    checkpoint: Callable[[TrainProgress], None] | None = None,
    resume: TrainProgress | None = None,
) -> list[EpochStats]:
    """Train ``policy`` on task ``task`` for ``config.epochs`` epochs; one stats row per epoch.

    ``step_loss``: what each step minimises (default: the policy's behaviour-cloning loss).
    ``after_epoch`` runs after each epoch (evaluation, checkpoints); ``progress`` too, for
    display. ``after_step`` runs after each optimiser step (PackNet restores frozen weights).
    The batch order comes from ``rng`` alone, so a seed fixes the whole run.
    ``checkpoint`` gets the loop's state after each epoch (after ``after_epoch``); ``resume``,
    one such state with the policy's weights of that epoch loaded, goes on from the next.
    """
    params = [p for p in policy.trainable_parameters() if p.requires_grad]
    per_epoch = math.ceil(len(data) / config.batch_size)
    optimizer, schedule = make_optimizer(params, config, per_epoch * config.epochs)
    step_loss = step_loss or (lambda batch: policy.loss(batch, task))
    history: list[EpochStats] = []
    if resume is not None:
        history = list(resume.epochs)
        optimizer.load_state_dict(resume.optimizer)
        schedule.load_state_dict(resume.schedule)
        rng.bit_generator.state = resume.batch_rng
        torch.set_rng_state(resume.torch_rng)
    with torch_threads(config.threads), flush_denormals():
        for epoch in range(len(history) + 1, config.epochs + 1):
            policy.train()
            start, total, count = time.perf_counter(), 0.0, 0
            for batch in data.batches(config.batch_size, rng):
                batch = perturb(batch, policy, config)
                loss = step_loss(batch)
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                torch.nn.utils.clip_grad_norm_(params, config.grad_clip)
                optimizer.step()
                schedule.step()
                if after_step is not None:
                    after_step()
                total += float(loss.detach()) * len(batch["task"])
                count += len(batch["task"])
            stats = EpochStats(epoch, total / count, time.perf_counter() - start, count)
            history.append(stats)
            if progress:
                progress(stats)
            if after_epoch:
                after_epoch(stats)
            if checkpoint:
                checkpoint(TrainProgress(list(history), optimizer.state_dict(), schedule.state_dict(),
                                         rng.bit_generator.state, torch.get_rng_state()))
    return history
