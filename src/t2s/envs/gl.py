"""Headless OpenGL back-end selection for MuJoCo: EGL, else OSMesa, else a clear error.

The choice must be made before robosuite or mujoco is imported (both read MUJOCO_GL once),
so every entry point calls :func:`configure_gl` first. The result is stored in the
environment, so worker processes inherit it without probing again.
"""

from __future__ import annotations

import os
import subprocess
import sys

from t2s import T2SError

BACKENDS = ("egl", "osmesa")
APT_PACKAGES = {"egl": "libegl1 libegl-mesa0 libgl1-mesa-dri", "osmesa": "libosmesa6"}

_PROBE = """
import mujoco
ctx = mujoco.GLContext(16, 16)
ctx.make_current()
from OpenGL import GL
print(GL.glGetString(GL.GL_RENDERER).decode())
ctx.free()
"""


def _backend_env(backend: str) -> dict[str, str]:
    return {"MUJOCO_GL": backend, "PYOPENGL_PLATFORM": backend}


PROBE_TIMEOUT_S = 300  # a loaded machine can take minutes to start Python and mujoco


def probe(backend: str) -> str | None:
    """The renderer string if `backend` can make a context in a fresh process, else None."""
    env = {**os.environ, **_backend_env(backend)}
    try:
        out = subprocess.run(
            [sys.executable, "-c", _PROBE], env=env, capture_output=True, text=True,
            timeout=PROBE_TIMEOUT_S,
        )
    except subprocess.TimeoutExpired:
        raise T2SError(
            f"probing the {backend} OpenGL back-end did not finish in {PROBE_TIMEOUT_S} s "
            "(is the machine overloaded?); set MUJOCO_GL=egl or MUJOCO_GL=osmesa to skip the probe"
        ) from None
    return out.stdout.strip().splitlines()[-1] if out.returncode == 0 and out.stdout.strip() else None


def configure_gl() -> str:
    """Pick and export the GL back-end; returns its name. A user's MUJOCO_GL is respected."""
    chosen = os.environ.get("MUJOCO_GL")
    if chosen:
        os.environ.setdefault("PYOPENGL_PLATFORM", chosen if chosen in BACKENDS else "")
        return chosen
    for backend in BACKENDS:
        if probe(backend) is not None:
            os.environ.update(_backend_env(backend))
            return backend
    raise T2SError(
        "no headless OpenGL back-end works (tried EGL and OSMesa). Install one with\n"
        f"  sudo apt-get install -y {APT_PACKAGES['egl']}\n"
        f"or\n  sudo apt-get install -y {APT_PACKAGES['osmesa']}\n"
        "then run `t2s envs check`."
    )


def make_current(sim) -> None:
    """Make the GL context of a robosuite sim current, before it renders or frees buffers.

    robosuite 1.4 never does this itself, and it renders into (and frees MuJoCo's buffers
    in) whatever context is current: with several envs with cameras in one process, one
    env's creation or closing silently corrupts another's images.
    """
    ctx = getattr(sim, "_render_context_offscreen", None)
    if ctx is not None:
        ctx.gl_ctx.make_current()


def renderer_string() -> str:
    """GL_RENDERER of the configured back-end, e.g. 'llvmpipe (LLVM 15.0.6, 256 bits)'."""
    backend = configure_gl()
    renderer = probe(backend)
    if renderer is None:
        raise T2SError(
            f"MUJOCO_GL={backend} cannot create an OpenGL context; unset MUJOCO_GL to let t2s "
            f"choose, or install `{APT_PACKAGES.get(backend, APT_PACKAGES['egl'])}`"
        )
    return renderer
