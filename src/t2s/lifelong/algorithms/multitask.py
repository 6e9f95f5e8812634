"""Multitask: one ``nn.Linear`` policy trained on every task's demos at once.

Not a lifelong learner but its upper bound: there is nothing to forget. The runner trains
it once on all tasks (``joint``) and evaluates every task after that single stage; its
result is the mean success, with no transfer metrics.
"""

from t2s.lifelong.algorithms.base import Algorithm, register


@register("multitask")
class Multitask(Algorithm):
    joint = True
