"""Lifelong learning algorithms, by name: ``algorithm_class("t2s")``; see ``base.py`` to add one."""

from t2s.lifelong.algorithms import er, ewc, multitask, packnet, sequential, t2s_algo  # noqa: F401 (they register themselves)
from t2s.lifelong.algorithms.base import ALGORITHMS, Algorithm, Stage, algorithm_class, register
from t2s.lifelong.algorithms.sequential import Sequential

__all__ = ["ALGORITHMS", "Algorithm", "Sequential", "Stage", "algorithm_class", "register"]
