"""The behaviour-cloning policy: T2S (every parameter a pool token) and its ``nn.Linear`` twin.

LIBERO-style (LIBERO's ResNet-T, the T2S paper's TPST), on pre-computed frozen features.
Per time step the tokens

    [language, proprioception (joints 7 + gripper 2), agentview, eye-in-hand]

(each camera one pooled token, or ``map_tokens`` feature-map tokens with a fixed spatial
code), each brought to ``d_model`` by its own input map, plus a sinusoidal temporal code.
A temporal transformer with a block-causal mask runs over up to ``history`` steps; the output
at each step's language token feeds the head map and the head (GMM or MSE, ``heads.py``),
which predicts a chunk of ``chunk`` actions per step. The loss covers every step.

One architecture, two layer factories (``transformer.py``): ``T2SPolicy`` makes every map a
Pattention whose pool plans ``num_tasks`` tasks of ``*_tokens`` tokens each (so n = j·K and
the per-task network does not shrink as K grows); ``LinearPolicy`` makes them ``nn.Linear``
(or Linear–GELU–Linear for the FFN and head) for the baselines.

Batches are dicts of tensors, B episodes × T ≤ history steps, time-aligned windows that
start at their first real step (step i of a window sits at temporal position i, as the
newest step of a rolling rollout history does):

    language (B, 384)   proprio (B, T, 9)   agentview, eye_in_hand (B, T, F) or (B, T, 16, F)
    actions (B, T, C, 7)  (for the loss)    mask (B, T) or (B, T, C), optional, 1 = real target

A window that runs past the end of its demo is padded at the end and masked there; since a
step never sees later steps, padding cannot change the real ones, so no attention mask is
needed for it.
"""

from __future__ import annotations

import contextlib
import hashlib
import itertools
import math
from collections import deque
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, Literal, Self, cast

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

import t2s.models.pattention as pools
from t2s import T2SError
from t2s.data.features import ProprioKind, VisualForm, proprio_width
from t2s.dataclass_checks import INIT_ONLY, absent, check_choices, fill_absent, stored_differences
from t2s.files import atomic_path
from t2s.models.heads import GMMHead, Head, MSEHead
from t2s.models.pattention import Guidance, Normalisation, Pattention, PattentionConfig, TaskTokens
from t2s.models.transformer import LayerFactory, TemporalTransformer, linear_factory, sinusoid
from t2s.seeding import stream_seed

HeadKind = Literal["gmm", "mse"]
CHECKPOINT_FORMAT = "t2s-policy/1"


GMM_ONLY = ("modes", "min_std")  # the GMM head's own settings: no other head reads them
POOL_ONLY = ("mu", "normalisation", "guidance", "key_std")  # T2S's pools' settings: the twin reads none


