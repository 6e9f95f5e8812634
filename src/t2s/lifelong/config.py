"""Typed run configuration with named profiles: policy sizes, training and evaluation.

``paper`` is LIBERO's lifelong protocol with the T2S paper's policy; ``laptop`` is sized
for a 2-core CPU; ``smoke`` runs in seconds for CI. Every run writes its fully resolved
config, so a result can always be traced to the exact settings that made it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any, Literal

from t2s import T2SError
from t2s.dataclass_checks import absent, check_choices, fill_absent
from t2s.models.policy import PolicyConfig


@dataclass(frozen=True)
class TrainConfig:
    """Behaviour cloning of one task (LIBERO's lifelong defaults)."""

    epochs: int = 50
    batch_size: int = 32
    lr: float = 1e-4
    lr_min: float = 1e-5  # cosine schedule from lr down to lr_min over the task's steps
    weight_decay: float = 1e-4
    grad_clip: float = 100.0
    threads: int = 1  # torch intra-op threads; one is fastest for these small models here
    # Gaussian noise added to the cached features (std, in feature units; EfficientNet-Lite0
    # pooled features have std ~0.9) and to standardised proprioception while training:
    # the frozen features of a rollout never equal a demo's exactly.
    feature_noise: float = 0.0
    proprio_noise: float = 0.0
    # LIBERO's image augmentation (shift and colour jitter), cached: each sample's cameras come
    # from one of this many augmented views of its frames, or from the clean ones, drawn
    # uniformly; the cache must hold them (`t2s features build --views N`). 0: clean frames only.
    feature_views: int = 0
    # While a task trains, save its progress (the epoch's weights, the optimiser, the random
    # streams: `checkpoints/task_K.partial.pt`) after an epoch once this many minutes have
    # passed since the last save; a task cut short goes on from there. 0: after every epoch.
    # Results do not depend on it.
    checkpoint_minutes: float = 5.0

    def __post_init__(self) -> None:
        if self.checkpoint_minutes < 0:
            raise T2SError(f"train.checkpoint_minutes={self.checkpoint_minutes}: give minutes ≥ 0 "
                           "(0: save a task's progress after every epoch)")


LIBERO_INIT_STATES = 50  # evaluation init states per task, in every suite
Selection = Literal["last", "libero"]
Backend = Literal["process", "ray"]


@dataclass(frozen=True)
class EvalConfig:
    """Rollouts in the simulator from the suite's evaluation init states."""

    episodes: int = 20
    max_steps: int = 600
    # Evaluate the current task every N epochs, and after epoch 1 and the last. 0: after the
    # last only — no epoch-1 reading of the diagonal, at one evaluation less per task (a
    # single-task table, where only the trained policy counts).
    every: int = 5
    workers: int = 2  # env processes; the policy acts in the main process (results do not depend on W)
    # Where the W envs run: ``process`` (processes on this machine) or ``ray`` (Ray actors,
    # anywhere on the cluster this process joins, ``t2s.envs.ray_pool``); same episodes.
    backend: Backend = field(default="process", metadata=absent("process"))
    # Intra-op threads of the policy in the main process, which shares the cores with the env
    # workers (they encode their cameras on one thread each): with more, every op waits for
    # a descheduled thread.
    threads: int = 1
    greedy: bool = False  # GMM: sample (LIBERO) or take the likeliest mode's mean
    # Which weights a task ends with. ``last``: those after its last epoch, so no reported
    # number was chosen on the init states it is reported on (the in-training evaluations
    # stay for the epoch-1 and LIBERO readings of the diagonal). ``libero``: LIBERO's own
    # rule — evaluate from epoch 0 (before training) and reload the evaluation with the
    # strictly best success, on the very states every row reports; for comparison with
    # LIBERO's numbers, at one more evaluation per task.
    select: Selection = "last"
    # Copy an evaluation whose policy fingerprint, task and settings equal an earlier one's
    # instead of rolling it out again (marked ``reused_from`` in results.json): the simulator
    # and the episode seeds are deterministic, so the rollouts would repeat exactly. Never
    # with a sampling head (its seed differs per evaluation) or while recording videos.
    reuse_identical: bool = True
    # The first of the evaluation init states rolled out (``first_state`` … ``first_state +
    # episodes − 1``; LIBERO's: 0). A setting chosen on runs with states no reported run rolls
    # out (e.g. 20 with 10 episodes) is not chosen on the episodes it is reported on.
    first_state: int = field(default=0, metadata=absent(0))

    def __post_init__(self) -> None:
        check_choices(self)
        if self.every < 0:
            raise T2SError(f"eval.every={self.every}: give N > 0 (every N epochs, epoch 1 and the last) or 0 "
                           "(after the last epoch only)")
        if self.first_state < 0 or self.first_state + self.episodes > LIBERO_INIT_STATES:
            raise T2SError(f"eval.first_state={self.first_state} with eval.episodes={self.episodes} asks for init "
                           f"states beyond the {LIBERO_INIT_STATES} every LIBERO task has: keep first_state + "
                           f"episodes ≤ {LIBERO_INIT_STATES}")


@dataclass(frozen=True)
class RunConfig:
    profile: str
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    seed: int = 0

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> RunConfig:
        data = {**data, "eval": dict(data.get("eval", {}))}
        if data["eval"].pop("keep_best", False):
            raise T2SError(
                "the stored run config has eval.keep_best: the run was started by a t2s that kept each task's "
                "best epoch as evaluated on the reported init states; this version cannot continue it with that "
                "rule (its results still read: t2s metrics / t2s report); start a new run"
            )
        try:
            return cls(
                profile=data["profile"], seed=data["seed"],
                policy=PolicyConfig.stored(data["policy"]),
                train=TrainConfig(**data["train"]), eval=EvalConfig(**fill_absent(EvalConfig, data["eval"])),
            )
        except (KeyError, TypeError) as err:
            raise T2SError(f"the stored run config does not fit this version of t2s ({err})") from None

    def differences(self, other: RunConfig, unread: Sequence[str] = ()) -> list[str]:
        """``section.field: mine → other's`` for every setting in effect that differs
        (``PolicyConfig.in_effect``: a GMM setting counts only where both policies have that
        head; ``unread``, the policy class's ``Policy.unread``, never counts)."""
        mine, theirs = self.to_dict(), other.to_dict()
        mine["policy"], theirs["policy"] = self.policy.in_effect(unread), other.policy.in_effect(unread)
        out = [f"{k}: {mine[k]!r} → {theirs[k]!r}" for k in ("profile", "seed") if mine[k] != theirs[k]]
        for section in ("policy", "train", "eval"):
            out += [f"{section}.{k}: {v!r} → {theirs[section][k]!r}" for k, v in mine[section].items()
                    if k in theirs[section] and theirs[section][k] != v]
        return out

    def with_overrides(self, **sections: dict[str, Any]) -> RunConfig:
        """Override fields per section, e.g. ``train={"epochs": 3}``; unknown names are errors."""
        changes = {}
        for section, values in sections.items():
            current = getattr(self, section)
            known = {f.name for f in fields(current)}
            unknown = set(values) - known
            if unknown:
                raise T2SError(f"unknown {section} setting(s) {sorted(unknown)}; known: {sorted(known)}")
            changes[section] = replace(current, **values)
        return replace(self, **changes)


def profile(name: str, seed: int = 0) -> RunConfig:
    """The named profile (``PROFILES``)."""
    if name not in PROFILES:
        raise T2SError(f"unknown profile {name!r}; choose one of: {', '.join(PROFILES)}")
    policy, train, evaluation = PROFILES[name]
    # The run seed also draws the initial weights: runs over seeds vary their initialisation.
    return RunConfig(profile=name, policy=PolicyConfig.profile(policy, seed=seed), train=TrainConfig(**train),
                     eval=EvalConfig(**evaluation), seed=seed)


#: name -> (policy profile, TrainConfig fields, EvalConfig fields)
PROFILES: dict[str, tuple[str, dict[str, Any], dict[str, Any]]] = {
    # LIBERO's protocol with the paper's policy (LIBERO's sizes, MSE head).
    "paper": ("paper", {}, {}),
    # 2 CPU cores: a smaller transformer with one step of history learns a task in ~6 min at
    # a 10x larger lr with input noise; 60 epochs, not 20 (libero_object 0: 8/10 vs 5/10,
    # benchmarks/results/single_task.md). The current task is evaluated after epoch 1 and at
    # the end, 10 episodes per evaluation at LIBERO's 600-step cap (a 400-step cap left no
    # time for two libero_goal tasks whose generated demos take up to 550 steps).
    "laptop": ("laptop", {"epochs": 60, "lr": 1e-3, "lr_min": 1e-4, "batch_size": 64,
                          "feature_noise": 0.1, "proprio_noise": 0.2},
               {"episodes": 10, "every": 60}),
    # CI: seconds per task; numbers mean nothing, every code path runs.
    "smoke": ("test", {"epochs": 2, "batch_size": 8, "lr": 1e-3, "checkpoint_minutes": 0},
              {"episodes": 2, "max_steps": 20, "every": 1}),
}
