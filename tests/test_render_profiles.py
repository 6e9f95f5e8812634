"""Render profiles: `fast` changes only what the renderer draws, never the physics."""

from __future__ import annotations

import copy

import numpy as np
import pytest

from t2s import T2SError
from t2s.envs import make_env
from t2s.envs import render_profiles as rp
from t2s.envs.suites import PAPER_SUITES, evaluation_init_states

STEPS = 30
CAMERAS = ("agentview_image", "robot0_eye_in_hand_image")


@pytest.fixture(scope="module", autouse=True)
def mesh_cache(tmp_path_factory):
    """A fresh cache, so these tests also exercise building it."""
    with pytest.MonkeyPatch.context() as mp:
        path = tmp_path_factory.mktemp("t2s-cache")
        mp.setenv("T2S_CACHE_DIR", str(path))
        yield path / "meshes"


def _actions() -> np.ndarray:
    actions = np.random.default_rng(0).uniform(-1, 1, size=(STEPS, 7))
    actions[:, 6] = np.where(np.arange(STEPS) < STEPS // 2, -1.0, 1.0)  # open, then close
    return actions


def _rollout(env, state: np.ndarray) -> tuple[np.ndarray, list[dict]]:
    """Flattened states after each step, and the observations, from `state`."""
    observations = [env.reset_to(state)]
    states = []
    for action in _actions():
        observations.append(env.step(action)[0])
        states.append(env.get_state())
    return np.stack(states), observations


@pytest.fixture(scope="module")
def camera_envs():
    """libero_goal task 0 with both cameras, in both profiles (one process, two contexts)."""
    envs = {p: make_env("libero_goal", 0, cameras=True, render_profile=p) for p in rp.RENDER_PROFILES}
    yield envs
    for env in envs.values():
        env.close()


@pytest.mark.slow
@pytest.mark.parametrize("suite", PAPER_SUITES)
def test_physics_is_bit_identical_across_profiles_without_cameras(suite):
    state = evaluation_init_states(suite, 0)[0]
    runs = {}
    for profile in rp.RENDER_PROFILES:
        with make_env(suite, 0, cameras=False, render_profile=profile) as env:
            runs[profile] = _rollout(env, state)[0]
            model = env.sim.model._model
            if profile == "fast":
                assert rp.visual_face_count(model) < 0.5 * model.nmeshface
    assert np.abs(np.diff(runs["upstream"][[0, -1]], axis=0)).max() > 1e-3  # the robot moved
    assert np.array_equal(runs["upstream"], runs["fast"])


@pytest.mark.slow
def test_physics_and_observations_match_with_cameras(camera_envs):
    state = evaluation_init_states("libero_goal", 0)[1]
    states, observations = {}, {}
    for profile, env in camera_envs.items():
        states[profile], observations[profile] = _rollout(env, state)
    assert np.array_equal(states["upstream"], states["fast"])
    for up, fast in zip(observations["upstream"], observations["fast"]):
        for key in up:
            if key not in CAMERAS:
                assert np.array_equal(up[key], fast[key]), key  # proprioception, object poses


@pytest.mark.slow
def test_fast_images_are_close_to_upstream(camera_envs):
    """A loose bound: it catches black, garbage or misplaced frames, not decimation detail."""
    for i in range(2):
        state = evaluation_init_states("libero_goal", 0)[i]
        frames = {}
        for profile, env in camera_envs.items():
                frames[profile] = env.reset_to(state)
        for key in CAMERAS:
            up, fast = (frames[p][key].astype(np.float64) for p in rp.RENDER_PROFILES)
            assert fast.std() > 10, f"{key}: a flat (black?) frame"
            assert np.abs(up - fast).mean() < 12, key


@pytest.mark.slow
def test_fast_profile_draws_far_fewer_faces_and_keeps_vertices(camera_envs):
    up, fast = (camera_envs[p].sim.model._model for p in rp.RENDER_PROFILES)
    assert rp.visual_face_count(up) == sum(up.mesh_facenum[m] for m in rp.visual_only_meshes(up))
    assert int(up.mesh_facenum.sum()) == up.nmeshface  # upstream: every face LIBERO ships
    assert up.vis.quality.offsamples == 4 and fast.vis.quality.offsamples == 0
    assert rp.visual_face_count(fast) < 0.35 * rp.visual_face_count(up)
    # Code reading vertices (e.g. object extents) sees the same numbers in both profiles;
    # meshes that collide are untouched.
    assert np.array_equal(up.mesh_vert, fast.mesh_vert)
    colliding = sorted(set(range(up.nmesh)) - set(rp.visual_only_meshes(up)))
    for m in colliding:
        a, n = up.mesh_faceadr[m], up.mesh_facenum[m]
        assert fast.mesh_facenum[m] == n and np.array_equal(up.mesh_face[a : a + n], fast.mesh_face[a : a + n])


@pytest.mark.slow
def test_decimated_meshes_are_cached_and_rebuilt_when_corrupt(camera_envs, mesh_cache, monkeypatch):
    original = copy.deepcopy(camera_envs["upstream"].sim.model._model)
    calls = []
    real = rp.simplify_mesh
    monkeypatch.setattr(rp, "simplify_mesh", lambda *a: calls.append(1) or real(*a))

    first = rp.decimate_visual_meshes(copy.deepcopy(original))  # the fast env filled the cache
    assert first and not calls
    assert len(list(mesh_cache.glob("*.npz"))) >= len(first)
    assert not list(mesh_cache.glob("*.tmp*"))

    entry = mesh_cache / f"{rp.MeshData.read(original, first[0]).digest(rp.FAST)}.npz"
    entry.write_bytes(b"not an npz")  # e.g. written by a tool that died mid-write
    model = copy.deepcopy(original)
    assert rp.decimate_visual_meshes(model) == first
    assert len(calls) == 1
    assert rp.Simplified.load(entry) is not None
    assert rp.visual_face_count(model) == rp.visual_face_count(camera_envs["fast"].sim.model._model)


def test_cache_key_depends_on_mesh_and_parameters():
    mesh = rp.MeshData(
        vert=np.eye(3, dtype=np.float32),
        face=np.array([[0, 1, 2]], dtype=np.int32),
        texcoord=None,
        facetexcoord=np.zeros((1, 3), dtype=np.int32),
        normal=np.ones((3, 3), dtype=np.float32),
        normal_capacity=3,
    )
    other = copy.deepcopy(mesh)
    other.vert[0, 0] = 2.0
    assert mesh.digest(rp.FAST) == copy.deepcopy(mesh).digest(rp.FAST)
    assert mesh.digest(rp.FAST) != other.digest(rp.FAST)
    assert mesh.digest(rp.FAST) != mesh.digest(rp.Decimation(keep=0.2))


def test_cache_dir_follows_t2s_cache_dir(monkeypatch, tmp_path):
    monkeypatch.setenv("T2S_CACHE_DIR", str(tmp_path))
    assert rp.mesh_cache_dir() == tmp_path / "meshes"
    monkeypatch.delenv("T2S_CACHE_DIR")
    assert rp.mesh_cache_dir().parts[-3:] == (".cache", "t2s", "meshes")


@pytest.mark.slow
def test_unknown_or_conflicting_profile_is_a_clear_error(camera_envs):
    with pytest.raises(T2SError, match="unknown render profile"):
        rp.check_render_profile("pretty")
    rp.apply_render_profile(camera_envs["fast"].raw, "fast")  # idempotent
    with pytest.raises(T2SError, match="already uses render profile 'fast'"):
        rp.apply_render_profile(camera_envs["fast"].raw, "upstream")


# -- `t2s envs check` ---------------------------------------------------------------------
@pytest.mark.slow
def test_envs_check_reports_backend_renderer_and_speed(cli):
    out = cli("envs", "check", "--suite", "libero_goal", "--steps", "2")
    assert out.returncode == 0, out.stderr
    assert "GL back-end:" in out.stdout and "renderer:" in out.stdout
    assert "libero_goal" in out.stdout and "render profile fast" in out.stdout


def test_envs_check_names_the_fix_when_gl_is_broken(cli, monkeypatch):
    monkeypatch.setenv("MUJOCO_GL", "nonexistent-backend")
    out = cli("envs", "check", "--suite", "libero_goal", "--steps", "1")
    assert out.returncode == 2
    assert "Traceback" not in out.stderr
    assert "cannot create an OpenGL context" in out.stderr
