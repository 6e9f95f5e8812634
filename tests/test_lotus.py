"""LOTUS's skill discovery on synthetic demos whose phases (and so skills) are known."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from conftest import SMALL_SUITE, SMALL_TASK, HashEvaluator
from t2s import T2SError
from t2s.data.features import build_features
from t2s.lifelong.algorithms import algorithm_class
from t2s.lifelong.algorithms.lotus.discovery import DiscoveryConfig, SkillLibrary, initial_nodes, segment_demo
from t2s.lifelong.config import profile
from t2s.lifelong.metrics import compute
from t2s.lifelong.runner import LifelongRun, RunRequest
from t2s.report.report import write_report

DIM = 32


def _phases(rng: np.random.Generator, n: int) -> list[np.ndarray]:
    """``n`` random unit directions: each phase's features point one way."""
    d = rng.normal(size=(n, DIM))
    return list(d / np.linalg.norm(d, axis=1, keepdims=True))


def _demo(rng: np.random.Generator, directions: list[np.ndarray], lengths: list[int]) -> tuple[np.ndarray, list[int]]:
    """Frames along each phase's direction with noise; and the frames where phases change."""
    frames = np.concatenate([np.repeat(d[None], n, 0) for d, n in zip(directions, lengths)])
    frames = frames + 0.01 * rng.normal(size=frames.shape)
    return frames, list(np.cumsum(lengths)[:-1])


def _near(rng: np.random.Generator, direction: np.ndarray, by: float) -> np.ndarray:
    """A unit direction ``by`` away from ``direction`` (a variant of a phase: reaching another object)."""
    d = direction + by * rng.normal(size=DIM) / np.sqrt(DIM)
    return d / np.linalg.norm(d)


