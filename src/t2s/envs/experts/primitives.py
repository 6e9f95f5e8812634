"""Reusable motion primitives, written as generators of OSC actions.

A primitive ``yield``s one action per control step and ``return``s whether it achieved its
end condition, so scripts compose with ``ok = yield from move_to(...)``. The rollout loop
steps the env between yields, so every primitive sees fresh simulator state.
"""

from __future__ import annotations

from collections.abc import Callable, Generator

import numpy as np

from t2s.envs.experts.control import CLOSE, OPEN, Servo
from t2s.envs.experts.scene import Scene

#: What a primitive or a whole script is: actions out, success flag as return value.
Plan = Generator[np.ndarray, None, bool]
#: A skill or a whole expert's plan: given the scene and the servo, the actions to take.
Script = Callable[[Scene, Servo], Plan]


def move_to(
    servo: Servo,
    target: np.ndarray | Callable[[], np.ndarray],
    *,
    tol: float = 0.008,
    max_steps: int = 150,
    max_speed: float = 1.0,
) -> Plan:
    """Servo the grip site to ``target`` (fixed, or re-evaluated each step) until reached.

    Returns False when ``max_steps`` pass first (an unreachable target, a collision).
    """
    goal = target if callable(target) else (lambda: target)
    servo.clear_history()
    for _ in range(max_steps):
        if servo.reached(goal(), tol):
            return True
        yield servo.action(goal(), max_speed)
    return False


def descend(
    servo: Servo,
    target: np.ndarray,
    *,
    tol: float = 0.004,
    max_steps: int = 80,
    max_speed: float = 0.6,
    stop: Callable[[], bool] | None = None,
) -> Plan:
    """Move (usually down) toward ``target`` until there, blocked, or ``stop()``.

    Being blocked is the normal end of a descent onto a surface, so it counts as done;
    only running out of steps returns False.
    """
    servo.clear_history()
    for step in range(max_steps):
        if servo.error(target) < tol or (stop is not None and stop()):
            return True
        if step >= 8 and servo.stalled():
            return True
        yield servo.action(target, max_speed)
    return False


def set_gripper(servo: Servo, command: float, steps: int = 12) -> Plan:
    """Open (-1) or close (+1) the fingers while the hand holds its position."""
    servo.gripper = command
    servo.clear_history()  # no push left over from a descent: it would jam the fingers
    here = servo.scene.grip_pos()
    for _ in range(steps):
        yield servo.action(here)
    return True


def close(servo: Servo, steps: int = 12) -> Plan:
    return (yield from set_gripper(servo, CLOSE, steps))


def open_(servo: Servo, steps: int = 8) -> Plan:
    return (yield from set_gripper(servo, OPEN, steps))


def turn_to(servo: Servo, yaw: float, max_steps: int = 60) -> Plan:
    """Rotate the hand to ``yaw`` about world z while holding its position."""
    servo.yaw = yaw
    here = servo.scene.grip_pos()
    for _ in range(max_steps):
        if servo.yaw_error() < 0.05:
            return True
        yield servo.action(here)
    return False


def retreat(servo: Servo, height: float, max_steps: int = 40) -> Plan:
    """Rise straight up by ``height`` (after releasing an object)."""
    target = servo.scene.grip_pos() + np.array([0.0, 0.0, height])
    return (yield from move_to(servo, target, tol=0.015, max_steps=max_steps))
