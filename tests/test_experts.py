"""Scripted experts on the real simulator: they succeed, record consistently, bench reports."""

from __future__ import annotations

import json

import numpy as np
import pytest

from t2s.envs.experts import ARM_DIMS, REVISION, make_expert, rollout_expert, sample_placement, settle
from t2s.envs.experts.pick_place import pick_place_goal
from t2s.envs.experts.scene import Scene
from t2s.envs.libero_env import EnvConfig, make_env
from t2s.seeding import demo_attempt_seed

PICK_PLACE_CASES = [("libero_object", 0), ("libero_spatial", 0), ("libero_goal", 8)]


@pytest.mark.parametrize(("suite", "task_id"), PICK_PLACE_CASES)
def test_pick_place_expert_succeeds(suite: str, task_id: int) -> None:
    with make_env(suite, task_id, cameras=False) as env:
        for e in range(2):
            ep = rollout_expert(env, seed=demo_attempt_seed(7, task_id, e), max_steps=400)
            assert ep.success, ep.failure_reason
            assert env.success()
            assert ep.states.shape == (ep.num_steps, env.get_state().shape[0])
            assert ep.actions.shape == (ep.num_steps, 7)
            assert np.all(np.abs(ep.actions) <= 1.0)
            np.testing.assert_array_equal(ep.states[0], ep.init_state)
            assert {k: v.shape[1] for k, v in ep.proprio.items()} == {
                "joint_states": 7, "gripper_states": 2, "ee_pos": 3, "ee_quat": 4}


def test_carry_clears_the_hand() -> None:
    """The palm overhangs a rim-held bowl by ~6 cm: a carry beside the cabinet goes above it.

    With the arm noise this placement (libero_goal 8, bench seed 0) was grasped on the
    cabinet's side, and the palm jammed on the cabinet's top mid-carry.
    """
    from t2s.envs.experts.pick_place import _hand_floor

    with make_env("libero_goal", 8, cameras=False) as env:
        sample_placement(env, 2018133313)
        scene = Scene(env)
        cabinet_top = scene.footprint("wooden_cabinet_1").top
        bowl, plate = scene.body_pos("akita_black_bowl_1")[:2], scene.body_pos("plate_1")[:2]

        def floor(side: float) -> float:  # hand held by the rim on that side of the bowl
            rim = np.array([0.0, side * 0.05])
            return _hand_floor(scene, "akita_black_bowl_1", bowl + rim, plate + rim)

        assert floor(-1.0) > cabinet_top - 0.05  # cabinet side: above the cabinet
        assert floor(+1.0) < cabinet_top - 0.1  # the other side: only the plate's height
        ep = rollout_expert(env, seed=2018133313, max_steps=400)
        assert ep.success, ep.failure_reason


def test_rollout_is_deterministic_and_settled() -> None:
    """Same seed, same episode whatever ran before; the recorded start is at rest."""
    with make_env("libero_object", 0, cameras=False) as env:
        a = rollout_expert(env, seed=3, max_steps=30)
        rollout_expert(env, seed=4, max_steps=30)
        b = rollout_expert(env, seed=3, max_steps=30)
        np.testing.assert_array_equal(a.init_state, b.init_state)
        np.testing.assert_array_equal(a.actions, b.actions)
        model = env.sim.model
        qvel = a.init_state[1 + model.nq :]
        for name, obj in env.raw.objects_dict.items():
            start, end = model.get_joint_qvel_addr(obj.joints[-1])
            # objects have landed before recording starts
            assert np.abs(qvel[start:end]).max() < 0.05, name


