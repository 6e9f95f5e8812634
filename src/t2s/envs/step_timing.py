"""Where an environment step's time goes: exclusive wall-clock time per part of the simulator.

``StepTimer(env)`` wraps, on one ``LiberoEnv``, the calls a robosuite step is made of and
charges each part its *exclusive* time (its own time minus the timed calls nested in it):

- ``physics``: MuJoCo's ``mj_step`` and ``mj_forward`` (robosuite's ``sim.step``/``sim.forward``);
- ``controller``: the robot's ``_pre_action`` (robosuite's OSC and gripper code in Python),
  without the physics it calls;
- ``observables``: ``_update_observables`` and ``_get_observations`` without the renders;
- ``render <camera>``: each camera's ``sim.render`` (drawing and reading the pixels back);
- ``env other``: the rest of ``LiberoEnv.step`` (reward, success, LIBERO's and robosuite's glue).

Callers time their own parts with ``timer.phase(name)`` (rollout workers: each camera's
encoding). Only benchmarks build one (``EnvSpec.profile``); the wrappers change no result.
"""

from __future__ import annotations

import contextlib
import functools
import time
from collections import defaultdict
from collections.abc import Callable, Iterator
from typing import Any

ENV_STEP = "env other"


class StepTimer:
    """Exclusive seconds per phase since the last ``take()``."""

    def __init__(self, env) -> None:
        self.seconds: dict[str, float] = defaultdict(float)
        self._nested = [0.0]  # per open timed call: time spent in timed calls inside it
        raw, sim = env.raw, env.sim
        for name in ("step", "forward"):
            self._wrap(sim, name, "physics")
        self._wrap(raw, "_pre_action", "controller")
        for name in ("_update_observables", "_get_observations"):
            self._wrap(raw, name, "observables")
        render = sim.render
        sim.render = lambda *args, **kwargs: self._timed(f"render {kwargs.get('camera_name')}", render, *args, **kwargs)
        self._wrap(env, "step", ENV_STEP)

    def _wrap(self, owner: Any, name: str, phase: str) -> None:
        method = getattr(owner, name)
        setattr(owner, name, functools.wraps(method)(lambda *a, **k: self._timed(phase, method, *a, **k)))

    def _timed(self, phase: str, fn: Callable, *args, **kwargs) -> Any:
        with self.phase(phase):
            return fn(*args, **kwargs)

    @contextlib.contextmanager
    def phase(self, name: str) -> Iterator[None]:
        """Charge the block's exclusive time to ``name``."""
        self._nested.append(0.0)
        start = time.perf_counter()
        try:
            yield
        finally:
            elapsed = time.perf_counter() - start
            self.seconds[name] += elapsed - self._nested.pop()
            self._nested[-1] += elapsed

    def take(self) -> dict[str, float]:
        """The seconds per phase so far, and start counting afresh."""
        taken, self.seconds = dict(self.seconds), defaultdict(float)
        return taken
