"""Render profiles: `upstream` (LIBERO's visuals as shipped) and `fast` (for CPU machines).

Placeholder owned by the render-profile work: only `upstream` is implemented here yet.
"""

from __future__ import annotations

from t2s import T2SError

RENDER_PROFILES = ("upstream", "fast")


def check_render_profile(profile: str) -> str:
    if profile not in RENDER_PROFILES:
        raise T2SError(f"unknown render profile {profile!r}; choose one of: {', '.join(RENDER_PROFILES)}")
    return profile


def apply_render_profile(raw_env, profile: str) -> None:
    """Change a freshly built robosuite env's visuals in place; physics never changes."""
    check_render_profile(profile)
