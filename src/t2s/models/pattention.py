"""Pattention with a T2S token pool (Tokenformer's layer, the T2S paper's skill scaling).

A Pattention layer maps ``X (..., d_in)`` to ``Θ(X Kᵀ) V (..., d_out)``, where K and V are
the key and value tokens that the current task selected from this layer's pool of ``n``.

Storage, and why: the invariant "training task k cannot change tasks < k" must survive a
real optimizer. AdamW's weight decay and momentum move every parameter it holds whose
``.grad`` is set, an all-zero gradient included, so a pool kept as one big ``Parameter``
would decay and drift the rows that earlier tasks own. Here a token that no task uses yet
lives in a plain buffer (``fresh_keys`` /
``fresh_values``: its initial value, needed for the similarity of step 1); when task k
selects it as task-specific it is copied into task k's own ``Parameter`` block
(``key_blocks[k]``, ``value_blocks[k]``, rows in ascending token index). So:

- ``trainable_parameters()`` is exactly ``[key_blocks[k], value_blocks[k]]``;
- ``add_task`` also turns ``requires_grad`` off (and drops ``.grad``) on every other
  block, so even an optimizer built over ``model.parameters()`` skips them;
- in the forward pass only task k's own block is live; tokens it shares are gathered from
  the blocks of their owners and detached.

The selection state is three buffers, all in the state dict: ``selection`` (M_P^k per
planned task, K×n bool), ``owner`` (which task's block holds each token, -1 = unused) and
``order`` (position of each task in the sequence of ``add_task`` calls, -1 = not added).
The global mask M_G is derived from ``selection`` (their OR), so the two cannot disagree.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any, Literal

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from t2s import T2SError
from t2s.dataclass_checks import INIT_ONLY, check_choices, stored_differences

Normalisation = Literal["softmax", "l2_gelu"]
Guidance = Literal["language", "task_id", "naive"]
# A softmax needs scores of unit scale to start away from uniform attention: unit keys, with
# the 1/√d_in of dot-product attention in the forward pass. Tokenformer's 0.02 keys behind a
# matching 1/(0.02·√d_in) scale fit faster at first but diverged in training (Adam's steps,
# about lr whatever a parameter's size, are 50× larger relative to such keys;
# benchmarks/results/theta.md). l2_gelu's keys are ``PattentionConfig.key_std``.
SOFTMAX_KEY_STD = 1.0
L2_GELU_KEY_STD = 0.1  # the default key_std (PolicyConfig says why)


@dataclass(frozen=True)
class PattentionConfig:
    """One Pattention layer and its token pool.

    ``normalisation``: Θ over each row of scores A = X Kᵀ, j the number of tokens in the call.
    ``softmax`` is the T2S paper's Θ (its Eq. 1) in the form Tokenformer's code gives it
    (``nonlinear_norm_func``, softmax branch: exp(A) / ‖exp(A)‖₁ · n, i.e. j·softmax) of the
    scores scaled by 1/√d_in, with unit keys (``SOFTMAX_KEY_STD``): a plain softmax of the raw scores
    with Tokenformer's small keys starts at uniform attention, every map the mean of its
    values whatever the input, and never leaves it. ``l2_gelu`` is Tokenformer's other
    form, GeLU(√j · A / max(‖A‖₂, eps)).
    ``guidance``: how a task picks its j tokens. ``language``: the paper's Top-K by cosine
    with the instruction embedding; ``task_id``: the same rule with a seeded random
    embedding per task id (ablation); ``naive``: task k gets tokens [k·j, (k+1)·j), nothing
    shared (ablation).
    ``mu``: at most ⌊mu·j⌋ of a task's j tokens are shared with earlier tasks (mu = 1 can
    leave a task with no fresh token to train). The default 0.9 follows the paper's
    description of it ("only 10% of task-specific tokens"); its sweep is an ablation.
    ``n_layers`` and ``model_dim`` (default d_in) size Tokenformer's value init
    N(0, std = 2 / (n_layers·√model_dim)), divided by √j for softmax (j·softmax starts near the
    sum of the j values); keys are N(0, 1) for softmax, N(0, key_std) for l2_gelu.
    ``key_std``: l2_gelu divides the scores by their norm, so the keys' scale never reaches
    the output; it sets how fast Adam turns them (its steps are about lr whatever a
    parameter's size), so Tokenformer's 0.02 turns them fast relative to their size; 0.1
    fits as fast as the twin (``PolicyConfig``).
    ``seed`` draws every untrained value (``seeded_init``): the pool's initial tokens, the
    language projection (embed_dim → d_in) and the task-id embeddings.
    """

    d_in: int
    d_out: int
    n_tokens: int
    num_tasks: int
    mu: float = 0.9
    normalisation: Normalisation = "l2_gelu"  # as PolicyConfig's (measured there): one default
    guidance: Guidance = "language"
    n_layers: int = field(default=1, metadata=INIT_ONLY)
    model_dim: int | None = field(default=None, metadata=INIT_ONLY)
    embed_dim: int = 384
    eps: float = 1e-6
    key_std: float = field(default=L2_GELU_KEY_STD, metadata=INIT_ONLY)
    seed: int = field(default=0, metadata=INIT_ONLY)

    def __post_init__(self) -> None:
        for name in ("d_in", "d_out", "n_tokens", "num_tasks", "n_layers", "embed_dim"):
            value = getattr(self, name)
            if value < 1:
                raise T2SError(f"PattentionConfig.{name} must be >= 1, got {value}")
        if self.n_tokens < self.num_tasks:
            raise T2SError(
                f"PattentionConfig: n_tokens={self.n_tokens} < num_tasks={self.num_tasks} leaves "
                f"no token per task (j = n_tokens // num_tasks); use n_tokens >= num_tasks"
            )
        if not 0.0 <= self.mu <= 1.0:
            raise T2SError(f"PattentionConfig.mu must lie in [0, 1], got {self.mu}")
        if self.key_std <= 0.0:
            raise T2SError(f"PattentionConfig.key_std must be > 0, got {self.key_std}")
        check_choices(self)

    @property
    def tokens_per_task(self) -> int:
        """j = n // K: every task uses exactly this many tokens."""
        return self.n_tokens // self.num_tasks

    @property
    def max_shared(self) -> int:
        """⌊mu·j⌋; the 1e-9 keeps 0.29·100 at 29 instead of float's 28.999…"""
        return math.floor(self.mu * self.tokens_per_task + 1e-9)


@dataclass(frozen=True)
class TaskTokens:
    """Token accounting of one task in one layer (``Pattention.report``)."""

    task: int
    shared: int
    specific: int
    trainable_fraction: float  # specific / j: share of the task's active tokens it trains
    pool_fraction: float  # specific / n: share of the whole pool it trains


class Pattention(nn.Module):
    """Θ(X Kᵀ) V over the tokens a task selected from this layer's pool (module docstring)."""

    fresh_keys: Tensor
    fresh_values: Tensor
    projection: Tensor
    task_embeddings: Tensor
    selection: Tensor
    owner: Tensor
    order: Tensor

    def __init__(self, config: PattentionConfig) -> None:
        super().__init__()
        self.config = config
        c = config
        for name, value in seeded_init(c).items():
            self.register_buffer(name, value, persistent=False)
        self.register_buffer("selection", torch.zeros(c.num_tasks, c.n_tokens, dtype=torch.bool))
        self.register_buffer("owner", torch.full((c.n_tokens,), -1, dtype=torch.long))
        self.register_buffer("order", torch.full((c.num_tasks,), -1, dtype=torch.long))
        self.key_blocks = nn.ParameterList(self._empty_blocks(c.d_in))
        self.value_blocks = nn.ParameterList(self._empty_blocks(c.d_out))
        self._groups: dict[tuple[int, torch.device], list[tuple[int, Tensor]]] = {}
        self._frozen: dict[int, tuple[Tensor, Tensor]] = {}  # tasks being acted on (``frozen``)

    def extra_repr(self) -> str:
        c = self.config
        return (
            f"d_in={c.d_in}, d_out={c.d_out}, n_tokens={c.n_tokens}, num_tasks={c.num_tasks}, mu={c.mu}, "
            f"normalisation={c.normalisation}, guidance={c.guidance}, tasks={self.tasks()}"
        )

    def _empty_blocks(self, dim: int) -> list[nn.Parameter]:
        return [nn.Parameter(torch.empty(0, dim), requires_grad=False) for _ in range(self.config.num_tasks)]

    # ----------------------------------------------------------------- forward

    def forward(self, x: Tensor, task: int) -> Tensor:
        """Pattention of ``x (..., d_in)`` with task ``task``'s stored selection."""
        keys, values = self._frozen.get(task) or self.task_tokens(task)
        return self.theta(x @ keys.T) @ values

    def theta(self, scores: Tensor) -> Tensor:
        """Θ over the last axis of ``scores (..., j)`` (``PattentionConfig.normalisation``)."""
        j = scores.shape[-1]
        if self.config.normalisation == "softmax":
            return (scores * (1.0 / math.sqrt(self.config.d_in))).softmax(dim=-1) * j
        norm = torch.linalg.vector_norm(scores, dim=-1, keepdim=True).clamp_min(self.config.eps)
        return F.gelu(scores * (math.sqrt(j) / norm))

    def task_tokens(self, task: int) -> tuple[Tensor, Tensor]:
        """The task's j key and value tokens: its own block live, shared ones detached."""
        shared = self._shared_groups(task)
        if not shared:
            return self.key_blocks[task], self.value_blocks[task]
        return self._gather(task, shared)

    @contextlib.contextmanager
    def frozen(self, task: int) -> Iterator[None]:
        """Acting on ``task``: its tokens gathered once, reused by every forward until exit.

        A task's tokens cannot change while it is only evaluated, and gathering them per
        call (an index_select and a cat per owner block, per layer) made T2S act ~2× slower
        than its twin. Callers enter this through ``Policy.acting``, which also turns
        autograd off, so nothing can train the frozen copy.
        """
        with torch.no_grad():
            self._frozen[task] = self.task_tokens(task)
        try:
            yield
        finally:
            self._frozen.pop(task, None)

    def _gather(self, task: int, shared: list[tuple[int, Tensor]]) -> tuple[Tensor, Tensor]:
        keys, values = [self.key_blocks[task]], [self.value_blocks[task]]
        for block, rows in shared:
            keys.append(self.key_blocks[block].index_select(0, rows).detach())
            values.append(self.value_blocks[block].index_select(0, rows).detach())
        return torch.cat(keys), torch.cat(values)

    def _shared_groups(self, task: int) -> list[tuple[int, Tensor]]:
        """(owner block, rows in it) of the task's shared tokens; cached per device."""
        key = (task, self.owner.device)
        if key not in self._groups:
            self._check_added(task)
            tokens = self.selection[task].nonzero().squeeze(1)
            owners = self.owner[tokens]
            blocks = [b for b in owners.unique().tolist() if b != task]
            self._groups[key] = [(b, self._rows_in_block(b, tokens[owners == b])) for b in blocks]
        return self._groups[key]

    def _rows_in_block(self, block: int, tokens: Tensor) -> Tensor:
        """Row of each token in its owner's block (blocks hold tokens in ascending index)."""
        row_of = torch.cumsum(self.owner == block, dim=0) - 1
        return row_of[tokens]

    def _check_added(self, task: int) -> None:
        if not 0 <= task < self.config.num_tasks or self.order[task] < 0:
            added = sorted(self.tasks())
            raise T2SError(
                f"task {task} has no token selection in this Pattention layer (tasks added: {added}); "
                f"call add_task({task}, embedding) before using it"
            )

    # ----------------------------------------------------------- skill scaling

    def add_task(self, task: int, embedding: Tensor | None = None) -> None:
        """Select task ``task``'s j tokens (the paper's Algorithm 1, selection steps) and make its fresh ones trainable.

        ``embedding`` is the task's 384-d instruction embedding; guidance ``task_id`` and
        ``naive`` ignore it. Freezes every other block, so only this task's specific tokens
        can change from now on.
        """
        c = self.config
        if not 0 <= task < c.num_tasks:
            raise T2SError(
                f"task {task} is out of range: this layer plans num_tasks={c.num_tasks} (ids 0..{c.num_tasks - 1})"
            )
        if self.order[task] >= 0:
            raise T2SError(f"task {task} already has a token selection; re-selecting would change what it does")
        shared, specific = self._select(task, embedding)
        with torch.no_grad():
            self.selection[task, shared] = True
            self.selection[task, specific] = True
            self.owner[specific] = task
            self.order[task] = int(self.order.max()) + 1
        specific = specific.sort().values
        self.key_blocks[task] = nn.Parameter(self.fresh_keys[specific].clone())
        self.value_blocks[task] = nn.Parameter(self.fresh_values[specific].clone())
        self._activate(task)

    @torch.no_grad()
    def _select(self, task: int, embedding: Tensor | None) -> tuple[Tensor, Tensor]:
        """Indices of the task's shared and specific tokens."""
        c, j, used = self.config, self.config.tokens_per_task, self.global_mask
        if c.guidance == "naive":
            none = torch.empty(0, dtype=torch.long, device=used.device)
            return none, torch.arange(task * j, (task + 1) * j, device=used.device)
        similarity = F.cosine_similarity(self.pool_tokens()[0], self._query(task, embedding)[None], dim=1)
        top = similarity.topk(j).indices  # most similar first
        shared = top[used[top]][: c.max_shared]  # drop the least similar shared ones beyond the cap
        # Specific: the most similar unused tokens; these are top's unused ones plus the fill-up.
        specific = similarity.masked_fill(used, -math.inf).topk(j - shared.numel()).indices
        return shared, specific

    def _query(self, task: int, embedding: Tensor | None) -> Tensor:
        """The task's embedding brought to d_in by the fixed projection."""
        c = self.config
        if c.guidance == "task_id":
            embedding = self.task_embeddings[task]
        if embedding is None or embedding.shape != (c.embed_dim,):
            got = None if embedding is None else tuple(embedding.shape)
            raise T2SError(
                f"add_task({task}): language guidance needs the instruction embedding of shape "
                f"({c.embed_dim},), got {got}"
            )
        return embedding.to(self.projection) @ self.projection

    def _activate(self, task: int) -> None:
        """Only ``task``'s block may change: the others lose requires_grad and any stale .grad."""
        for block, (k, v) in enumerate(zip(self.key_blocks, self.value_blocks)):
            for p in (k, v):
                p.requires_grad_(block == task)
                if block != task:
                    p.grad = None
        self._groups.clear()

    # --------------------------------------------------------------- inspection

    @property
    def global_mask(self) -> Tensor:
        """M_G: tokens used by any task added so far."""
        return self.selection.any(dim=0)

    def tasks(self) -> list[int]:
        """Added task ids, in the order they were added."""
        added = [t for t in range(self.config.num_tasks) if self.order[t] >= 0]
        return sorted(added, key=lambda t: int(self.order[t]))

    def current_task(self) -> int | None:
        """The task added last: the only one whose tokens train."""
        added = self.tasks()
        return added[-1] if added else None

    @torch.no_grad()
    def pool_tokens(self) -> tuple[Tensor, Tensor]:
        """Current value of all n key and value tokens (trained ones from their blocks)."""
        keys, values = self.fresh_keys.clone(), self.fresh_values.clone()
        for task in self.tasks():
            keys[self.owner == task] = self.key_blocks[task]
            values[self.owner == task] = self.value_blocks[task]
        return keys, values

    @torch.no_grad()
    def balance(self, x: Tensor, task: int) -> dict[str, float]:
        """How the task's fresh (specific) tokens stand beside its shared ones on inputs ``x``.

        Fresh keys start at the init scale while shared ones have grown in training, so a
        normalised Θ may mute the fresh tokens: mean key norms per side, and each side's
        share of Θ's total weight (absolute, for GeLU's signed weights).
        """
        keys, _ = self.task_tokens(task)
        fresh = self.key_blocks[task].shape[0]  # task_tokens puts the task's own block first
        weights = self.theta(x @ keys.T).abs().flatten(0, -2).sum(0)
        norms = keys.norm(dim=1)
        shared = keys.shape[0] - fresh
        return {"fresh": fresh, "shared": shared, "fresh_key_norm": float(norms[:fresh].mean()) if fresh else 0.0,
                "shared_key_norm": float(norms[fresh:].mean()) if shared else 0.0,
                "fresh_weight_share": float(weights[:fresh].sum() / weights.sum().clamp_min(1e-12))}

    def trainable_parameters(self) -> list[nn.Parameter]:
        """Exactly what training the current task may change: its specific key and value tokens."""
        task = self.current_task()
        return [] if task is None else [self.key_blocks[task], self.value_blocks[task]]

    def report(self) -> list[TaskTokens]:
        """Shared and specific token counts of every added task, in the order added."""
        j, n = self.config.tokens_per_task, self.config.n_tokens
        rows = []
        for task in self.tasks():
            specific = int((self.owner == task).sum())
            shared = int(self.selection[task].sum()) - specific
            rows.append(TaskTokens(task, shared, specific, specific / j, specific / n))
        return rows

    # -------------------------------------------------------------- checkpoints

    def get_extra_state(self) -> dict[str, Any]:
        return {"config": asdict(self.config)}

    def set_extra_state(self, state: dict[str, Any]) -> None:
        """Nothing to restore: ``_load_from_state_dict`` checks the config before anything loads."""

    def _load_from_state_dict(self, state_dict: dict[str, Any], prefix: str, *args: Any) -> None:
        """Check the checkpoint's config, rebuild its untrained values, and size the blocks to
        its selections before they load."""
        extra = self._checkpoint_config(state_dict.get(prefix + "_extra_state"), prefix)
        self._restore_init(extra, {name: state_dict.pop(prefix + name)
                                             for name in _STORED_BEFORE if prefix + name in state_dict})
        owner, order = state_dict[prefix + "owner"], state_dict[prefix + "order"]
        current = int(order.argmax()) if bool((order >= 0).any()) else None
        for task in range(self.config.num_tasks):
            count = int((owner == task).sum())
            for blocks, dim in ((self.key_blocks, self.config.d_in), (self.value_blocks, self.config.d_out)):
                blocks[task] = nn.Parameter(blocks[task].new_empty(count, dim), requires_grad=task == current)
        self._groups.clear()
        super()._load_from_state_dict(state_dict, prefix, *args)

    def _restore_init(self, stored: dict[str, Any], values: dict[str, Tensor]) -> None:
        """The saved layer's untrained values: those an older checkpoint holds (``values``),
        else drawn again from its config, whose init-only fields (seed, key scale) may differ
        from this layer's; this layer takes them on, so a further save stores the same."""
        init_only = {f.name: stored[f.name] for f in fields(PattentionConfig)
                     if f.metadata.get("init_only") and f.name in stored}
        self.config = replace(self.config, **init_only)
        for name, value in {**seeded_init(self.config), **values}.items():
            getattr(self, name).copy_(value)

    def _checkpoint_config(self, extra: dict[str, Any] | None, prefix: str) -> dict[str, Any]:
        """The layer config a checkpoint stored, once it is known to fit this layer."""
        where = f"Pattention layer {prefix.rstrip('.')!r}" if prefix else "this Pattention layer"
        if not isinstance(extra, dict) or "config" not in extra:
            raise T2SError(
                f"checkpoint has no config for {where}: it was not saved from a t2s Pattention layer"
            )
        diff = stored_differences(extra["config"], self.config, "layer")
        if diff:
            raise T2SError(
                f"checkpoint does not fit {where} (" + "; ".join(diff) + "); "
                "build the model with the checkpoint's configuration"
            )
        return extra["config"]


# A checkpoint of a layer before its initial values were seeded (they were then drawn from
# torch's global random state and stored in the state dict; 57 of a 60 MB laptop checkpoint).
_STORED_BEFORE = ("fresh_keys", "fresh_values", "projection", "task_embeddings")


def seeded_init(c: PattentionConfig) -> dict[str, Tensor]:
    """The layer's untrained values, a function of its config alone (``c.seed`` above all).

    They are the bulk of a pool (every unused token, the projection), so a checkpoint
    stores only selections and trained blocks, and rebuilds these from the stored config.
    The pool is drawn before the task-id embeddings, so guidance never changes it.
    """
    value_std = 2.0 / (c.n_layers * math.sqrt(c.model_dim or c.d_in))
    if c.normalisation == "softmax":
        value_std /= math.sqrt(c.tokens_per_task)
    key_std = SOFTMAX_KEY_STD if c.normalisation == "softmax" else c.key_std
    generator = torch.Generator().manual_seed(c.seed)
    init = {"projection": torch.randn(c.embed_dim, c.d_in, generator=generator),
            "fresh_keys": torch.randn(c.n_tokens, c.d_in, generator=generator) * key_std,
            "fresh_values": torch.randn(c.n_tokens, c.d_out, generator=generator) * value_std}
    if c.guidance == "task_id":
        init["task_embeddings"] = torch.randn(c.num_tasks, c.embed_dim, generator=generator)
    return init


# ------------------------------------------------------------- whole models


def pattention_layers(model: nn.Module) -> dict[str, Pattention]:
    """Every Pattention layer of a model, by module name."""
    return {name: m for name, m in model.named_modules() if isinstance(m, Pattention)}


def add_task(model: nn.Module, task: int, embedding: Tensor | None = None) -> None:
    """``add_task`` on every Pattention layer of the model, with the same embedding."""
    for layer in pattention_layers(model).values():
        layer.add_task(task, embedding)


def trainable_parameters(model: nn.Module) -> list[nn.Parameter]:
    """The current task's specific tokens over all Pattention layers of the model."""
    return [p for layer in pattention_layers(model).values() for p in layer.trainable_parameters()]


def token_report(model: nn.Module) -> dict[str, list[TaskTokens]]:
    """``report()`` of every Pattention layer, by module name."""
    return {name: layer.report() for name, layer in pattention_layers(model).items()}
