"""SEQUENTIAL: fine-tune one ``nn.Linear`` policy on each task in turn (forgetting's baseline)."""

from t2s.lifelong.algorithms.base import Algorithm, register
from t2s.models.policy import LinearPolicy, Policy


@register("sequential")
class Sequential(Algorithm):
    """Train task after task with nothing kept back: the behaviour ER, EWC and PackNet build on."""

    def make_policy(self) -> Policy:
        return LinearPolicy(self.config.policy)
