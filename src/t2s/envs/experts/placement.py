"""A usable starting placement: reset, let the objects settle, resample a broken one."""

from __future__ import annotations

import numpy as np

from t2s.envs.experts.control import NOOP
from t2s.envs.experts.scene import Scene
from t2s.seeding import placement_retry_seed

#: Placements are sampled above their rest pose; objects fall for a few steps (some, like
#: a bowl dropped into a drawer, for ~20). Settling runs at least SETTLE_STEPS no-ops and
#: then until every movable object is still, at most MAX_SETTLE_STEPS.
SETTLE_STEPS = 10
MAX_SETTLE_STEPS = 60
STILL_SPEED = 0.0005  # metres per control step
REACH = 0.95  # metres from the robot base (xy) a goal object must rest within
MAX_FALL = 0.15  # metres below the robot's base (table height) a goal object may end
MAX_RESAMPLES = 5


def settle(env) -> tuple[dict, bool]:
    """No-op steps until the sampled placement has come to rest.

    Returns the last observation and whether the placement is usable. LIBERO drops objects
    into fixture regions from up to a metre above them, and now and then one bounces away
    (seen for the bowl of libero_spatial's drawer task, which can land off the table). A
    placement whose goal objects end out of the robot's reach, below the table, or never
    come to rest, is not a task anyone could solve.
    """
    scene = Scene(env)
    names = _goal_objects(scene)
    before = np.array([scene.body_pos(n) for n in names]).reshape(-1, 3)
    still = False
    for step in range(MAX_SETTLE_STEPS):
        obs, *_ = env.step(NOOP)
        now = np.array([scene.body_pos(n) for n in names]).reshape(-1, 3)
        still = bool(np.abs(now - before).max(initial=0.0) < STILL_SPEED)
        before = now
        if step + 1 >= SETTLE_STEPS and still:
            break
    base = env.sim.data.get_body_xpos("robot0_base")
    reach = np.linalg.norm(before[:, :2] - base[:2], axis=1).max(initial=0.0)
    fell = bool(np.any(before[:, 2] < base[2] - MAX_FALL))  # the robot stands at table height
    return obs, still and reach < REACH and not fell


def _goal_objects(scene: Scene) -> list[str]:
    """Movable objects the goal names (distractors may end anywhere)."""
    movable = set(scene.movable_objects())
    return sorted({a for p in scene.goal() for a in p.args if a in movable})


def sample_placement(env, seed: int) -> tuple[int, dict, bool]:
    """Reset with ``seed``; if that placement is broken, with seeds derived from it.

    Returns the seed actually used (recorded in the episode), the settled observation and
    whether a usable placement was found within MAX_RESAMPLES tries.
    """
    candidate = seed
    for attempt in range(1, MAX_RESAMPLES + 1):
        env.reset(seed=candidate)
        obs, ok = settle(env)
        if ok:
            return candidate, obs, True
        if attempt < MAX_RESAMPLES:
            candidate = placement_retry_seed(seed, attempt)
    return candidate, obs, False