def _lengths(rng: np.random.Generator, grid: int = 1) -> list[int]:
    """Phases of similar length (LOTUS's merge cost has a length term that favours even splits);
    ``grid=10`` puts the phase change on a node boundary, so that no segment of a later
    phase starts on a frame of an earlier one (neighbouring segments share that frame)."""
    return [grid * int(v) for v in rng.integers(45 // grid, 60 // grid + 1, size=2)]


def test_initial_nodes_cover_the_demo_sharing_boundary_frames():
    assert initial_nodes(45, 10) == [(0, 10), (10, 20), (20, 30), (30, 44)]  # the last: 10 to 20 frames
    assert initial_nodes(12, 10) == [(0, 11)]
    for frames in range(2, 120):
        nodes = initial_nodes(frames, 10)
        assert nodes[0][0] == 0 and nodes[-1][1] == frames - 1
        assert all(a[1] == b[0] for a, b in zip(nodes, nodes[1:]))


@pytest.mark.parametrize("seed", range(5))
def test_a_two_phase_demo_is_cut_at_its_phase_change(seed: int):
    rng = np.random.default_rng(seed)
    frames, (change,) = _demo(rng, _phases(rng, 2), _lengths(rng))
    (a, b), (c, d) = segment_demo(frames, DiscoveryConfig())
    assert a == 0 and b == c and d == len(frames) - 1
    assert abs(b - change) <= 10  # the nodes' grid is 10 frames


def _library(rng: np.random.Generator, demos: int = 12):
    """A first stage of two tasks (as LOTUS's multitask base): reach one of two objects, then place."""
    reach, place = _phases(rng, 2)
    variants = [_near(rng, reach, 0.3), _near(rng, reach, 0.3)]
    cases = {t: [_demo(rng, [variants[t], place], _lengths(rng, 10)) for _ in range(demos)] for t in range(2)}
    library = SkillLibrary(DiscoveryConfig())
    library.cluster_tasks({t: [f for f, _ in c] for t, c in cases.items()})
    return library, (reach, place), cases


def _labels(library: SkillLibrary, task: int, demo: int) -> list[int]:
    return [lab for s, lab in zip(library.segments, library.labels) if (s.task, s.demo) == (task, demo)]


def test_clustering_finds_the_two_skills_every_demo_shares():
    library, _, cases = _library(np.random.default_rng(0))
    assert library.num_skills == 2
    for task, demos in cases.items():
        for demo, (_, (change,)) in enumerate(demos):
            assert _labels(library, task, demo) == [0, 1]  # labels by first appearance: reach first
            first = next(s for s in library.segments if (s.task, s.demo) == (task, demo))
            assert first.end == change
    info = library.diagnostics()
    assert info["skills"] == 2 and info["segments"] == 2 * 24 and info["mean_segment_length"] > 30
    assert info["tasks"]["1"]["skills"] == [0, 1]


def test_a_new_task_of_known_phases_reuses_their_skills():
    rng = np.random.default_rng(1)
    library, (reach, place), _ = _library(rng)
    demos = [_demo(rng, [_near(rng, reach, 0.1), place], _lengths(rng, 10))[0] for _ in range(20)]
    before = (list(library.segments), list(library.labels))
    library.add_task(2, demos)
    assert (library.segments[:len(before[0])], library.labels[:len(before[1])]) == before  # earlier tasks kept
    assert library.num_skills == 2
    assert np.mean([_labels(library, 2, d) == [0, 1] for d in range(len(demos))]) > 0.8


@pytest.mark.parametrize("demos, skills", [(20, 3), (5, 2)])
def test_a_new_phase_founds_a_skill_unless_too_few_segments_show_it(demos: int, skills: int):
    rng = np.random.default_rng(2)
    library, (reach, place), _ = _library(rng)
    (push,) = _phases(rng, 1)
    cases = [_demo(rng, [push, place], _lengths(rng, 10)) for _ in range(demos)]
    library.add_task(2, [f for f, _ in cases])
    assert library.num_skills == skills  # fewer than min_members = 15 new segments: folded into a known skill
    if skills == 3:  # push is the new skill 2, place the known 1, frame by frame (LOTUS's cuts are not exact)
        truth = [np.where(np.arange(len(f)) < change, 2, 1) for f, (change,) in cases]
        found = [library.skill_of_frames(2, d, len(f)) for d, (f, _) in enumerate(cases)]
        assert np.mean(np.concatenate(found) == np.concatenate(truth)) > 0.9


def test_the_library_round_trips_through_its_state_dict():
    rng = np.random.default_rng(3)
    library, (reach, place), _ = _library(rng)
    again = SkillLibrary(library.config)
    again.load_state_dict(library.state_dict())
    assert again.segments == library.segments and again.labels == library.labels
    demos = [_demo(rng, [_phases(rng, 1)[0], place], _lengths(rng, 10))[0] for _ in range(16)]
    library.add_task(2, demos)
    again.add_task(2, demos)
    assert again.labels == library.labels and again.segments == library.segments


# ------------------------------------------------------------------ the algorithm in a run


def test_a_lotus_run_discovers_skills_trains_the_ones_its_tasks_use_and_reports_them(small_demos, tmp_path):
    build_features(small_demos)
    config = profile("smoke").with_overrides(train={"epochs": 1}, eval={"episodes": 2}, policy={"head": "mse"})
    run = LifelongRun.start(RunRequest(SMALL_SUITE, "lotus", [SMALL_TASK] * 2, small_demos, tmp_path / "run", config),
                            evaluator=HashEvaluator())
    start = {k: v.clone() for k, v in run.algo.policy.state_dict().items() if isinstance(v, torch.Tensor)}
    run.run()
    algo, policy = run.algo, run.algo.policy
    found = run.results.extra["lotus_discovery"]
    assert found["skills"] == algo.library.num_skills == len(policy.skills) >= 1
    assert set(found["tasks"]) == {"0", "1"} and found["mean_segment_length"] > 0
    for t in range(2):  # every frame of every demo belongs to a skill the library knows
        assert set(np.unique(policy.frame_skills[t])) <= set(range(len(policy.skills)))
    assert policy.trained_skills == set(found["tasks"]["1"]["skills"])
    moved = {k for k, v in policy.state_dict().items() if k in start and not torch.equal(v, start[k])}
    assert any(k.startswith("meta.") for k in moved)
    report = write_report([tmp_path / "run"], tmp_path / "report")
    assert "Skill discovery (LOTUS)" in report.read_text()
    assert json.loads((tmp_path / "report" / "report.json").read_text())["runs"][0]["lotus_discovery"] == found


@pytest.mark.parametrize("bad", [{"options": {"k": 0}}, {"options": {"scale": -1.0}}, {"visual": "map"}])
def test_lotus_refuses_settings_it_cannot_run_with_a_clear_error(bad: dict):
    config = profile("smoke").with_overrides(policy={"visual": bad.get("visual", "pooled")})
    with pytest.raises(T2SError, match="lotus"):
        algorithm_class("lotus")(config, 2, **bad.get("options", {}))


def test_lotus_own_protocol_trains_the_base_tasks_together_and_measures_by_stage(small_demos, tmp_path):
    build_features(small_demos)
    config = profile("smoke").with_overrides(train={"epochs": 1}, eval={"episodes": 4}, policy={"head": "mse"})
    request = RunRequest(SMALL_SUITE, "lotus", [SMALL_TASK] * 3, small_demos, tmp_path / "run", config,
                         algo_options={"protocol": "lotus", "base_tasks": 2})
    results = LifelongRun.start(request, evaluator=HashEvaluator()).run()
    assert results.stages == [[0, 1], [2]] and not results.joint
    r = results.matrix()
    assert r[0] == [None] * 3 and all(v is not None for v in r[1][:2] + r[2])  # the base stage is one row
    stages = results.stage_matrix()
    assert stages == [[(r[1][0] + r[1][1]) / 2, None], [(r[2][0] + r[2][1]) / 2, r[2][2]]]
    assert results.metrics("final") == compute(stages, None, "final")
    with pytest.raises(T2SError, match="several tasks together"):
        results.metrics("epoch1")
    assert set(results.extra["lotus_discovery"]["tasks"]) == {"0", "1", "2"}
    report = write_report([tmp_path / "run"], tmp_path / "report").read_text()
    assert "lotus (base_tasks=2, protocol=lotus)" in report and "| 1–2 |" in report  # the base stage is one row
    assert "They are over stages: tasks 1–2 count as one, the mean of its tasks." in report
