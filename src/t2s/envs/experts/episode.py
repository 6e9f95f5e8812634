"""One expert episode: the loop that runs it and what it records (enough to write a LIBERO
demo and to re-render it)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from t2s.envs.experts.expert import Expert, make_expert
from t2s.envs.experts.placement import MAX_RESAMPLES, sample_placement
from t2s.seeding import action_noise_rng


@dataclass
class ExpertEpisode:
    """One episode, recorded without cameras.

    ``states[t]`` is the flattened MuJoCo state *before* ``actions[t]`` is applied, so
    replaying ``states`` reproduces the observations the policy would have seen.
    ``actions`` are the expert's choices; ``executed`` what was sent to the simulator, the
    same unless the rollout perturbed them (see ``rollout_expert``'s ``action_noise``).
    ``proprio`` holds what the rollout observed at each state (keys as in LIBERO's
    obs group: joint_states, gripper_states, ee_pos; plus ee_quat, the eef quaternion, where
    LIBERO's ee_ori is axis-angle), used to check replays.
    """

    seed: int
    init_state: np.ndarray
    states: np.ndarray  # (T, state_dim) float64
    actions: np.ndarray  # (T, 7) float64 in [-1, 1]
    success: bool
    proprio: dict[str, np.ndarray] = field(default_factory=dict)
    failure_reason: str = ""
    executed: np.ndarray | None = None  # (T, 7); None: the same as ``actions``

    @property
    def num_steps(self) -> int:
        return int(self.actions.shape[0])


#: The action dimensions ``action_noise`` perturbs: the arm's translation and rotation,
#: never the gripper (a flipped open/close command is a different demo, not a nearby state).
ARM_DIMS = slice(0, 6)
DEFAULT_MAX_STEPS = 600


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
    states, actions, executed = [], [], []
    proprio: dict[str, list[np.ndarray]] = {k: [] for k in _proprio(obs)}
    noise = action_noise_rng(seed)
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