@dataclass(frozen=True)
class PolicyConfig:
    """Sizes and choices of the policy; the defaults are LIBERO's ResNet-T sizes.

    ``*_tokens`` are the tokens one task uses in each map of that kind (j); a T2S pool holds
    j·num_tasks. At the defaults one task's active parameters are about those of the
    ``nn.Linear`` twin (Linear 64→384 ≈ 64 tokens, MLP 256 = 256 tokens).
    ``chunk``: actions predicted per step (1: the paper's setting; chunks with temporal
    ensembling did much better for frozen features in an early feasibility test).
    ``ensemble_decay``: ACT's m, weights exp(−m·i) with i = 0 the oldest prediction; 0 is
    the plain average, m < 0 weights the newest most (very negative: the newest alone, no
    ensembling). It only changes how the policy acts, never what it learns.
    ``mu``, ``normalisation``, ``guidance``, ``key_std``: the Pattention pools'
    (``PattentionConfig``). ``key_std`` 0.1, not Tokenformer's 0.02: with 0.02 T2S fitted its
    demos slower than the twin and succeeded less alone (benchmarks/results/policy_fit_key_std.md,
    docs/method.md §1).
    ``normalisation`` defaults to Tokenformer's L2-norm + GeLU, not the paper's softmax
    (``PattentionConfig``): both learn, but in closed loop the softmax policy succeeded in
    50 % of the episodes on three tasks against 83 % (benchmarks/results/theta.md).
    ``min_std``: the GMM head's floor on each std. LIBERO's 1e-4 (the ``libero`` profile) let the
    likelihood spike in training here, and its sampled actions succeeded in 70 % of the
    episodes on libero_goal 8 where 0.05 gave 95 % (MSE: 90 %; benchmarks/results/gmm_head.md).
    ``seed`` fixes the initial values: the twin's from torch's generator seeded with it, each
    T2S layer's from its own stream of it (``pattention_factory``).
    ``proprio``: the low-dimensional inputs (``PROPRIO_SOURCES``): LIBERO's joints and gripper,
    or those and the end effector's position, which the joints give only through the arm's
    kinematics — a lever for the multi-stage tasks, whose failures hover between two handles.
    """

    language_dim: int = 384
    proprio: ProprioKind = field(default="joints", metadata=absent("joints"))
    visual_dim: int = 1280
    visual: VisualForm = "pooled"
    map_tokens: int = 16
    action_dim: int = 7
    history: int = 10
    d_model: int = 64
    n_layers: int = 4
    n_heads: int = 6
    head_dim: int = 64
    dropout: float = 0.1
    input_tokens: int = 64
    attn_tokens: int = 64
    ffn_tokens: int = 256
    head_tokens: int = 256
    head: HeadKind = "gmm"
    modes: int = 5
    min_std: float = field(default=0.05, metadata=absent(1e-4))  # older versions: LIBERO's
    chunk: int = 1
    ensemble_decay: float = 0.0
    mu: float = 0.9
    normalisation: Normalisation = "l2_gelu"
    guidance: Guidance = "language"
    key_std: float = field(default=pools.L2_GELU_KEY_STD, metadata={**INIT_ONLY, **absent(0.02)})  # older: 0.02
    seed: int = field(default=0, metadata=INIT_ONLY)

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if f.type == "int" and value < 1 and f.name != "seed":
                raise T2SError(f"PolicyConfig.{f.name} must be >= 1, got {value}")
        check_choices(self)
        if (not 0.0 <= self.dropout < 1.0 or not math.isfinite(self.ensemble_decay) or self.min_std <= 0.0
                or self.key_std <= 0.0):
            raise T2SError(
                f"PolicyConfig: dropout must lie in [0, 1), ensemble_decay be finite, min_std and key_std > 0, "
                f"got {self.dropout}, {self.ensemble_decay}, {self.min_std} and {self.key_std}"
            )

    @property
    def proprio_dim(self) -> int:
        """Width of one step's proprioception (``proprio``'s sources: ``PROPRIO_SOURCES``)."""
        return proprio_width(self.proprio)

    @classmethod
    def stored(cls, data: Mapping[str, Any]) -> PolicyConfig:
        """A config as a run or checkpoint stored it: fields it predates filled in (``absent``),
        and ``proprio_dim``, a field before ``proprio`` set it, checked and dropped."""
        data = fill_absent(cls, data)
        width = data.pop("proprio_dim", None)
        config = cls(**data)
        if width is not None and width != config.proprio_dim:
            raise T2SError(f"the stored policy config has proprio_dim={width}, which proprio={config.proprio!r} "
                           f"does not give ({config.proprio_dim})")
        return config

    @classmethod
    def profile(cls, name: str, **overrides: Any) -> PolicyConfig:
        """A named profile (``PROFILES``), with fields overridden."""
        if name not in PROFILES:
            raise T2SError(f"unknown policy profile {name!r}; choose one of: {', '.join(PROFILES)}")
        return cls(**{**PROFILES[name], **overrides})

    def in_effect(self, unread: Sequence[str] = ()) -> dict[str, Any]:
        """The settings a policy's behaviour depends on, so configs that differ only elsewhere
        give the same run: without the GMM head, its own (``GMM_ONLY``) are left out; so is
        ``key_std`` under softmax (unit keys by its form) and what the policy class does not
        read (``unread``: ``Policy.unread``, the twin's ``POOL_ONLY``)."""
        skip = set(unread)
        if self.head != "gmm":
            skip.update(GMM_ONLY)
        if self.normalisation != "l2_gelu":
            skip.add("key_std")
        return {k: v for k, v in asdict(self).items() if k not in skip}

    def view_shape(self) -> tuple[int, ...]:
        """Per step and camera: ``(visual_dim,)`` pooled or ``(map_tokens, visual_dim)``."""
        return (self.visual_dim,) if self.visual == "pooled" else (self.map_tokens, self.visual_dim)


