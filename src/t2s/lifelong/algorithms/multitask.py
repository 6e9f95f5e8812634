"""Multitask: one ``nn.Linear`` policy trained on every task's demos at once.

Not a lifelong learner but its upper bound: there is nothing to forget. Its plan is one
stage that trains all tasks together and then evaluates every task; its result is the
mean success, with no transfer metrics.
"""

from t2s.lifelong.algorithms.base import Stage, register
from t2s.lifelong.algorithms.sequential import Sequential


@register("multitask")
class Multitask(Sequential):
    def plan(self, num_tasks: int) -> list[Stage]:
        every = tuple(range(num_tasks))
        return [Stage(every, every)]
