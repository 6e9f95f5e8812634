"""Policy heads: how the raw output of the head map becomes actions and a loss.

A head holds no parameters (the map in front of it does, a Pattention in the T2S policy), so
it can never break the no-forgetting invariant. Both predict a chunk of ``chunk`` actions per
time step; ``chunk = 1`` is the paper's one action per step.

- ``GMMHead``: LIBERO's — ``modes`` diagonal Gaussians, tanh means, softplus std + ``min_std``
  (LIBERO's 1e-4; ``PolicyConfig.min_std`` says why the profiles use 0.05), categorical
  logits, loss −log p(a). With chunks a mode is a whole chunk (one Gaussian over
  chunk × action_dim), so a sampled chunk is one coherent motion rather than a mix of modes.
- ``MSEHead``: the T2S paper's mean squared error on the actions.

``mask`` (``(..., chunk)``, 1 = a real target) leaves out targets past the end of a demo.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor
from torch.distributions import Normal


@dataclass(frozen=True)
class GMMHead:
    modes: int
    chunk: int
    action_dim: int
    min_std: float = 1e-4

    @property
    def out_dim(self) -> int:
        return self.modes * (2 * self.chunk * self.action_dim + 1)

    def outputs(self, raw: Tensor) -> dict[str, Tensor]:
        """``means``, ``stds``: ``(..., modes, chunk, action_dim)``; ``logits``: ``(..., modes)``."""
        size = self.modes * self.chunk * self.action_dim
        means, scales, logits = raw.split([size, size, self.modes], dim=-1)
        shape = (self.modes, self.chunk, self.action_dim)
        return {
            "means": torch.tanh(means).unflatten(-1, shape),
            "stds": (F.softplus(scales) + self.min_std).unflatten(-1, shape),
            "logits": logits,
        }

    def log_prob(self, out: Mapping[str, Tensor], actions: Tensor, mask: Tensor | None = None) -> Tensor:
        """log p(chunk) per step ``(...)`` for chunks ``(..., chunk, action_dim)``; ``mask``
        ``(..., chunk)`` leaves targets out of the chunk's density."""
        log_p = Normal(out["means"], out["stds"]).log_prob(actions.unsqueeze(-3)).sum(-1)  # (..., modes, chunk)
        if mask is not None:
            log_p = log_p * mask.unsqueeze(-2)
        return torch.logsumexp(out["logits"].log_softmax(-1) + log_p.sum(-1), dim=-1)

    def loss(self, out: Mapping[str, Tensor], actions: Tensor, mask: Tensor) -> Tensor:
        """Mean over steps with a target of −log p(chunk), the chunk's masked-out actions left out."""
        steps = mask.amax(-1)
        return -(self.log_prob(out, actions, mask) * steps).sum() / steps.sum().clamp_min(1)

    def samples(self, greedy: bool) -> bool:
        """Whether ``predict`` draws random numbers (then a rollout depends on its sampling seed)."""
        return not greedy

    def draw(self, out: Mapping[str, Tensor], generator: torch.Generator | None = None) -> Tensor:
        """One chunk per step ``(..., chunk, action_dim)`` drawn from the mixture."""
        logits = out["logits"]
        mode = torch.multinomial(logits.softmax(-1).reshape(-1, self.modes), 1, generator=generator)
        means = out["means"] + out["stds"] * torch.randn(out["stds"].shape, generator=generator,
                                                         dtype=out["stds"].dtype, device=out["stds"].device)
        return self._pick(means, mode.reshape(logits.shape[:-1]))

    def predict(self, out: Mapping[str, Tensor], greedy: bool = False,
                generators: Sequence[torch.Generator | None] | None = None) -> Tensor:
        """A chunk ``(..., chunk, action_dim)``: sampled as LIBERO evaluates, or the likeliest mode's mean.

        ``generators``: one random stream per row of the leading axis (None: torch's global one).
        """
        if greedy:
            return self._pick(out["means"], out["logits"].argmax(-1))
        rows = generators if generators is not None else [None] * len(out["logits"])
        return torch.stack([self.draw({k: v[i] for k, v in out.items()}, g) for i, g in enumerate(rows)])

    def _pick(self, means: Tensor, mode: Tensor) -> Tensor:
        index = mode[..., None, None, None].expand(*mode.shape, 1, self.chunk, self.action_dim)
        return means.gather(-3, index).squeeze(-3)


@dataclass(frozen=True)
class MSEHead:
    chunk: int
    action_dim: int

    @property
    def out_dim(self) -> int:
        return self.chunk * self.action_dim

    def outputs(self, raw: Tensor) -> dict[str, Tensor]:
        """``actions``: ``(..., chunk, action_dim)``."""
        return {"actions": raw.unflatten(-1, (self.chunk, self.action_dim))}

    def loss(self, out: Mapping[str, Tensor], actions: Tensor, mask: Tensor) -> Tensor:
        """Mean squared error over the real targets."""
        squared = (out["actions"] - actions).pow(2).mean(-1)
        return (squared * mask).sum() / mask.sum().clamp_min(1)

    def samples(self, greedy: bool) -> bool:
        return False

    def predict(self, out: Mapping[str, Tensor], greedy: bool = False,
                generators: Sequence[torch.Generator | None] | None = None) -> Tensor:
        return out["actions"]


Head = GMMHead | MSEHead
