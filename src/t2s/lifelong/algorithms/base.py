"""The interface every lifelong algorithm implements, and the registry that names them.

A lifelong run (``t2s.lifelong.runner.LifelongRun``) owns the protocol — epochs,
evaluations, checkpoints, resume — and asks the algorithm for its plan and its hooks:

    plan(num_tasks)             the training stages and the row of the success matrix each
                                ends with (one task after another; multitask: all at once)
    start_task(k, features)     before training task k (T2S selects its tokens here)
    extra_loss(k)               a term added to each step's loss, given the step's batch (EWC's
                                penalty, ER's replay batch), or None
    step_loss(k)                a step's whole loss: behaviour cloning plus extra_loss (M2Distill
                                overrides it: its terms reuse the step's own forward)
    after_step()                after every optimiser step (PackNet re-freezes weights)
    end_task(k, data)           after training task k (EWC's Fisher, PackNet's pruning, ER's memory);
                                it returns the epochs it trained itself, if any (PackNet's
                                retraining), which join the task's training record, each one
                                passed to ``epoch_done`` (the run's progress) as it ends
    evaluating(j)               the policy as it acts when task j is evaluated (PackNet masks
                                later tasks' weights), and so ``fingerprint(j)``: equal ones let
                                the run copy an evaluation instead of repeating it

Everything that must survive a resume lives in ``state_dict``; a task cut short inside its
epochs also needs what an algorithm's own streams drew so far (``training_state``: ER's
replay position), and its weights of that epoch (``snapshot``). A new algorithm is one
file: subclass :class:`Algorithm` (or :class:`~t2s.lifelong.algorithms.sequential.Sequential`
to build on plain fine-tuning of the ``nn.Linear`` twin), decorate it with
``@register("name")`` and import it in ``algorithms/__init__.py`` (or pass
``--algo package.module:Class`` to load it from anywhere). Its ``option_defaults`` are
what ``--algo-option name=value`` may set.
"""

from __future__ import annotations

import abc
import contextlib
import importlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, ClassVar

import torch
from torch import Tensor

from t2s import T2SError
from t2s.data.dataset import WindowDataset
from t2s.data.features import TaskFeatures
from t2s.lifelong.config import RunConfig
from t2s.lifelong.trainer import EpochStats, StepLoss
from t2s.models.policy import Policy

ALGORITHMS: dict[str, type[Algorithm]] = {}
#: A term added to a training step's loss, from the step's batch (input noise applied).
ExtraLoss = Callable[[dict[str, Tensor]], Tensor]


def register(name: str) -> Callable[[type[Algorithm]], type[Algorithm]]:
    def add(cls: type[Algorithm]) -> type[Algorithm]:
        cls.name = name
        ALGORITHMS[name] = cls
        return cls

    return add


def algorithm_class(name: str) -> type[Algorithm]:
    """A registered algorithm, or ``package.module:Class`` for one defined outside t2s."""
    if ":" in name:
        module, _, attr = name.partition(":")
        try:
            cls = getattr(importlib.import_module(module), attr)
        except (ImportError, AttributeError) as err:
            raise T2SError(f"cannot load algorithm {name!r}: {err}") from None
        if not (isinstance(cls, type) and issubclass(cls, Algorithm)):
            raise T2SError(f"{name} is not a t2s.lifelong.algorithms.Algorithm subclass")
        return cls
    if name not in ALGORITHMS:
        raise T2SError(f"unknown algorithm {name!r}; choose one of: {', '.join(sorted(ALGORITHMS))} "
                       "(or package.module:Class)")
    return ALGORITHMS[name]


@dataclass(frozen=True)
class Stage:
    """One training stage of a run: the tasks it trains together, then the row it evaluates."""

    trains: tuple[int, ...]  # task positions
    evaluates: tuple[int, ...]  # the row's tasks in evaluation order

    @property
    def row(self) -> int:
        """The row of the success matrix it fills (``after_task`` in results.json)."""
        return max(self.trains)


def one_task_after_another(num_tasks: int) -> list[Stage]:
    """LIBERO's protocol: task k alone, then tasks k, 0, …, k-1 (k first, while its envs are up)."""
    return [Stage((k,), (k, *range(k))) for k in range(num_tasks)]