PROFILES: dict[str, dict[str, Any]] = {
    "libero": {"min_std": 1e-4},  # LIBERO's sizes and GMM head (its std floor too), one action per step
    "paper": {"head": "mse"},  # the T2S paper: LIBERO's policy trained with mean squared error
    # CPU-sized; 8-step chunks with ensembling and MSE as the best frozen-feature recipe of
    # an early feasibility test (the GMM, at LIBERO's std floor, collapsed onto the expert's
    # constant rotation dimensions then; benchmarks/results/gmm_head.md); wider
    # maps and one step of history, trained long (TrainConfig laptop), beat a history of 10
    # at equal CPU time (benchmarks/results/single_task.md).
    "laptop": dict(d_model=128, n_layers=2, n_heads=4, head_dim=32, input_tokens=256, attn_tokens=64,
                   ffn_tokens=256, head_tokens=512, history=1, chunk=8, head="mse"),
    "test": dict(d_model=16, n_layers=2, n_heads=2, head_dim=8, dropout=0.0, input_tokens=4, attn_tokens=4,
                 ffn_tokens=8, head_tokens=8, history=4, modes=3),
}


def make_head(config: PolicyConfig) -> Head:
    if config.head == "gmm":
        return GMMHead(config.modes, config.chunk, config.action_dim, config.min_std)
    return MSEHead(config.chunk, config.action_dim)


def pattention_factory(config: PolicyConfig, num_tasks: int) -> LayerFactory:
    """Pattention maps with pools of j·num_tasks tokens, each layer's untrained values drawn
    from its own seed (stream ``policy.pool``, position: the layer's place in construction)."""
    seeds = (stream_seed(config.seed, "policy.pool", layer) for layer in itertools.count())

    def make(d_in: int, d_out: int, tokens: int, mlp: bool) -> nn.Module:  # a Pattention is an MLP anyway
        return Pattention(PattentionConfig(
            d_in=d_in, d_out=d_out, n_tokens=tokens * num_tasks, num_tasks=num_tasks, mu=config.mu,
            normalisation=config.normalisation, guidance=config.guidance, n_layers=config.n_layers,
            model_dim=config.d_model, embed_dim=config.language_dim, key_std=config.key_std, seed=next(seeds),
        ))

    return make


def proprio_statistics(proprio: np.ndarray | Tensor) -> tuple[Tensor, Tensor]:
    """Mean and std (floored: a gripper finger barely moves in some tasks) of ``(steps, 9)`` data."""
    proprio = torch.as_tensor(np.asarray(proprio), dtype=torch.float32)
    return proprio.mean(0), proprio.std(0).clamp_min(1e-3)


