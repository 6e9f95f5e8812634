"""`t2s envs check`: does this machine build, render and step LIBERO environments?

It is what a user runs when their set-up misbehaves, so every failure becomes a
:class:`T2SError` that names the likely cause and the fix.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from t2s import T2SError
from t2s.envs.gl import APT_PACKAGES, configure_gl, renderer_string
from t2s.envs.suites import PAPER_SUITES

CAMERA_KEYS = ("agentview_image", "robot0_eye_in_hand_image")


@dataclass(frozen=True)
class SuiteCheck:
    suite: str
    task_id: int
    build_s: float  # building the env with cameras
    steps_per_s: float  # without cameras
    steps_per_s_cameras: float  # two cameras
    frame_std: float  # pixel standard deviation of the first frame (0 = blank)


@dataclass(frozen=True)
class CheckReport:
    backend: str
    renderer: str
    render_profile: str
    image_size: int
    suites: list[SuiteCheck]


def _fix_hint(backend: str) -> str:
    other = "osmesa" if backend == "egl" else "egl"
    return (
        f"Install the packages for MUJOCO_GL={backend}: sudo apt-get install -y "
        f"{APT_PACKAGES.get(backend, APT_PACKAGES['egl'])}\n"
        f"or try the other back-end: MUJOCO_GL={other} PYOPENGL_PLATFORM={other} t2s envs check "
        f"(needs {APT_PACKAGES[other]})."
    )


WARMUP_STEPS = 3  # the first steps of a process compile robosuite's numba kernels


def _steps_per_s(env, steps: int) -> float:
    actions = np.random.default_rng(0).uniform(-0.5, 0.5, size=(WARMUP_STEPS + steps, 7))
    for action in actions[:WARMUP_STEPS]:
        env.step(action)
    start = time.perf_counter()
    for action in actions[WARMUP_STEPS:]:
        env.step(action)
    return steps / (time.perf_counter() - start)


def _blank_frame_error(suite: str, key: str, backend: str) -> T2SError:
    return T2SError(
        f"{suite}: the {key} camera returned a blank frame with MUJOCO_GL={backend}; the GL "
        f"driver renders nothing.\n{_fix_hint(backend)}"
    )


def check_suite(suite: str, render_profile: str, steps: int, image_size: int, backend: str) -> SuiteCheck:
    """Build task 0 of `suite` without and with cameras, render, step, time it."""
    from t2s.envs.libero_env import make_env

    with make_env(suite, 0, cameras=False, render_profile=render_profile) as env:
        env.reset(seed=0)
        no_cameras = _steps_per_s(env, steps)
    start = time.perf_counter()
    try:
        env = make_env(suite, 0, cameras=True, image_size=image_size, render_profile=render_profile)
    except T2SError:
        raise
    except Exception as err:  # robosuite/mujoco raise many kinds when GL is broken
        raise T2SError(f"{suite}: creating the offscreen renderer failed: {err}\n{_fix_hint(backend)}") from err
    with env:
        build_s = time.perf_counter() - start
        obs = env.reset(seed=0)
        for key in CAMERA_KEYS:
            if obs[key].shape != (image_size, image_size, 3) or obs[key].std() < 1.0:
                raise _blank_frame_error(suite, key, backend)
        cameras = _steps_per_s(env, steps)
    std = float(min(obs[k].std() for k in CAMERA_KEYS))
    return SuiteCheck(suite, 0, build_s, no_cameras, cameras, std)


def check_environments(
    render_profile: str = "fast",
    suites: tuple[str, ...] = PAPER_SUITES,
    steps: int = 20,
    image_size: int = 128,
    progress: Callable[[str], None] = lambda message: None,
) -> CheckReport:
    """GL back-end, renderer and per-suite speed; raises T2SError with a fix on failure."""
    from t2s.envs.render_profiles import check_render_profile

    check_render_profile(render_profile)
    if steps < 1:
        raise T2SError(f"--steps must be at least 1, got {steps}")
    backend = configure_gl()
    progress(f"GL back-end {backend} (MUJOCO_GL={os.environ.get('MUJOCO_GL')})")
    renderer = renderer_string()
    progress(f"renderer {renderer}")
    results = []
    for suite in suites:
        progress(f"{suite}: building, rendering and stepping task 0")
        results.append(check_suite(suite, render_profile, steps, image_size, backend))
    return CheckReport(backend, renderer, render_profile, image_size, results)