class Algorithm(abc.ABC):
    """What a run calls; the defaults are the hooks' no-ops and LIBERO's task-by-task plan."""

    name: ClassVar[str] = "base"
    #: Options an algorithm accepts (``--algo-option name=value``) and their defaults, e.g. EWC's lam.
    option_defaults: ClassVar[dict[str, Any]] = {}

    def __init__(self, config: RunConfig, num_tasks: int, **options: Any) -> None:
        unknown = set(options) - set(self.option_defaults)
        if unknown:
            raise T2SError(f"algorithm {self.name!r} has no option(s) {sorted(unknown)}; "
                           f"it takes: {sorted(self.option_defaults) or 'none'}")
        self.num_tasks = num_tasks
        self.options = {**self.option_defaults, **options}
        self.config = self.configure(config)
        self.policy: Policy = self.make_policy()
        self.features: dict[int, TaskFeatures] = {}  # task position -> its cached features (the run's)
        #: Called with each epoch ``end_task`` trains itself; the run points it at its progress display.
        self.epoch_done: Callable[[EpochStats], None] = lambda stats: None

    @property
    def unread(self) -> tuple[str, ...]:
        """The policy settings this algorithm's policy never reads (``Policy.unread``), so
        runs that differ only there are the same run. A user's own policy class without the
        attribute: none, every setting counts."""
        return tuple(getattr(self.policy, "unread", ()))

    def configure(self, config: RunConfig) -> RunConfig:
        """The run's config with this algorithm's options applied where they set a config
        field (T2S's ``mu``), so the stored config is the one the run used."""
        return config

    @abc.abstractmethod
    def make_policy(self) -> Policy:
        """The policy this algorithm trains (built once per run, before any task)."""

    def plan(self, num_tasks: int) -> list[Stage]:
        return one_task_after_another(num_tasks)

    def start_task(self, k: int, features: TaskFeatures) -> None:
        """Before training task k."""

    def extra_loss(self, k: int) -> ExtraLoss | None:
        """While task k trains: a term added to each step's loss, computed from the step's batch
        (input noise applied), or None for plain behaviour cloning."""
        return None

    def step_loss(self, k: int) -> StepLoss:
        """While task k trains: a step's whole loss on its batch, behaviour cloning plus
        ``extra_loss``'s term. Override this instead where a term needs the step's own forward."""
        extra = self.extra_loss(k)
        if extra is None:
            return lambda batch: self.policy.loss(batch, k)
        return lambda batch: self.policy.loss(batch, k) + extra(batch)

    def end_task(self, k: int, data: WindowDataset) -> list[EpochStats] | None:
        """After training task k (with ``eval.select="libero"``, its best evaluation already
        reloaded). Returns the epochs it trained itself, numbered on from the task's own, if
        any: they join the task's training record (its loss curve and time ledger)."""
        return None

    def after_step(self) -> None:
        """After every optimiser step of the current task (PackNet re-freezes here)."""

    def evaluating(self, j: int) -> contextlib.AbstractContextManager:
        """The policy as it acts for task j, while evaluating it (PackNet masks later weights)."""
        return contextlib.nullcontext()

    def fingerprint(self, j: int) -> str:
        """The policy as it acts for task j (``Policy.fingerprint`` inside ``evaluating(j)``)."""
        with self.evaluating(j):
            return self.policy.fingerprint(j)

    def report(self) -> dict[str, Any]:
        """Anything worth keeping in results.json (T2S: its token usage)."""
        return {}

    def state_dict(self) -> dict[str, Any]:
        return {"policy": self.policy.state_dict()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.policy.load_state_dict(state["policy"])

    def training_state(self) -> dict[str, Any]:
        """While a task trains, what its steps have drawn from streams of the algorithm's own
        (a resumed epoch goes on where they stood); none by default."""
        return {}

    def load_training_state(self, state: dict[str, Any]) -> None:
        """``training_state`` back, after ``start_task`` and before ``step_loss`` of the task."""

    def snapshot(self) -> dict[str, Tensor]:
        """The parameters, copied (the runner keeps the best epoch's under LIBERO's rule)."""
        return {k: v.detach().clone() for k, v in self.policy.state_dict().items() if isinstance(v, torch.Tensor)}

    def restore(self, snapshot: dict[str, Tensor]) -> None:
        with torch.no_grad():
            for key, value in self.policy.state_dict().items():
                if key in snapshot:
                    value.copy_(snapshot[key])