class Policy(nn.Module):
    """The architecture (module docstring), with its maps from ``make``; see the subclasses."""

    #: PolicyConfig fields this class never reads (``PolicyConfig.in_effect``).
    unread: tuple[str, ...] = ()
    proprio_mean: Tensor
    proprio_std: Tensor

    def __init__(self, config: PolicyConfig, make: LayerFactory, num_tasks: int | None) -> None:
        super().__init__()
        c = self.config = config
        self.num_tasks = num_tasks
        self.head = make_head(config)
        # Proprioception varies little within a task (gripper fingers ~0.02): standardise it
        # with statistics of the first task's demos, fixed for the rest of the run.
        self.register_buffer("proprio_mean", torch.zeros(c.proprio_dim))
        self.register_buffer("proprio_std", torch.ones(c.proprio_dim))
        with torch.random.fork_rng(devices=[]):  # the same config gives the same initial values
            torch.manual_seed(c.seed)
            self.language = make(c.language_dim, c.d_model, c.input_tokens, False)
            # Observation maps see one constant channel more (see ``_with_constant``).
            self.proprio = make(c.proprio_dim + 1, c.d_model, c.input_tokens, False)
            self.agentview = make(c.visual_dim + 1, c.d_model, c.input_tokens, False)
            self.eye_in_hand = make(c.visual_dim + 1, c.d_model, c.input_tokens, False)
            self.transformer = TemporalTransformer(
                c.n_layers, c.d_model, c.n_heads, c.head_dim, c.attn_tokens, c.ffn_tokens, c.dropout, make
            )
            self.head_map = make(c.d_model, self.head.out_dim, c.head_tokens, True)

    # ------------------------------------------------------------------ forward

    def forward(self, batch: Mapping[str, Tensor], task: int, latents: bool = False) -> dict[str, Any]:
        """Head outputs per step (``heads.py``) and ``features`` (B, T, d_model): the head's input;
        with ``latents``, also ``latents``: each modality's input tokens (``encode``)."""
        steps = self._check_batch(batch, targets=False)[1]
        modalities = self.encode(batch, task)
        x = torch.cat(list(modalities.values()), dim=2)  # (B, T, tokens per step, d_model)
        x = x + sinusoid(steps, self.config.d_model, device=x.device).to(x)[:, None]
        per_step = x.shape[2]
        x = self.transformer(x.flatten(1, 2), task, steps).unflatten(1, (steps, per_step))
        features = x[:, :, 0]  # the language token of each step
        out = {"features": features, **self.head.outputs(self.head_map(features, task))}
        return {**out, "latents": modalities} if latents else out

    def encode(self, batch: Mapping[str, Tensor], task: int) -> dict[str, Tensor]:
        """Each modality's tokens ``(B, T, n, d_model)`` as its input map makes them, in token
        order: ``language``, ``proprio``, ``agentview``, ``eye_in_hand`` (M2Distill distils these)."""
        ref = self._reference()
        b, t = batch["proprio"].shape[:2]
        language = self.language(batch["language"].to(ref), task)[:, None, None].expand(b, t, 1, -1)
        proprio = (batch["proprio"].to(ref) - self.proprio_mean) / self.proprio_std
        tokens = {"language": language, "proprio": self.proprio(_with_constant(proprio), task).unsqueeze(2)}
        for key in ("agentview", "eye_in_hand"):
            tokens[key] = self._view(getattr(self, key), _with_constant(batch[key].to(ref)), task)
        return tokens

    def _view(self, layer: nn.Module, features: Tensor, task: int) -> Tensor:
        """One camera's tokens ``(B, T, 1 or map_tokens, d_model)``."""
        if self.config.visual == "pooled":
            return layer(features.unsqueeze(2), task)
        # Map cells need a position; channels reversed so that (step a, cell b) and
        # (step b, cell a) do not get the same sum of codes.
        cells = sinusoid(self.config.map_tokens, self.config.d_model, device=features.device).flip(-1)
        x = layer(features, task)
        return x + cells.to(x)

    def trainable_parameters(self) -> list[nn.Parameter]:
        """What training the current task may change (each kind says)."""
        raise NotImplementedError

    def fit_proprio_normalisation(self, proprio: np.ndarray | Tensor) -> None:
        """Set the proprioception statistics from ``(steps, 9)`` training data (once per run:
        changing them later would change what every earlier task's policy computes)."""
        mean, std = proprio_statistics(proprio)
        with torch.no_grad():
            self.proprio_mean.copy_(mean)
            self.proprio_std.copy_(std)

    def loss(self, batch: Mapping[str, Tensor], task: int, out: Mapping[str, Tensor] | None = None) -> Tensor:
        """Scalar behaviour-cloning loss over every step (and chunk target) the mask keeps;
        ``out``: this batch's forward, if the caller has run it already."""
        b, t = self._check_batch(batch, targets=True)
        ref = self._reference()
        mask = batch.get("mask", torch.ones(b, t, dtype=torch.bool)).to(ref)
        mask = mask.unsqueeze(-1).expand(b, t, self.config.chunk) if mask.dim() == 2 else mask
        return self.head.loss(self(batch, task) if out is None else out, batch["actions"].to(ref), mask)

    def samples(self, greedy: bool) -> bool:
        """Whether acting draws random numbers (a GMM head that samples), so that an
        evaluation's episodes depend on its sampling seed."""
        return self.head.samples(greedy)

    @torch.no_grad()
    def act(self, history: History, task: int, greedy: bool = False) -> Tensor:
        """One action ``(7,)`` in [-1, 1] for the newest step of a rollout (in eval mode).

        The newest step's chunk is sampled (GMM, as LIBERO evaluates; ``greedy``: the
        likeliest mode's mean) and ensembled with the earlier chunks' predictions for it.
        """
        return self.act_batch([history], task, greedy)[0]

    @torch.no_grad()
    def act_batch(self, histories: Sequence[History], task: int, greedy: bool = False) -> Tensor:
        """``act`` for several rollouts in one forward: actions ``(len(histories), 7)``.

        Shorter windows are padded at the end: a step never sees later steps, so the
        padding cannot change any real step's output.
        """
        if not histories or any(not h.steps for h in histories):
            raise T2SError("act(): a history holds no observation; push() the current one first")
        lengths = [len(h.steps) for h in histories]
        windows = [h.batch() for h in histories]
        longest = max(lengths)
        batch = {k: torch.cat([_pad_steps(w[k], longest) if k != "language" else w[k] for w in windows])
                 for k in windows[0]}
        with eval_mode(self):
            out = self(batch, task)
        newest = torch.tensor(lengths) - 1
        rows = torch.arange(len(histories))
        newest_out = {k: v[rows, newest] for k, v in out.items()}
        chunks = self.head.predict(newest_out, greedy, [h.generator for h in histories]).float().cpu()
        return torch.stack([h.ensemble(c, self.config.ensemble_decay) for h, c in zip(histories, chunks)])

    @contextlib.contextmanager
    def acting(self, task: int) -> Iterator[None]:
        """Evaluating ``task``: eval mode and no autograd for the whole block, and each
        Pattention layer's task tokens gathered once (``Pattention.frozen``) instead of per call.

        Wrap an evaluation in it (``PolicyActor`` does); acting outside it gives the same
        actions, only slower.
        """
        with eval_mode(self), torch.inference_mode(), contextlib.ExitStack() as layers:
            for layer in pools.pattention_layers(self).values():
                layers.enter_context(layer.frozen(task))
            yield

    def new_history(self, language: Tensor | np.ndarray, sampling_seed: int | None = None) -> History:
        """An empty rollout history for the instruction embedding ``language`` (384,).

        ``sampling_seed``: the rollout draws its sampled actions from its own stream, so
        they do not depend on the other rollouts acted on beside it (None: torch's global one).
        """
        generator = None if sampling_seed is None else torch.Generator().manual_seed(sampling_seed)
        return History(torch.as_tensor(language, dtype=torch.float32), self.config.history, self.config.chunk,
                       generator)

    # ------------------------------------------------------------------ batches

    def batch_shapes(self, batch_size: int, seq_len: int) -> dict[str, tuple[int, ...]]:
        """The shape of every batch entry (``mask`` optional, not listed)."""
        c, b, t = self.config, batch_size, seq_len
        view = (b, t, *c.view_shape())
        return {"language": (b, c.language_dim), "proprio": (b, t, c.proprio_dim), "agentview": view,
                "eye_in_hand": view, "actions": (b, t, c.chunk, c.action_dim)}

    def fingerprint(self, task: int) -> str:
        """A hash of everything the policy's outputs for ``task`` depend on.

        Equal fingerprints mean equal outputs on every input, so a runner may copy an earlier
        evaluation rather than repeat it (``EvalConfig.reuse_identical``). A Pattention layer
        contributes only the tokens the task gathers: later tasks' fresh tokens leave an
        earlier task's fingerprint as it was, which is T2S's invariant in one string.
        """
        digest = hashlib.sha256(repr(self.get_extra_state()).encode())
        layers = pools.pattention_layers(self)
        for name, tensor in self.state_dict().items():
            if isinstance(tensor, Tensor) and not any(name.startswith(f"{layer}.") for layer in layers):
                _hash_tensor(digest, name, tensor)
        for name, layer in layers.items():
            keys, values = layer.task_tokens(task)
            _hash_tensor(digest, f"{name}.keys", keys)
            _hash_tensor(digest, f"{name}.values", values)
        return digest.hexdigest()

    def dummy_batch(self, batch_size: int, seq_len: int, seed: int = 0) -> dict[str, Tensor]:
        """A valid random batch (features, actions in (-1, 1)), for tests and shape checks."""
        g = torch.Generator().manual_seed(seed)
        batch = {k: torch.randn(shape, generator=g) for k, shape in self.batch_shapes(batch_size, seq_len).items()}
        batch["language"] = F.normalize(batch["language"], dim=-1)  # MiniLM embeddings are unit-norm
        batch["actions"] = torch.rand(batch["actions"].shape, generator=g) * 1.9 - 0.95
        return batch

    def _check_batch(self, batch: Mapping[str, Tensor], targets: bool) -> tuple[int, int]:
        if "proprio" not in batch or batch["proprio"].dim() != 3:
            raise T2SError("the batch needs 'proprio' of shape (batch, steps, 9); see T2SPolicy.batch_shapes")
        b, t = batch["proprio"].shape[:2]
        if not 1 <= t <= self.config.history:
            raise T2SError(f"the batch has {t} steps; this policy takes 1..history={self.config.history}")
        expected = self.batch_shapes(b, t)
        if not targets:
            del expected["actions"]
        wrong = [f"{k}: expected {shape}, got {tuple(batch[k].shape) if k in batch else 'nothing'}"
                 for k, shape in expected.items() if k not in batch or tuple(batch[k].shape) != shape]
        if targets and "mask" in batch and tuple(batch["mask"].shape) not in ((b, t), (b, t, self.config.chunk)):
            wrong.append(f"mask: expected {(b, t)} or {(b, t, self.config.chunk)}, got {tuple(batch['mask'].shape)}")
        if wrong:
            raise T2SError("the batch does not fit this policy (" + "; ".join(wrong) + ")")
        return b, t

    def _reference(self) -> Tensor:
        """A parameter, to bring inputs to the policy's device and dtype."""
        return next(self.parameters())

    # -------------------------------------------------------------- checkpoints

    def save(self, path: str | Path) -> Path:
        """Write the policy (config, selections, tokens) atomically: old file or new, never half."""
        path = Path(path)
        with atomic_path(path) as tmp:
            torch.save({"format": CHECKPOINT_FORMAT, "state_dict": self.state_dict()}, tmp)
        return path

    @classmethod
    def load(cls, path: str | Path) -> Self:
        """The policy saved at ``path``, built with the configuration stored in it.

        ``Policy.load`` builds whichever kind the file holds; a subclass refuses another kind.
        """
        state = _read_checkpoint(path)
        extra = state["_extra_state"]
        kind = {kind.__name__: kind for kind in ARCHITECTURES.values()}.get(extra["kind"])
        if kind is None or not issubclass(kind, cls):
            raise T2SError(f"{path} holds a {extra['kind']}, not a {cls.__name__}; load it with {extra['kind']}.load")
        names = {f.name for f in fields(PolicyConfig)}
        stored = fill_absent(PolicyConfig, extra["config"])
        if set(stored) - {"proprio_dim"} != names:
            raise T2SError(f"{path} was saved by another version of t2s (policy config fields differ)")
        policy = kind(PolicyConfig.stored(stored), num_tasks=extra["num_tasks"])
        policy.load_state_dict(state)
        return cast(Self, policy)  # a subclass of cls: checked above

    def restore(self, path: str | Path) -> None:
        """Load a checkpoint into this policy; a T2SError if it was saved with another configuration."""
        self.load_state_dict(_read_checkpoint(path))

    def get_extra_state(self) -> dict[str, Any]:
        return {"kind": type(self).__name__, "config": asdict(self.config), "num_tasks": self.num_tasks}

    def set_extra_state(self, state: dict[str, Any]) -> None:
        """Runs before any layer loads: refuse a checkpoint of another kind or configuration."""
        mine = self.get_extra_state()
        diff = [f"{k}: checkpoint {state.get(k)!r}, policy {mine[k]!r}" for k in ("kind", "num_tasks")
                if state.get(k) != mine[k]]
        diff += stored_differences(state.get("config", {}), self.config, "policy")
        if diff:
            raise T2SError("the checkpoint does not fit this policy (" + "; ".join(diff) + "); "
                           "build the policy from the checkpoint with load(path)")


