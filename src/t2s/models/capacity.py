"""What one task's network can express, map by map: T2S beside its ``nn.Linear`` twin.

Both policies come from one architecture, so their maps have the same names. A Pattention
map with j active tokens writes its output as a combination of j value tokens, so the
output spans at most min(j, d_out) directions, and one task's active parameters are its
j key and value tokens. The twin's Linear is full rank with a bias; its MLP (where it
stands for a Pattention with more tokens than outputs) has ``tokens`` hidden units.
"""

from __future__ import annotations

from dataclasses import dataclass

from torch import nn

from t2s.models.pattention import Pattention
from t2s.models.policy import LinearPolicy, PolicyConfig, T2SPolicy
from t2s.models.transformer import MLP


@dataclass(frozen=True)
class MapCapacity:
    name: str
    d_in: int
    d_out: int
    t2s_tokens: int  # j: the tokens one task uses in this map
    t2s_parameters: int  # j·(d_in + d_out)
    t2s_rank: int  # bound on the output's rank: min(j, d_out)
    twin_kind: str  # "Linear" or "MLP(h)"
    twin_parameters: int
    twin_rank: int


def capacity(config: PolicyConfig) -> list[MapCapacity]:
    """Every learnable map of the architecture with ``config``, in definition order."""
    t2s, twin = T2SPolicy(config, num_tasks=1), LinearPolicy(config)
    twins = dict(twin.named_modules())
    rows = []
    for name, layer in t2s.named_modules():
        if not isinstance(layer, Pattention):
            continue
        c, j = layer.config, layer.config.tokens_per_task
        other = twins[name]
        rows.append(MapCapacity(
            name=name, d_in=c.d_in, d_out=c.d_out, t2s_tokens=j, t2s_parameters=j * (c.d_in + c.d_out),
            t2s_rank=min(j, c.d_out), twin_kind=_kind(other), twin_parameters=_count(other),
            twin_rank=min(other.fc.out_features, c.d_out) if isinstance(other, MLP) else min(c.d_in, c.d_out),
        ))
    return rows


def _kind(module: nn.Module) -> str:
    return f"MLP({module.fc.out_features})" if isinstance(module, MLP) else "Linear"


def _count(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())
