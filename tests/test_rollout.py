"""Parallel evaluation: real env workers, deterministic episodes, crashes recorded and survived."""

from __future__ import annotations

import os
import signal
import time

import numpy as np
import pytest

from conftest import SMALL_SIZE, SMALL_SUITE, SMALL_TASK
from t2s import T2SError
from t2s.envs.libero_env import make_env
from t2s.envs.rollout import SETTLE_ACTION, SETTLE_STEPS, EnvPool, EnvSpec, PolicyActor, eval_seed
from t2s.envs.step_timing import StepTimer
from t2s.envs.suites import evaluation_init_states
from t2s.models.encoders import VisionEncoder

SPEC = EnvSpec(SMALL_SUITE, SMALL_TASK, image_size=SMALL_SIZE)


class Recorder:
    """Fixed small actions; records what each episode saw (its first observation, step count)."""

    def __init__(self, on_step=None) -> None:
        self.first: dict[int, dict[str, np.ndarray]] = {}  # episode number (in start order) -> obs
        self.pending: set[int] = set()
        self.calls = 0
        self.on_step = on_step

    def start(self, slot: int, seed: int) -> None:
        self.pending.add(slot)

    def act(self, slots, obs):
        self.calls += 1
        if self.on_step:
            self.on_step(self.calls)
        for slot, o in zip(slots, obs):
            if slot in self.pending:
                self.first[len(self.first)] = o
                self.pending.discard(slot)
        return np.tile([0.3, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0], (len(slots), 1))


@pytest.fixture(scope="module")
def pool():
    with EnvPool(SPEC, workers=2) as p:
        yield p


def test_episodes_start_from_their_init_state_and_seed_like_a_direct_env(pool):
    states = evaluation_init_states(SMALL_SUITE, SMALL_TASK)
    recorder = Recorder()
    results = pool.evaluate(recorder, states, [0, 1, 2], max_steps=4, seed=7)
    assert [r.episode for r in results] == [0, 1, 2]
    assert all(r.steps == 4 and not r.success and r.failure == "timeout" for r in results)
    assert [r.seed for r in results] == [eval_seed(7, SMALL_TASK, e) for e in range(3)]
    with make_env(SMALL_SUITE, SMALL_TASK, image_size=SMALL_SIZE) as env:
        env.reset_to(states[0], seed=eval_seed(7, SMALL_TASK, 0))
        for _ in range(SETTLE_STEPS):
            obs, *_ = env.step(SETTLE_ACTION)
    np.testing.assert_array_equal(recorder.first[0]["agentview_rgb"], obs["agentview_image"])
    np.testing.assert_array_equal(recorder.first[0]["joint_states"], obs["robot0_joint_pos"])


def test_same_seed_same_episodes(pool):
    states = evaluation_init_states(SMALL_SUITE, SMALL_TASK)
    runs = [Recorder(), Recorder()]
    for recorder in runs:
        pool.evaluate(recorder, states, [3, 4], max_steps=3, seed=1)
    for k in runs[0].first:
        np.testing.assert_array_equal(runs[0].first[k]["eye_in_hand_rgb"], runs[1].first[k]["eye_in_hand_rgb"])


def test_a_dead_worker_fails_its_episode_and_evaluation_goes_on(pool):
    states = evaluation_init_states(SMALL_SUITE, SMALL_TASK)

    def kill_first_worker(call: int) -> None:
        if call == 2:
            os.kill(pool.workers[0].process.pid, signal.SIGKILL)

    results = pool.evaluate(Recorder(on_step=kill_first_worker), states, [0, 1, 2], max_steps=4, seed=0)
    assert [r.episode for r in results] == [0, 1, 2]
    dead = [r for r in results if "died" in r.failure]
    assert len(dead) == 1 and dead[0].episode == 0 and not dead[0].success
    assert all(r.failure == "timeout" and r.steps == 4 for r in results if r is not dead[0])
    assert pool.workers[0].process.is_alive(), "the dead worker was not restarted"


def test_workers_send_the_features_of_the_images_they_send():
    states = evaluation_init_states(SMALL_SUITE, SMALL_TASK)
    recorder = Recorder()
    with EnvPool(EnvSpec(SMALL_SUITE, SMALL_TASK, image_size=SMALL_SIZE, vision="pooled"), workers=1) as pool:
        pool.evaluate(recorder, states, [0], max_steps=2, seed=0)
    obs = recorder.first[0]
    vision = VisionEncoder(form="pooled", image_size=SMALL_SIZE, threads=1)
    direct = vision.encode(np.stack([obs["agentview_rgb"], obs["eye_in_hand_rgb"]]))
    assert obs["features"].shape == (2, *vision.output_shape)
    np.testing.assert_allclose(obs["features"], direct, rtol=1e-3, atol=1e-3)  # fp16, as the cache