class T2SPolicy(Policy):
    """The T2S policy: every learnable parameter is a token of some Pattention's pool.

    Learning task k: ``add_task(k, embedding)``, then optimise ``trainable_parameters()``
    (task k's fresh tokens) on ``loss(batch, k)``; nothing any task < k uses can change.
    """

    def __init__(self, config: PolicyConfig, num_tasks: int) -> None:
        if not isinstance(num_tasks, int) or num_tasks < 1:
            raise T2SError(f"T2SPolicy needs num_tasks >= 1 (the tasks its pools plan for), got {num_tasks!r}")
        super().__init__(config, pattention_factory(config, num_tasks), num_tasks)

    def add_task(self, task: int, instruction: Tensor | np.ndarray) -> None:
        """Select task ``task``'s tokens in every layer by its instruction embedding (language guidance).

        Takes the 384-d embedding (``t2s.models.encoders.LanguageEncoder``), the same vector
        that the batches carry as ``language``: the policy stays free of encoders, and
        selection and conditioning cannot disagree. Freezes everything else.
        """
        if isinstance(instruction, str):
            raise T2SError(
                f"add_task({task}, {instruction!r}): pass the instruction's {self.config.language_dim}-d embedding "
                "(t2s.models.encoders.LanguageEncoder), not its text"
            )
        pools.add_task(self, task, torch.as_tensor(instruction, dtype=torch.float32))

    def trainable_parameters(self) -> list[nn.Parameter]:
        """Exactly what training the current task may change: its specific tokens in every layer."""
        return pools.trainable_parameters(self)

    @torch.no_grad()
    def token_balance(self, batch: Mapping[str, Tensor], task: int) -> dict[str, dict[str, float]]:
        """Per layer, the task's fresh tokens beside its shared ones on this batch (``Pattention.balance``)."""
        inputs: dict[str, Tensor] = {}
        hooks = [layer.register_forward_pre_hook(lambda m, args, name=name: inputs.__setitem__(name, args[0]))
                 for name, layer in pools.pattention_layers(self).items()]
        try:
            with eval_mode(self):
                self(batch, task)
        finally:
            for hook in hooks:
                hook.remove()
        return {name: layer.balance(inputs[name], task) for name, layer in pools.pattention_layers(self).items()}

    def token_report(self) -> dict[int, dict[str, TaskTokens]]:
        """Per task (in the order added) and layer name: shared, specific, trainable fractions."""
        report: dict[int, dict[str, TaskTokens]] = {}
        for name, rows in pools.token_report(self).items():
            for row in rows:
                report.setdefault(row.task, {})[name] = row
        return report


