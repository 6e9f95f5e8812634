"""What one expert rollout records: enough to write a LIBERO demo and to re-render it."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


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
