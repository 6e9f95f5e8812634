"""Scripted experts: privileged-state controllers that emit the 7-d OSC actions a policy emits.

``make_expert(env)`` reads the task's BDDL goal and picks the skill (pick-and-place here,
drawers/knobs/pushes in :mod:`t2s.envs.experts.articulated`); ``rollout_expert`` runs one
seeded episode and records what a LIBERO demo needs.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from t2s import T2SError
from t2s.envs.experts.control import OPEN, Servo
from t2s.envs.experts.episode import ExpertEpisode
from t2s.envs.experts.primitives import Plan
from t2s.envs.experts.scene import Scene

#: No-op action (hand still, fingers open), as LIBERO's evaluation uses for warm-up.
NOOP = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, OPEN])
#: Placements are sampled above their rest pose; objects fall for a few steps (some, like
#: a bowl dropped into a drawer, for ~20). Settling runs at least SETTLE_STEPS no-ops and
#: then until every movable object is still, at most MAX_SETTLE_STEPS.
SETTLE_STEPS = 10
MAX_SETTLE_STEPS = 60
STILL_SPEED = 0.0005  # metres per control step
REACH = 0.95  # metres from the robot base (xy) a goal object must rest within
MAX_FALL = 0.15  # metres below the robot's base (table height) a goal object may end
MAX_RESAMPLES = 5
DEFAULT_MAX_STEPS = 600
#: The action dimensions ``action_noise`` perturbs: the arm's translation and rotation,
#: never the gripper (a flipped open/close command is a different demo, not a nearby state).
ARM_DIMS = slice(0, 6)
NOISE_STREAM = 0xDA27  # second word of the noise generator's seed, apart from the placement's

Script = Callable[[Scene, Servo], Plan]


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
        if self._plan is None:
            raise RuntimeError("Expert.act() before begin()")
        if not self.finished:
            try:
                return np.clip(next(self._plan), -1.0, 1.0)
            except StopIteration as stop:
                self.finished, self.script_ok = True, bool(stop.value)
        return np.clip(self.servo.hold(), -1.0, 1.0)


def _pick_place_expert(env, scene: Scene) -> Expert | None:
    from t2s.envs.experts.pick_place import pick_and_place, pick_place_goal

    goals = [pick_place_goal(scene, p) for p in scene.goal()]
    if len(goals) != 1 or goals[0] is None:
        return None
    goal = goals[0]
    return Expert(env, lambda sc, sv: pick_and_place(sc, sv, goal), f"pick_place({goal.obj}->{goal.dest})")


def make_expert(env) -> Expert:
    """The expert for ``env``'s task, chosen from its BDDL goal."""
    expert = _pick_place_expert(env, Scene(env))
    if expert is not None:
        return expert
    try:
        from t2s.envs.experts.articulated import make_articulated_expert
    except ImportError:
        task = env.task
        raise T2SError(
            f"no scripted expert for {task.suite} task {task.task_id} ({task.language!r}) yet: "
            "it is not pick-and-place and t2s.envs.experts.articulated is not available"
        ) from None
    return make_articulated_expert(env)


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
            candidate = int(np.random.SeedSequence([seed, attempt]).generate_state(1)[0])
    return candidate, obs, False


def _proprio(obs: dict) -> dict[str, np.ndarray]:
    return {
        "joint_states": obs["robot0_joint_pos"],
        "gripper_states": obs["robot0_gripper_qpos"],
        "ee_pos": obs["robot0_eef_pos"],
        "ee_quat": obs["robot0_eef_quat"],
    }


def rollout_expert(env, seed: int, max_steps: int = DEFAULT_MAX_STEPS,
                   expert: Expert | None = None, action_noise: float = 0.0) -> ExpertEpisode:
    """One seeded expert episode from an env-sampled placement.

    The env is reset with ``seed``, objects settle under no-op actions *before* recording
    (``init_state`` is the settled state), then states/actions/proprio are recorded until
    success or ``max_steps``. A broken placement (see :func:`settle`) is replaced by one
    from a seed derived from ``seed``; the episode's ``seed`` is the one really used. If no
    usable placement turns up, the episode is an empty failure saying so.

    ``action_noise`` > 0 executes each action with Gaussian noise of that std (action
    units) on the arm dimensions but records the expert's own action (DART, Laskey et al.
    2017): the expert is closed-loop, so the demos visit states a little off its path and
    label them with the correction back to it, the states a cloned policy drifts into.
    The noise is drawn from a generator seeded by the episode's seed.
    """
    seed, obs, usable = sample_placement(env, seed)
    if not usable:
        empty = np.zeros((0, env.get_state().shape[0]))
        return ExpertEpisode(seed=seed, init_state=env.get_state(), states=empty,
                             actions=np.zeros((0, 7)), success=False,
                             failure_reason=f"no usable placement in {MAX_RESAMPLES} tries: "
                             "a goal object ends off the table or out of reach")
    expert = expert or make_expert(env)
    expert.begin()
    init_state = env.get_state()
    states, actions, executed, proprio = [], [], [], {k: [] for k in _proprio(obs)}
    noise = np.random.default_rng([seed, NOISE_STREAM])
    success = False
    for _ in range(max_steps):
        action = expert.act()
        states.append(env.get_state())
        for k, v in _proprio(obs).items():
            proprio[k].append(np.array(v, dtype=np.float64))
        actions.append(action)
        executed.append(_perturb(action, noise, action_noise))
        obs, *_ = env.step(executed[-1])
        success = env.success()
        if success:  # LIBERO's episodes end here too (done = success)
            break
    return ExpertEpisode(
        seed=seed,
        init_state=init_state,
        states=np.array(states),
        actions=np.array(actions),
        success=success,
        proprio={k: np.array(v) for k, v in proprio.items()},
        failure_reason="" if success else _failure_reason(expert, max_steps),
        executed=np.array(executed) if action_noise > 0 else None,
    )


def _perturb(action: np.ndarray, rng: np.random.Generator, std: float) -> np.ndarray:
    if std <= 0:
        return action
    noisy = action.copy()
    noisy[ARM_DIMS] += rng.normal(0.0, std, size=noisy[ARM_DIMS].shape)
    return np.clip(noisy, -1.0, 1.0)


def _failure_reason(expert: Expert, max_steps: int) -> str:
    if expert.finished and not expert.script_ok:
        return f"{expert.name}: script gave up"
    if expert.finished:
        return f"{expert.name}: script finished but the goal is not satisfied"
    return f"{expert.name}: no success within {max_steps} steps"


__all__ = ["Expert", "ExpertEpisode", "Script", "make_expert", "rollout_expert", "sample_placement", "settle", "NOOP"]