def test_without_images_a_step_sends_the_same_features_and_no_frames():
    states = evaluation_init_states(SMALL_SUITE, SMALL_TASK)
    seen = {}
    for images in (True, False):
        recorder = Recorder()
        spec = EnvSpec(SMALL_SUITE, SMALL_TASK, image_size=SMALL_SIZE, vision="pooled", images=images)
        with EnvPool(spec, workers=1) as pool:
            pool.evaluate(recorder, states, [0], max_steps=2, seed=0)
        seen[images] = recorder.first[0]
    assert "agentview_rgb" in seen[True] and not {"agentview_rgb", "eye_in_hand_rgb"} & set(seen[False])
    np.testing.assert_array_equal(seen[False]["features"], seen[True]["features"])
    np.testing.assert_array_equal(seen[False]["joint_states"], seen[True]["joint_states"])
    with pytest.raises(T2SError, match="needs vision"):
        EnvSpec(SMALL_SUITE, SMALL_TASK, images=False)


def test_step_timer_charges_every_part_and_changes_no_result():
    """Profiling wraps the simulator's calls; the states it steps through are the same."""
    state = evaluation_init_states(SMALL_SUITE, SMALL_TASK)[0]
    action = np.array([0.3, 0.0, 0.1, 0.0, 0.0, 0.0, -1.0])
    trajectories = []
    for profiled in (False, True):
        with make_env(SMALL_SUITE, SMALL_TASK, image_size=SMALL_SIZE) as env:
            timer = StepTimer(env) if profiled else None
            env.reset_to(state, seed=0)
            states = []
            for _ in range(3):
                env.step(action)
                states.append(env.get_state())
            trajectories.append(np.stack(states))
    assert np.array_equal(*trajectories)
    seconds = timer.take()
    parts = {"physics", "controller", "observables", "render agentview", "render robot0_eye_in_hand", "env other"}
    assert parts <= set(seconds) and all(seconds[p] > 0 for p in parts), seconds
    assert timer.take() == {}, "take() starts counting afresh"


def test_profiled_evaluation_breaks_each_step_into_parts_that_sum_to_its_time():
    spec = EnvSpec(SMALL_SUITE, SMALL_TASK, image_size=SMALL_SIZE, vision="pooled", profile=True)
    states = evaluation_init_states(SMALL_SUITE, SMALL_TASK)
    with EnvPool(spec, workers=1) as pool:
        start = time.perf_counter()
        results = pool.evaluate(Recorder(), states, [0], max_steps=4, seed=0)
        wall_ms = 1000 * (time.perf_counter() - start) / results[0].steps
        breakdown = pool.step_breakdown()
    expected = {"physics", "render agentview", "encode agentview_rgb", "encode eye_in_hand_rgb", "policy",
                "ipc + waiting", "episode resets"}
    assert expected <= set(breakdown) and all(ms >= 0 for ms in breakdown.values()), breakdown
    assert 0.5 * wall_ms < sum(breakdown.values()) <= wall_ms


def test_policy_actor_acts_only_inside_its_context():
    import torch

    from t2s.models import PolicyConfig, T2SPolicy

    policy = T2SPolicy(PolicyConfig.profile("test"), num_tasks=1)
    policy.add_task(0, torch.nn.functional.normalize(torch.randn(384), dim=0))
    obs = {"features": np.zeros((2, policy.config.visual_dim), np.float32), "joint_states": np.zeros(7),
           "gripper_states": np.zeros(2)}
    actor = PolicyActor(policy, 0, np.zeros(384, np.float32))
    actor.start(0, seed=0)
    with pytest.raises(T2SError, match="inside its context"):
        actor.act([0], [obs])
    with actor:
        assert actor.act([0], [obs]).shape == (1, 7)
    assert policy.training, "leaving the context gives the policy its mode back"


def test_episodes_do_not_depend_on_the_number_of_workers():
    """Each env is acted on alone, sampling from its episode's own stream: 1 and 2 workers
    (different timing, different neighbours) give the same frames and results."""
    import torch

    from t2s.models import PolicyConfig, T2SPolicy

    torch.manual_seed(0)
    policy = T2SPolicy(PolicyConfig.profile("test"), num_tasks=1)  # a GMM head: actions are sampled
    policy.add_task(0, torch.nn.functional.normalize(torch.randn(384), dim=0))
    states = evaluation_init_states(SMALL_SUITE, SMALL_TASK)
    spec = EnvSpec(SMALL_SUITE, SMALL_TASK, image_size=SMALL_SIZE, vision="pooled")
    runs = []
    for workers in (1, 2):
        frames: dict[int, list[np.ndarray]] = {}
        with EnvPool(spec, workers) as pool, PolicyActor(policy, 0, np.zeros(384, np.float32), seed=3) as actor:
            results = pool.evaluate(actor, states, [0, 1, 2], max_steps=5, seed=0,
                                    on_frame=lambda ep, obs, frames=frames: frames.setdefault(ep, []).append(
                                        obs["joint_states"]))
        runs.append((results, frames))
    (one, frames_one), (two, frames_two) = runs
    assert one == two and sorted(frames_one) == [0, 1, 2]
    for episode, trajectory in frames_one.items():
        assert len(trajectory) == 6  # the reset's observation and one per step
        assert np.array_equal(np.stack(trajectory), np.stack(frames_two[episode])), episode
    assert not np.array_equal(frames_one[0][-1], frames_one[0][0]), "the policy's actions moved the arm"
