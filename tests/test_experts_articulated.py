"""Experts for the four libero_goal tasks that are not plain pick-and-place, on the real simulator."""

from __future__ import annotations

import numpy as np
import pytest

from t2s import T2SError
from t2s.envs.experts import make_expert, rollout_expert
from t2s.envs.experts.articulated import articulated_script, find_drawer
from t2s.envs.experts.scene import Scene
from t2s.envs.libero_env import make_env
from t2s.seeding import demo_attempt_seed

#: task id -> the skill its BDDL goal must select (the expert's name starts with it)
ARTICULATED_TASKS = {
    0: "open(wooden_cabinet_1_middle_region)",
    3: "in(akita_black_bowl_1, wooden_cabinet_1_top_region)",
    5: "on(plate_1, main_table_stove_front_region)",
    7: "turnon(flat_stove_1)",
}


@pytest.mark.parametrize("task_id", sorted(ARTICULATED_TASKS))
def test_articulated_expert_succeeds(task_id: int) -> None:
    """Two env-sampled placements per task; LIBERO's own goal check must pass."""
    with make_env("libero_goal", task_id, cameras=False) as env:
        assert make_expert(env).name == ARTICULATED_TASKS[task_id]
        for e in range(2):
            ep = rollout_expert(env, seed=demo_attempt_seed(7, task_id, e), max_steps=500)
            assert ep.success, ep.failure_reason
            assert env.success()
            assert np.all(np.abs(ep.actions) <= 1.0)
            assert ep.actions.shape == (ep.num_steps, 7)


def test_drawer_geometry_is_read_from_the_simulator() -> None:
    """The middle drawer opens towards the robot (+y here) and starts closed."""
    with make_env("libero_goal", 0, cameras=False) as env:
        env.reset(seed=1)
        scene = Scene(env)
        drawer = find_drawer(scene, "wooden_cabinet_1_middle_region")
        np.testing.assert_allclose(drawer.pull_dir, [0.0, 1.0, 0.0], atol=1e-6)
        assert not drawer.opened(scene)
        top = find_drawer(scene, "wooden_cabinet_1_top_region")
        assert top.handle[2] > drawer.handle[2] + 0.05  # the top drawer's handle is higher
        assert find_drawer(scene, "main_table_stove_front_region") is None


def test_goal_without_articulated_skill_is_a_clear_error() -> None:
    """``On bowl plate`` (an object, not a table region) is not for these experts."""
    with make_env("libero_goal", 8, cameras=False) as env, pytest.raises(T2SError, match="needs a skill"):
        articulated_script(Scene(env))
