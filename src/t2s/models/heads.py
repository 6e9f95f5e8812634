"""Policy heads: how the raw output of the head map becomes actions and a loss.

A head holds no parameters (the map in front of it does, a Pattention in the T2S policy), so
it can never break the no-forgetting invariant. Both predict a chunk of ``chunk`` actions per
time step; ``chunk = 1`` is the paper's one action per step.

- ``GMMHead``: LIBERO's — ``modes`` diagonal Gaussians, tanh means, softplus std + 1e-4,
  categorical logits, loss −log p(a). With chunks a mode is a whole chunk (one Gaussian over
  chunk × action_dim), so a sampled chunk is one coherent motion rather than a mix of modes.
- ``MSEHead``: the T2S paper's mean squared error on the actions.

``mask`` (``(..., chunk)``, 1 = a real target) leaves out targets past the end of a demo.
"""

from __future__ import annotations

from collections.abc import Sequence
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

    def loss(self, out: dict[str, Tensor], actions: Tensor, mask: Tensor) -> Tensor:
        """Mean over steps with a target of −log p(chunk), the chunk's masked-out actions left out."""
        log_p = Normal(out["means"], out["stds"]).log_prob(actions.unsqueeze(-3)).sum(-1)  # (..., modes, chunk)
        log_p = (log_p * mask.unsqueeze(-2)).sum(-1)
        nll = -torch.logsumexp(out["logits"].log_softmax(-1) + log_p, dim=-1)
        steps = mask.amax(-1)
        return (nll * steps).sum() / steps.sum().clamp_min(1)

    def samples(self, greedy: bool) -> bool:
        """Whether ``predict`` draws random numbers (then a rollout depends on its sampling seed)."""
        return not greedy

    def predict(self, out: dict[str, Tensor], greedy: bool = False,
                generators: Sequence[torch.Generator | None] | None = None) -> Tensor:
        """A chunk ``(..., chunk, action_dim)``: sampled as LIBERO evaluates, or the likeliest mode's mean.

        ``generators``: one random stream per row of the leading axis (None: torch's global one).
        """
        means, stds, logits = out["means"], out["stds"], out["logits"]
        if greedy:
            mode = logits.argmax(-1)
        else:
            rows = generators if generators is not None else [None] * len(logits)
            mode = torch.stack([torch.multinomial(row.softmax(-1).reshape(-1, self.modes), 1, generator=g)
                                .reshape(row.shape[:-1]) for row, g in zip(logits, rows)])
            means = means + stds * torch.stack([torch.randn(row.shape, generator=g, dtype=row.dtype)
                                                for row, g in zip(stds, rows)])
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

    def loss(self, out: dict[str, Tensor], actions: Tensor, mask: Tensor) -> Tensor:
        """Mean squared error over the real targets."""
        squared = (out["actions"] - actions).pow(2).mean(-1)
        return (squared * mask).sum() / mask.sum().clamp_min(1)

    def samples(self, greedy: bool) -> bool:
        return False

    def predict(self, out: dict[str, Tensor], greedy: bool = False,
                generators: Sequence[torch.Generator | None] | None = None) -> Tensor:
        return out["actions"]


Head = GMMHead | MSEHead