class LinearPolicy(Policy):
    """The ``nn.Linear`` twin for the baselines: same architecture and sizes, ordinary layers.

    ``task`` arguments are accepted and ignored, so the runner calls both policies alike;
    ``num_tasks`` likewise (nothing here is planned per task).
    """

    unread = POOL_ONLY

    def __init__(self, config: PolicyConfig, num_tasks: int | None = None) -> None:
        super().__init__(config, linear_factory, None)

    def trainable_parameters(self) -> list[nn.Parameter]:
        """Everything: a plain network has no task-specific part."""
        return list(self.parameters())


#: ``t2s``: the tokenized policy; ``linear``: its ``nn.Linear`` twin (the baselines').
ARCHITECTURES: dict[str, type[T2SPolicy] | type[LinearPolicy]] = {"t2s": T2SPolicy, "linear": LinearPolicy}


def make_policy(architecture: str, config: PolicyConfig, num_tasks: int) -> Policy:
    if architecture not in ARCHITECTURES:
        raise T2SError(f"unknown policy architecture {architecture!r}; choose one of: {', '.join(ARCHITECTURES)}")
    return ARCHITECTURES[architecture](config, num_tasks=num_tasks)


class History:
    """One rollout's rolling window of observation features and pending chunk predictions.

    ``push`` the newest step's features, then ``policy.act(history, task)``. With chunks, the
    chunks predicted at the last ``chunk`` steps each hold a prediction for the current step;
    ``ensemble`` averages them (temporal ensembling as in ACT).
    """

    def __init__(self, language: Tensor, length: int, chunk: int, generator: torch.Generator | None = None) -> None:
        self.language = language
        self.generator = generator  # this rollout's sampling stream (None: torch's global one)
        self.steps: deque[dict[str, Tensor]] = deque(maxlen=length)
        self.step = -1  # index of the newest observation in the episode
        self.chunk = chunk
        self.predictions: dict[int, Tensor] = {}  # step it was made at -> chunk (chunk, 7)

    def push(self, proprio: Tensor | np.ndarray, agentview: Tensor | np.ndarray,
             eye_in_hand: Tensor | np.ndarray) -> None:
        """Append one step's features: proprio (9,), each camera (F,) or (16, F)."""
        raw = {"proprio": proprio, "agentview": agentview, "eye_in_hand": eye_in_hand}
        self.steps.append({k: torch.as_tensor(v, dtype=torch.float32) for k, v in raw.items()})
        self.step += 1

    def batch(self) -> dict[str, Tensor]:
        """The window as a batch of one episode."""
        batch = {k: torch.stack([s[k] for s in self.steps])[None] for k in self.steps[0]}
        return {"language": self.language[None], **batch}

    def ensemble(self, chunk: Tensor, decay: float) -> Tensor:
        """Record the chunk predicted now; the weighted mean of all predictions for the newest step."""
        self.predictions[self.step] = chunk
        self.predictions = {s: p for s, p in self.predictions.items() if self.step - s < self.chunk}
        made = sorted(self.predictions)  # oldest first, as ACT weights them
        actions = torch.stack([self.predictions[s][self.step - s] for s in made])
        exponents = -decay * torch.arange(len(made), dtype=torch.float32)
        weights = torch.exp(exponents - exponents.max())  # for m ≥ 0 the max is 0: exp(−m·i) exactly; never overflows
        return ((weights[:, None] * actions).sum(0) / weights.sum()).clamp(-1.0, 1.0)


