"""An expert: a script (a generator of actions) run from the simulator's current state,
and ``make_expert``, which picks the script from the task's BDDL goal.

Pick-and-place goals get :mod:`t2s.envs.experts.pick_place`; drawers, knobs and pushes
get :mod:`t2s.envs.experts.articulated`.
"""

from __future__ import annotations

import numpy as np

from t2s.envs.experts.articulated import articulated_script
from t2s.envs.experts.control import Servo
from t2s.envs.experts.pick_place import pick_and_place, pick_place_goal
from t2s.envs.experts.primitives import Plan, Script
from t2s.envs.experts.scene import Scene

#: Which scripts made a dataset's demos, so that datasets made by different scripts are
#: never mixed; a change that alters some task's demos takes a number no scripts had.
#: 1: today's scripts (and every dataset from before revisions were recorded). 2 (commit
#: 9af1487, not kept): drawer pulls and plate pushes passed their waypoints without
#: stopping; T2S imitated those demos worse (benchmarks/results/single_task.md).
REVISION = 1


class Expert:
    """Runs one script (a generator of actions) from the current simulator state.

    ``begin()`` plans from the state the episode really starts in (after settling);
    ``act()`` returns the next action, holding still once the script has finished.
    """

    def __init__(self, env, script: Script, name: str):
        self.env = env
        self.script = script
        self.name = name
        self.scene = Scene(env)
        self.servo: Servo | None = None
        self._plan: Plan | None = None
        self.finished = False
        self.script_ok: bool | None = None

    def begin(self) -> None:
        self.servo = Servo.start(self.scene)
        self._plan = self.script(self.scene, self.servo)
        self.finished, self.script_ok = False, None

    def act(self) -> np.ndarray:
        if self._plan is None or self.servo is None:
            raise RuntimeError("Expert.act() before begin()")
        if not self.finished:
            try:
                return np.clip(next(self._plan), -1.0, 1.0)
            except StopIteration as stop:
                self.finished, self.script_ok = True, bool(stop.value)
        return np.clip(self.servo.hold(), -1.0, 1.0)


def make_expert(env) -> Expert:
    """The expert for ``env``'s task, chosen from its BDDL goal."""
    scene = Scene(env)
    goals = [pick_place_goal(scene, p) for p in scene.goal()]
    if len(goals) == 1 and goals[0] is not None:
        goal = goals[0]
        return Expert(env, lambda sc, sv: pick_and_place(sc, sv, goal), f"pick_place({goal.obj}->{goal.dest})")
    return Expert(env, *articulated_script(scene))
