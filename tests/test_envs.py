"""Task listing, environment creation, the image convention and reset determinism."""

from __future__ import annotations

import numpy as np
import pytest

from t2s import T2SError
from t2s.envs import make_env
from t2s.envs.suites import PAPER_SUITES, available_suites, evaluation_init_states, get_task, list_tasks, parse_task_ids

PROPRIO_SHAPES = {"robot0_joint_pos": (7,), "robot0_gripper_qpos": (2,), "robot0_eef_pos": (3,),
                  "robot0_eef_quat": (4,)}


def test_paper_suites_have_ten_tasks_with_instructions():
    assert set(PAPER_SUITES) <= set(available_suites())
    for suite in PAPER_SUITES:
        tasks = list_tasks(suite)
        assert [t.task_id for t in tasks] == list(range(10))
        assert all(t.language and t.bddl_file.endswith(".bddl") for t in tasks)
    assert get_task("libero_goal", 8).language == "put the bowl on the plate"
    assert get_task("libero_goal", 7).language == "turn on the stove"


def test_bad_suite_and_task_ids_are_clear_errors():
    with pytest.raises(T2SError, match="unknown suite"):
        list_tasks("libero_nope")
    with pytest.raises(T2SError, match="out of range"):
        get_task("libero_goal", 10)
    with pytest.raises(T2SError, match="cannot read task list"):
        parse_task_ids("libero_goal", "a,b")
    assert parse_task_ids("libero_goal", "0,3-5") == [0, 3, 4, 5]


def test_tasks_cli_lists_and_refuses_unknown_suite(cli):
    ok = cli("tasks", "--suite", "libero_goal")
    assert ok.returncode == 0, ok.stderr
    assert "put the bowl on the plate" in ok.stdout
    bad = cli("tasks", "--suite", "libero_nope")
    assert bad.returncode == 2
    assert "unknown suite" in bad.stderr and "Traceback" not in bad.stderr


@pytest.mark.parametrize("suite", PAPER_SUITES)
def test_env_without_cameras_steps_and_reports_proprio(suite):
    with make_env(suite, 0, cameras=False, render_profile="upstream") as env:
        obs = env.reset(seed=0)
        assert "agentview_image" not in obs
        for key, shape in PROPRIO_SHAPES.items():
            assert obs[key].shape == shape
        obs, reward, done, info = env.step(np.zeros(7))
        assert np.isfinite(obs["robot0_eef_pos"]).all()
        assert not env.success()


def test_episodes_end_when_t2s_says_not_at_robosuites_horizon():
    """An episode capped above robosuite's 1000-step horizon (eval.max_steps=1200) must run on."""
    with make_env("libero_goal", 5, cameras=False, render_profile="upstream") as env:
        env.reset(seed=0)
        env.raw.horizon = 3  # robosuite's own limit, shrunk so the test steps past it quickly
        for _ in range(6):
            obs, _, done, _ = env.step(np.zeros(7))
        assert np.isfinite(obs["robot0_eef_pos"]).all()
        env.reset(seed=0)  # the next episode starts afresh
        env.step(np.zeros(7))


@pytest.fixture(scope="module")
def camera_env():
    env = make_env("libero_object", 0, cameras=True, image_size=64, render_profile="upstream")
    yield env
    env.close()


@pytest.mark.parametrize("suite", PAPER_SUITES)
def test_env_with_cameras_renders_both_views(suite, camera_env):
    env = camera_env if suite == "libero_object" else make_env(suite, 0, image_size=64, render_profile="upstream")
    try:
        obs = env.reset(seed=0)
        obs, *_ = env.step(np.zeros(7))
        for key in ("agentview_image", "robot0_eye_in_hand_image"):
            assert obs[key].shape == (64, 64, 3) and obs[key].dtype == np.uint8
            assert obs[key].std() > 5, f"{key} looks blank"
    finally:
        if env is not camera_env:
            env.close()


