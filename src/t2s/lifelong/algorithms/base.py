"""The interface every lifelong algorithm implements, and the registry that names them.

The runner (``t2s.lifelong.runner``) owns the protocol — task order, epochs, evaluations,
checkpoints, resume — and calls an algorithm only at these points:

    start_task(k, features)     before training task k (T2S selects its tokens here)
    training_data(k, current)   what task k trains on (ER adds its memory, multitask all)
    extra_loss(k)               a term added to each step's loss (EWC's penalty), or None
    after_step()                after every optimiser step (PackNet re-freezes weights)
    end_task(k, data)           after training task k (EWC's Fisher, PackNet's pruning)
    policy_task(j), evaluating(j)  how the policy acts when task j is evaluated
                                (and so its ``fingerprint(j)``: equal ones let the runner
                                copy an evaluation instead of repeating it)

Everything that must survive a resume lives in ``state_dict``. A new algorithm is one
file: subclass :class:`Algorithm`, decorate it with ``@register("name")`` and import it in
``algorithms/__init__.py`` (or pass ``--algo package.module:Class`` to load it from anywhere).
"""

from __future__ import annotations

import contextlib
import importlib
from collections.abc import Callable
from typing import Any, ClassVar

import torch
from torch import Tensor

from t2s import T2SError
from t2s.data.dataset import WindowDataset
from t2s.data.features import TaskFeatures
from t2s.lifelong.config import RunConfig
from t2s.models.policy import LinearPolicy, Policy

ALGORITHMS: dict[str, type[Algorithm]] = {}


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


class Algorithm:
    """Sequential fine-tuning of the ``nn.Linear`` twin: the behaviour the others build on."""

    name: ClassVar[str] = "base"
    #: Options an algorithm accepts from the command line (name -> default), e.g. EWC's lambda.
    options: ClassVar[dict[str, Any]] = {}
    #: Trained once on all tasks together (multitask), not one task after another.
    joint: ClassVar[bool] = False

    def __init__(self, config: RunConfig, num_tasks: int, **options: Any) -> None:
        unknown = set(options) - set(self.options)
        if unknown:
            raise T2SError(f"algorithm {self.name!r} has no option(s) {sorted(unknown)}; "
                           f"it takes: {sorted(self.options) or 'none'}")
        self.config = config
        self.num_tasks = num_tasks
        self.opts = {**self.options, **options}
        self.policy: Policy = self.make_policy()
        self.features: dict[int, TaskFeatures] = {}  # task position -> its cached features (runner's)

    def make_policy(self) -> Policy:
        return LinearPolicy(self.config.policy)

    def start_task(self, k: int, features: TaskFeatures) -> None:
        """Before training task k."""

    def training_data(self, k: int, current: WindowDataset) -> WindowDataset:
        return current

    def extra_loss(self, k: int) -> Callable[[], Tensor] | None:
        return None

    def end_task(self, k: int, data: WindowDataset) -> None:
        """After training task k (with ``eval.select="libero"``, its best evaluation already reloaded)."""

    def policy_task(self, j: int) -> int:
        return j

    def after_step(self) -> None:
        """After every optimiser step of the current task (PackNet re-freezes here)."""

    def evaluating(self, j: int) -> contextlib.AbstractContextManager:
        """The policy as it acts for task j, while evaluating it (PackNet masks later weights)."""
        return contextlib.nullcontext()

    def fingerprint(self, j: int) -> str:
        """The policy as it acts for task j (``Policy.fingerprint`` inside ``evaluating(j)``)."""
        with self.evaluating(j):
            return self.policy.fingerprint(self.policy_task(j))

    def report(self) -> dict[str, Any]:
        """Anything worth keeping in results.json (T2S: its token usage)."""
        return {}

    def state_dict(self) -> dict[str, Any]:
        return {"policy": self.policy.state_dict()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.policy.load_state_dict(state["policy"])

    def snapshot(self) -> dict[str, Tensor]:
        """The parameters, copied (the runner keeps the best epoch's under LIBERO's rule)."""
        return {k: v.detach().clone() for k, v in self.policy.state_dict().items() if isinstance(v, torch.Tensor)}

    def restore(self, snapshot: dict[str, Tensor]) -> None:
        with torch.no_grad():
            for key, value in self.policy.state_dict().items():
                if key in snapshot:
                    value.copy_(snapshot[key])
