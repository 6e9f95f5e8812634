"""The servo that turns a target gripper pose into a 7-d OSC_POSE action in [-1, 1].

OSC_POSE reads an action as deltas: one unit is 5 cm of position or 0.5 rad of rotation
(world-frame axis-angle), plus the gripper command (-1 open, +1 close). The servo is a
proportional controller on those deltas, saturated to the action box, so the commands an
expert emits are exactly the kind a learned policy emits.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np

from t2s.envs.experts.scene import Scene

POS_UNIT = 0.05  # metres per action unit
ROT_UNIT = 0.5  # radians per action unit
POS_GAIN = 2.0
#: Integral gain (per step) on position errors under INTEGRAL_ZONE: removes the sag of an
#: arm carrying an object, which a purely proportional servo never closes.
INTEGRAL_GAIN = 0.1
INTEGRAL_ZONE = 0.03
OPEN, CLOSE = -1.0, 1.0
#: No-op action (hand still, fingers open), as LIBERO's evaluation uses for warm-up.
NOOP = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, OPEN])


def rot_z(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def top_down(mat: np.ndarray) -> np.ndarray:
    """The exactly top-down orientation nearest ``mat`` (keeps its heading).

    The robot starts a few degrees off vertical; grasps plan with a vertical finger axis.
    """
    z = np.array([0.0, 0.0, -1.0])
    x = mat[:, 0] - z * (mat[:, 0] @ z)
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(z, x), z])


def rotation_error(desired: np.ndarray, current: np.ndarray) -> np.ndarray:
    """World-frame axis-angle-like error (what OSC integrates), as robosuite computes it."""
    return 0.5 * sum(np.cross(current[:, i], desired[:, i]) for i in range(3))


def closing_axis(mat: np.ndarray) -> np.ndarray:
    """The horizontal direction the Panda fingers close along (the grip site's x axis)."""
    a = mat[:2, 0]
    return a / np.linalg.norm(a)


def yaw_to_align(scene: Scene, base: np.ndarray, direction: np.ndarray) -> float:
    """The yaw (added to ``base``) that makes the fingers close along ``direction``.

    The gripper is symmetric, so the yaw is reduced to [-pi/2, pi/2).
    """
    a = closing_axis(base)
    yaw = np.arctan2(direction[1], direction[0]) - np.arctan2(a[1], a[0])
    return float((yaw + np.pi / 2) % np.pi - np.pi / 2)


@dataclass
class Servo:
    """Pose servo around a fixed top-down base orientation.

    ``yaw`` rotates the base about world z; ``gripper`` is the last command sent and is
    repeated until changed, so primitives only say when the hand opens or closes.
    """

    scene: Scene
    base: np.ndarray
    yaw: float = 0.0
    gripper: float = OPEN
    history: deque = field(default_factory=lambda: deque(maxlen=12))
    integral: np.ndarray = field(default_factory=lambda: np.zeros(3))

    @classmethod
    def start(cls, scene: Scene) -> Servo:
        return cls(scene=scene, base=top_down(scene.grip_mat()))

    def target_mat(self) -> np.ndarray:
        return rot_z(self.yaw) @ self.base

    def action(self, target: np.ndarray, max_speed: float = 1.0) -> np.ndarray:
        """One action toward ``target`` (grip-site position) holding the planned yaw.

        ``max_speed`` (in action units) caps the translation, e.g. for careful descents.
        """
        grip = self.scene.grip_pos()
        self.history.append(grip)
        err = np.asarray(target) - grip
        self.integral = self.integral + err if np.linalg.norm(err) < INTEGRAL_ZONE else np.zeros(3)
        err = err + INTEGRAL_GAIN * self.integral
        pos = np.clip(POS_GAIN * err / POS_UNIT, -max_speed, max_speed)
        rot = np.clip(rotation_error(self.target_mat(), self.scene.grip_mat()) / ROT_UNIT, -1, 1)
        return np.concatenate([pos, rot, [self.gripper]])

    def hold(self) -> np.ndarray:
        """Stay where the hand is (used while the fingers open or close)."""
        return self.action(self.scene.grip_pos())

    # -- tests primitives use to end a phase -----------------------------------------
    def error(self, target: np.ndarray) -> float:
        return float(np.linalg.norm(np.asarray(target) - self.scene.grip_pos()))

    def yaw_error(self) -> float:
        return float(np.linalg.norm(rotation_error(self.target_mat(), self.scene.grip_mat())))

    def speed(self, steps: int = 3) -> float:
        """Mean hand displacement per control step over the last ``steps`` steps."""
        if len(self.history) < steps + 1:
            return np.inf
        h = list(self.history)[-(steps + 1) :]
        return float(np.linalg.norm(h[-1] - h[0]) / steps)

    def reached(self, target: np.ndarray, tol: float = 0.008, still: float = 0.002) -> bool:
        """Within ``tol`` of the target, turned to the planned yaw, and (nearly) at rest."""
        return self.error(target) < tol and self.yaw_error() < 0.08 and self.speed() < still

    def stalled(self, steps: int = 6, eps: float = 0.0015) -> bool:
        """The hand barely moved for ``steps`` steps although commanded: it is blocked."""
        return self.speed(steps) < eps

    def clear_history(self) -> None:
        """Forget motion and accumulated error: a new phase with a new target starts."""
        self.history.clear()
        self.integral = np.zeros(3)
