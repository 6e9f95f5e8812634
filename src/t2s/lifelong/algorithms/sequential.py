"""SEQUENTIAL: fine-tune one ``nn.Linear`` policy on each task in turn (forgetting's baseline)."""

from t2s.lifelong.algorithms.base import Algorithm, register


@register("sequential")
class Sequential(Algorithm):
    """Everything the base class does: train task after task, nothing kept back."""
