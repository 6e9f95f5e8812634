"""Models: Pattention layers with T2S token pools."""

from t2s.models.pattention import (
    Pattention,
    PattentionConfig,
    TaskTokens,
    add_task,
    pattention_layers,
    token_report,
    trainable_parameters,
)

__all__ = [
    "Pattention",
    "PattentionConfig",
    "TaskTokens",
    "add_task",
    "pattention_layers",
    "token_report",
    "trainable_parameters",
]