def test_action_noise_perturbs_the_arm_and_records_the_experts_own_actions() -> None:
    """DART demos: the arm executes noisy actions, the labels stay the expert's corrections."""
    with make_env("libero_object", 0, cameras=False) as env:
        clean = rollout_expert(env, seed=3, max_steps=400)
        noisy = rollout_expert(env, seed=3, max_steps=400, action_noise=0.1)
        again = rollout_expert(env, seed=3, max_steps=400, action_noise=0.1)
    assert clean.executed is None
    assert noisy.success, noisy.failure_reason  # the closed-loop expert recovers from the noise
    np.testing.assert_array_equal(noisy.states, again.states)  # the noise is seeded
    np.testing.assert_array_equal(noisy.states[0], clean.states[0])  # same placement
    assert np.abs(noisy.states[20] - clean.states[20]).max() > 1e-3, "the noise was not executed"
    offset = noisy.executed - noisy.actions
    np.testing.assert_array_equal(offset[:, 6], 0.0)  # the gripper command is never perturbed
    unclipped = np.abs(noisy.executed[:, ARM_DIMS]) < 1.0
    assert 0.08 < offset[:, ARM_DIMS][unclipped].std() < 0.12
    # the labels are the expert's smooth servo output, not the executed jitter
    jitter = lambda a: np.abs(np.diff(a[:, ARM_DIMS], axis=0)).mean()  # noqa: E731
    assert jitter(noisy.actions) < 0.5 * jitter(noisy.executed)


def test_unusable_placement_is_detected() -> None:
    """A goal object that ends on the floor, out of reach, makes a placement unusable."""
    with make_env("libero_spatial", 0, cameras=False) as env:
        used, _, usable = sample_placement(env, 4000)
        assert used == 4000 and usable  # a good placement is kept as sampled
        env.reset(seed=4000)
        joint = env.raw.objects_dict["akita_black_bowl_1"].joints[-1]
        env.sim.data.set_joint_qpos(joint, np.array([1.2, 1.2, 0.05, 1.0, 0.0, 0.0, 0.0]))
        env.sim.forward()
        _, usable = settle(env)
        assert not usable


def test_goal_dispatch() -> None:
    """Pick-and-place is read from the goal; drawers and table regions are not."""
    with make_env("libero_goal", 9, cameras=False) as env:
        scene = Scene(env)
        goal = pick_place_goal(scene, scene.goal()[0])
        assert (goal.obj, goal.relation, goal.dest) == ("wine_bottle_1", "on", "wine_rack_1_top_region")
        for pred, expected in (
            (("in", ("akita_black_bowl_1", "wooden_cabinet_1_top_region")), None),
            (("on", ("plate_1", "main_table_stove_front_region")), None),
            (("open", ("wooden_cabinet_1_middle_region",)), None),
        ):
            from t2s.envs.experts.scene import Predicate

            assert pick_place_goal(scene, Predicate(*pred)) is expected
        assert make_expert(env).name.startswith("pick_place(wine_bottle_1")


def test_bench_json_schema(cli, tmp_path) -> None:
    out = tmp_path / "bench.json"
    res = cli("experts", "bench", "--suite", "libero_object", "--tasks", "1",
              "--episodes", "1", "--seed", "5", "--json", str(out))
    assert res.returncode == 0, res.stderr
    report = json.loads(out.read_text())
    assert report["suite"] == "libero_object" and report["seed"] == 5
    assert report["robot_init_noise"] == EnvConfig.robot_init_noise  # the env's default
    assert report["expert_revision"] == REVISION
    (task,) = report["tasks"]
    assert task["task_id"] == 1 and task["episodes"] == 1
    assert task["language"] == "pick up the cream cheese and place it in the basket"
    assert isinstance(task["successes"], int) and isinstance(task["mean_steps"], float)
    assert task["success_rate"] == task["successes"] / task["episodes"]
    assert "cream cheese" in res.stdout


def test_bench_rejects_bad_tasks(cli) -> None:
    res = cli("experts", "bench", "--suite", "libero_object", "--tasks", "42", "--episodes", "1")
    assert res.returncode == 2
    assert "out of range" in res.stderr and "Traceback" not in res.stderr


def test_episode_seeds_are_distinct() -> None:
    seeds = {demo_attempt_seed(0, t, e) for t in range(10) for e in range(50)}
    assert len(seeds) == 500
    assert demo_attempt_seed(0, 1, 2) == demo_attempt_seed(0, 1, 2)
