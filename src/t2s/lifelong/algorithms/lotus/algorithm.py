"""LOTUS as a lifelong algorithm: discover skills in each new task, train the skills it uses and
the meta-controller, replay earlier tasks.

Before a stage trains, its tasks' demos are segmented and their segments join or found skills
(``discovery.py``; the first stage clusters, later ones grow the library); a skill found now
gets a fresh policy (``policy.py``). The stage then trains the skills its tasks' segments use,
each on its segments' windows, and the meta-controller on every window; the other skills
stay as they are. Earlier tasks are replayed as ER replays them (``er.py``: each task's first
``n_memories`` windows, one replay batch per step), for the skills being trained and the
meta-controller alike (LOTUS replays a few demos of each earlier task).

Two protocols (``protocol``): ``sequential`` — the ten tasks one after another, as every
method of the T2S paper's Table I (the first task is clustered alone) — and ``lotus``,
LOTUS's own: the first ``base_tasks`` (6) together as one multitask stage, clustered
together, then the rest one by one. Its metrics are over stages (``RunResults.stage_matrix``:
the base stage is one row and one column, its tasks' mean), as LOTUS's numbers are.

Results record the discovery diagnostics (``report``): skills found, segments and mean
segment length, overall and per task.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from t2s import T2SError
from t2s.data.features import TaskFeatures
from t2s.lifelong.algorithms.base import Stage, one_task_after_another, register
from t2s.lifelong.algorithms.er import ExperienceReplay
from t2s.lifelong.algorithms.lotus.discovery import DiscoveryConfig, SkillLibrary
from t2s.lifelong.algorithms.lotus.policy import HierarchicalPolicy, subgoal_features

PROTOCOLS = ("sequential", "lotus")


@register("lotus")
class Lotus(ExperienceReplay):
    """Options: discovery's ``k`` (2), ``scale`` (1.0), ``min_length`` (30), ``min_members`` (15);
    the subgoal ``horizon`` (30) and ``meta_every`` (5); ``protocol`` (``sequential`` or
    ``lotus``) and ``base_tasks`` (6); ER's ``n_memories`` and ``memory``."""

    option_defaults = {**ExperienceReplay.option_defaults, "k": 2, "scale": 1.0, "min_length": 30,
                       "min_members": 15, "horizon": 30, "meta_every": 5, "protocol": "sequential", "base_tasks": 6}
    # Not a Policy: a library of them under a meta-controller, with every method a run calls.
    policy: HierarchicalPolicy  # type: ignore[assignment]

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        o = self.options
        low = [name for name in ("k", "min_length", "min_members", "horizon", "meta_every", "base_tasks")
               if int(o[name]) < 1]
        if low or float(o["scale"]) <= 0:
            raise T2SError(f"lotus's {', '.join(low) or 'scale'} must be positive (options: {o})")
        if o["protocol"] not in PROTOCOLS:
            raise T2SError(f"lotus's protocol must be one of {', '.join(PROTOCOLS)}, not {o['protocol']!r}")
        if o["protocol"] == "lotus" and self.num_tasks <= int(o["base_tasks"]):
            raise T2SError(f"lotus's own protocol trains {o['base_tasks']} base tasks together and then the rest: "
                           f"give more than {o['base_tasks']} tasks, or lower base_tasks")
        if self.config.policy.visual != "pooled":
            raise T2SError("lotus describes frames by pooled camera features: use policy.visual=pooled")
        self.library = SkillLibrary(DiscoveryConfig(k=int(o["k"]), scale=float(o["scale"]),
                                                    min_length=int(o["min_length"]),
                                                    min_members=int(o["min_members"]), seed=self.config.seed))

    def plan(self, num_tasks: int) -> list[Stage]:
        if self.options["protocol"] == "sequential":
            return one_task_after_another(num_tasks)
        base = tuple(range(int(self.options["base_tasks"])))
        return [Stage(base, base), *one_task_after_another(num_tasks)[len(base):]]

    def make_policy(self) -> HierarchicalPolicy:  # type: ignore[override]
        return HierarchicalPolicy(self.config.policy, int(self.options["horizon"]), int(self.options["meta_every"]),
                                  seed=self.config.policy.seed)

    def start_task(self, k: int, features: TaskFeatures) -> None:
        """Once the stage's last task is reached: discover its tasks' skills, then train those they use."""
        stage = next(s for s in self.plan(self.num_tasks) if k in s.trains)
        if k != max(stage.trains):
            return
        demos = {t: _demo_frames(self.features[t]) for t in stage.trains}
        if not self.library.segments:
            self.library.cluster_tasks(demos)
        else:
            for t, frames in demos.items():
                self.library.add_task(t, frames)
        self._attach()
        self.policy.trained_skills = {lab for s, lab in zip(self.library.segments, self.library.labels)
                                      if s.task in stage.trains}

    def _attach(self) -> None:
        """A policy per skill, and the per-frame skill and subgoal tables of every task in the
        library (replay batches need the earlier tasks') that the policy lacks."""
        self.policy.grow(self.library.num_skills)
        for t in sorted({s.task for s in self.library.segments} - set(self.policy.frame_skills)):
            skills, goals = _frame_tables(self.library, t, self.features[t], int(self.options["horizon"]))
            self.policy.frame_skills[t], self.policy.frame_subgoals[t] = skills, goals

    def report(self) -> dict[str, Any]:
        return {"lotus_discovery": self.library.diagnostics()}

    def state_dict(self) -> dict:
        return {**super().state_dict(), "library": self.library.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        self.library.load_state_dict(state["library"])
        self.policy.grow(self.library.num_skills)  # the tables follow in start_task, from the run's features
        super().load_state_dict(state)


def _demo_frames(features: TaskFeatures) -> list[np.ndarray]:
    """Each demo's per-frame discovery features: both cameras, each L2-normalised."""
    return [subgoal_features(features.agentview[s:s + n], features.eye_in_hand[s:s + n]).numpy()
            for s, n in zip(features.episode_starts, features.lengths)]


def _frame_tables(library: SkillLibrary, task: int, features: TaskFeatures,
                  horizon: int) -> tuple[np.ndarray, torch.Tensor]:
    """Per row of the task's features: its skill, and its subgoal — the features of the frame
    ``horizon`` steps ahead, or its segment's last frame if that comes first (float16)."""
    skills, goal_rows = [], []
    for demo, (start, n) in enumerate(zip(features.episode_starts, features.lengths)):
        skills.append(library.skill_of_frames(task, demo, n))
        ends = np.zeros(n, dtype=np.int64)
        for seg in library.segments:
            if (seg.task, seg.demo) == (task, demo):
                ends[seg.start:seg.end + 1] = seg.end  # a shared boundary frame: the later segment's
        goal_rows.append(start + np.minimum(np.arange(n) + horizon, ends))
    rows = np.concatenate(goal_rows)
    goals = subgoal_features(features.agentview[rows], features.eye_in_hand[rows]).half()
    return np.concatenate(skills), goals
