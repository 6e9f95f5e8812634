"""Models: Pattention layers with T2S token pools, and the policies built from them."""

from t2s.models.pattention import (
    Pattention,
    PattentionConfig,
    TaskTokens,
    add_task,
    pattention_layers,
    token_report,
    trainable_parameters,
)
from t2s.models.policy import PROFILES, History, LinearPolicy, PolicyConfig, T2SPolicy

__all__ = [
    "History",
    "LinearPolicy",
    "PROFILES",
    "Pattention",
    "PattentionConfig",
    "PolicyConfig",
    "T2SPolicy",
    "TaskTokens",
    "add_task",
    "pattention_layers",
    "token_report",
    "trainable_parameters",
]
