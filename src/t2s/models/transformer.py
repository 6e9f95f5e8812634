"""The temporal transformer of the policy, built from a layer factory (the T2S paper's TPST).

Every learnable map of the architecture is asked from a ``LayerFactory``, so one definition
gives both policies: the T2S one (each map a Pattention with a token pool) and its
``nn.Linear`` twin for the baselines. A map is called as ``layer(x, task)``; the twin's
layers ignore ``task``.

A factory call ``make(d_in, d_out, tokens, mlp)`` asks for a map ``d_in → d_out`` whose
capacity is ``tokens`` active tokens per task. ``mlp`` says whether the map stands for a
non-linear MLP (the FFN, the policy head): a Pattention is one either way (Θ is its
non-linearity, its j tokens the hidden units), while the twin needs Linear–GELU–Linear
with ``tokens`` hidden units there and a plain Linear elsewhere. With these rules the two
have about the same number of parameters per task (tested).

Layer norms are non-parametric and position codes are computed, never learned, so that in
the T2S policy every learnable parameter is a pool token.
"""

from __future__ import annotations

from typing import Protocol

import torch
import torch.nn.functional as F
from torch import Tensor, nn


class LayerFactory(Protocol):
    def __call__(self, d_in: int, d_out: int, tokens: int, mlp: bool) -> nn.Module: ...


class Linear(nn.Linear):
    """``nn.Linear`` with the ``(x, task)`` call of a Pattention; the task is ignored."""

    def forward(self, x: Tensor, task: int | None = None) -> Tensor:
        return super().forward(x)


class MLP(nn.Module):
    """Linear–GELU–Linear: what one Pattention stands for where a non-linear map is needed."""

    def __init__(self, d_in: int, d_out: int, hidden: int) -> None:
        super().__init__()
        self.fc, self.proj = nn.Linear(d_in, hidden), nn.Linear(hidden, d_out)

    def forward(self, x: Tensor, task: int | None = None) -> Tensor:
        return self.proj(F.gelu(self.fc(x)))


def linear_factory(d_in: int, d_out: int, tokens: int, mlp: bool) -> nn.Module:
    """The twin's layers: Linear, or an MLP with ``tokens`` hidden units.

    A Pattention with n tokens is a one-hidden-layer map of width n; where n exceeds the
    output width a Linear would have far fewer parameters than the task's tokens, so the
    twin takes the MLP there too and both policies keep about the same active parameters.
    """
    return MLP(d_in, d_out, tokens) if mlp or tokens > d_out else Linear(d_in, d_out)


def layer_norm(x: Tensor) -> Tensor:
    """Non-parametric layer norm: no scale or shift to learn (and so none to forget)."""
    return F.layer_norm(x, x.shape[-1:])


def sinusoid(n: int, dim: int, base: float = 10.0, device: torch.device | None = None) -> Tensor:
    """Sinusoidal codes of positions 0..n-1, ``(n, dim)``.

    Frequencies 1/base^(2i/dim) as LIBERO's SinusoidalPositionEncoding (inv_freq_factor 10:
    for histories of about 10 steps every channel pair stays distinguishable).
    """
    inv_freq = base ** (-torch.arange(0, dim, 2, device=device, dtype=torch.float32) / dim)
    angles = torch.arange(n, device=device, dtype=torch.float32)[:, None] * inv_freq
    return torch.stack([angles.sin(), angles.cos()], dim=-1).flatten(1)[:, :dim]


def block_causal_mask(steps: int, per_step: int, device: torch.device | None = None) -> Tensor:
    """``(N, N)`` bool, True = may attend: a token sees its own step and all earlier ones."""
    step = torch.arange(steps * per_step, device=device) // per_step
    return step[:, None] >= step[None, :]


class Attention(nn.Module):
    """Multi-head softmax attention between input tokens; q, k, v and output from the factory."""

    def __init__(self, d_model: int, n_heads: int, head_dim: int, tokens: int, dropout: float, make: LayerFactory):
        super().__init__()
        inner = n_heads * head_dim
        self.n_heads, self.dropout = n_heads, dropout
        self.q, self.k, self.v = (make(d_model, inner, tokens, False) for _ in range(3))
        self.out = make(inner, d_model, tokens, False)

    def forward(self, x: Tensor, task: int, mask: Tensor) -> Tensor:
        b, n, _ = x.shape
        q, k, v = (layer(x, task).view(b, n, self.n_heads, -1).transpose(1, 2) for layer in (self.q, self.k, self.v))
        p = self.dropout if self.training else 0.0
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask, dropout_p=p)
        return self.out(y.transpose(1, 2).reshape(b, n, -1), task)


class Block(nn.Module):
    """Pre-norm transformer block; the FFN is one map (Tokenformer: one Pattention)."""

    def __init__(
        self, d_model: int, n_heads: int, head_dim: int, attn_tokens: int, ffn_tokens: int, dropout: float,
        make: LayerFactory,
    ) -> None:
        super().__init__()
        self.attn = Attention(d_model, n_heads, head_dim, attn_tokens, dropout, make)
        self.ffn = make(d_model, d_model, ffn_tokens, True)
        self.drop = nn.Dropout(dropout)

    def forward(self, x: Tensor, task: int, mask: Tensor) -> Tensor:
        x = x + self.drop(self.attn(layer_norm(x), task, mask))
        return x + self.drop(self.ffn(layer_norm(x), task))


class TemporalTransformer(nn.Module):
    """A stack of blocks over ``(B, steps·per_step, d)`` tokens with the block-causal mask."""

    def __init__(
        self, n_layers: int, d_model: int, n_heads: int, head_dim: int, attn_tokens: int, ffn_tokens: int,
        dropout: float, make: LayerFactory,
    ) -> None:
        super().__init__()
        self.blocks = nn.ModuleList(
            Block(d_model, n_heads, head_dim, attn_tokens, ffn_tokens, dropout, make) for _ in range(n_layers)
        )

    def forward(self, x: Tensor, task: int, steps: int) -> Tensor:
        mask = block_causal_mask(steps, x.shape[1] // steps, x.device)
        for block in self.blocks:
            x = block(x, task, mask)
        return layer_norm(x)