def _paint_body(env, body_name: str, rgba=(1.0, 0.0, 1.0, 1.0)) -> None:
    model = env.sim.model._model
    body_id = env.sim.model.body_name2id(body_name)
    for geom_id in np.flatnonzero(model.geom_bodyid == body_id):
        model.geom_matid[geom_id] = -1
        model.geom_rgba[geom_id] = rgba


def test_images_are_upright(camera_env):
    """A magenta object appears where the camera projection says it is, not mirrored.

    The object projected farthest from the image's middle row is painted, so that an
    upside-down image would put it far from where it belongs.
    """
    from robosuite.utils.camera_utils import get_camera_transform_matrix, project_points_from_world_to_camera

    env, size = camera_env, 64
    env.reset(seed=0)
    world_to_pixel = get_camera_transform_matrix(env.sim, "agentview", size, size)

    def projected_row(body_name: str) -> float:
        pos = env.sim.data.body_xpos[env.sim.model.body_name2id(body_name)]
        return float(project_points_from_world_to_camera(pos[None], world_to_pixel, size, size)[0, 0])

    bodies = [obj.root_body for obj in env.raw.objects_dict.values()]
    body_name = max(bodies, key=lambda b: abs(projected_row(b) - (size - 1) / 2))
    row_expected = projected_row(body_name)
    _paint_body(env, body_name)
    image = env.set_state(env.get_state())["agentview_image"].astype(int)
    r, g, b = image[..., 0], image[..., 1], image[..., 2]
    mask = (r > 80) & (b > 80) & (g < 0.4 * np.minimum(r, b))
    assert mask.sum() > 3, "painted object not visible"
    row_seen = np.argwhere(mask)[:, 0].mean()
    assert abs(row_seen - row_expected) < 6, (row_seen, row_expected)
    assert abs((size - 1 - row_seen) - row_expected) > 10, "image is flipped"


def test_reset_to_same_state_gives_identical_observations(camera_env):
    env = camera_env
    env.reset(seed=3)
    init = env.get_state()
    first = env.reset_to(init)
    for _ in range(5):
        env.step(np.array([0.5, 0.0, -0.3, 0.0, 0.0, 0.0, 1.0]))
    second = env.reset_to(init)
    assert first.keys() == second.keys()
    for key in first:
        assert np.array_equal(first[key], second[key]), key


def test_seeded_resets_sample_the_same_placement(camera_env):
    env = camera_env
    env.reset(seed=11)
    a = env.get_state()
    env.reset(seed=12)
    b = env.get_state()
    env.reset(seed=11)
    assert np.array_equal(a, env.get_state())
    assert not np.array_equal(a, b)


def test_state_from_another_task_is_refused(camera_env):
    with pytest.raises(T2SError, match="another task"):
        camera_env.set_state(np.zeros(3))


def test_two_envs_in_one_process_render_independently(camera_env):
    """robosuite renders into the current GL context; a second env must not corrupt the first."""
    env = camera_env
    env.reset(seed=5)
    state = env.get_state()
    before = env.set_state(state)["agentview_image"].copy()
    other = make_env("libero_object", 1, image_size=64, render_profile="upstream")
    other_state = evaluation_init_states("libero_object", 1)[0]
    fresh = other.set_state(other_state)["agentview_image"].copy()  # no reset yet: no site markers
    assert np.array_equal(fresh, other.reset_to(other_state)["agentview_image"])
    assert np.array_equal(before, env.set_state(state)["agentview_image"])
    other.close()
    assert np.array_equal(before, env.set_state(state)["agentview_image"])


def test_fixture_layout_follows_the_reset_seed():
    """libero_goal places its cabinet, stove and rack at reset, outside the MuJoCo state."""
    with make_env("libero_goal", 0, image_size=64, render_profile="fast") as env:
        state = evaluation_init_states("libero_goal", 0)[0]
        first = env.reset_to(state, seed=1)
        layout = env.fixture_layout()
        env.reset_to(state, seed=2)
        assert not np.array_equal(layout, env.fixture_layout())
        again = env.reset_to(state, seed=1)
        assert np.array_equal(layout, env.fixture_layout())
        for key in first:
            assert np.array_equal(first[key], again[key]), key