def _with_constant(x: Tensor) -> Tensor:
    """``x`` with a channel of ones appended.

    A Pattention with L2-normalised scores is blind to its input's scale (f(αx) = f(x)):
    standardised proprioception near its mean would leave only a noisy direction, and a
    rollout's small deviations from the demos swung the actions (T2S failed every closed-loop
    episode while the Linear twin, which has biases, succeeded). The constant channel anchors
    the scale, as a bias does; the Linear twin gets it too, so both see the same inputs.
    """
    return torch.cat([x, torch.ones_like(x[..., :1])], dim=-1)


def _pad_steps(x: Tensor, steps: int) -> Tensor:
    """Repeat the last step of ``x`` (1, T, ...) up to ``steps`` steps."""
    return torch.cat([x, x[:, -1:].expand(-1, steps - x.shape[1], *x.shape[2:])], dim=1)


def _hash_tensor(digest: Any, name: str, tensor: Tensor) -> None:
    digest.update(f"{name}:{tensor.dtype}:{tuple(tensor.shape)}".encode())
    digest.update(tensor.detach().cpu().contiguous().numpy().tobytes())


def _read_checkpoint(path: str | Path) -> dict[str, Any]:
    path = Path(path)
    if not path.is_file():
        raise T2SError(f"no policy checkpoint at {path}")
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # unpickling, truncation, foreign objects: all mean "not ours"
        raise T2SError(f"cannot read {path} as a policy checkpoint: {error}") from error
    if not isinstance(data, dict) or data.get("format") != CHECKPOINT_FORMAT:
        raise T2SError(f"{path} is not a t2s policy checkpoint (format {CHECKPOINT_FORMAT})")
    return data["state_dict"]


@contextlib.contextmanager
def eval_mode(module: nn.Module) -> Iterator[None]:
    """Eval mode for the block; a no-op when already there (``train()`` walks every module)."""
    was_training = module.training
    if not was_training:
        yield
        return
    module.eval()
    try:
        yield
    finally:
        module.train(was_training)
