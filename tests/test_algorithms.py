"""The contract every registered algorithm keeps, checked through a real ``LifelongRun``.

The simulator is replaced by a stand-in evaluator whose episodes are bits of a hash of what
the policy outputs for the task, so an evaluation changes exactly when the policy does.
Without rollouts every algorithm runs three tasks in seconds; an algorithm that registers
itself gets these tests for free.
"""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import SMALL_SUITE, SMALL_TASK, HashEvaluator, Interrupted
from t2s import T2SError
from t2s.data.dataset import WindowDataset
from t2s.data.features import build_features
from t2s.lifelong.algorithms import ALGORITHMS, algorithm_class
from t2s.lifelong.algorithms.m2distill import M2Distill
from t2s.lifelong.config import profile
from t2s.lifelong.results import RunResults
from t2s.lifelong.runner import (
    Events,
    LifelongRun,
    RunRequest,
    checkpoint_path,
    partial_path,
    request_differences,
    saved_progress,
)
from t2s.lifelong.trainer import train_task
from t2s.models.heads import GMMHead
from t2s.seeding import stream_rng, stream_seed

TASKS = [SMALL_TASK] * 3  # the same demos learnt three times: three tasks' worth of protocol
EPISODES = 4


@pytest.fixture(scope="module")
def data(small_demos: Path) -> Path:
    build_features(small_demos)
    return small_demos


def _request(data: Path, out: Path, algo: str) -> RunRequest:
    # Input noise and dropout on, as the laptop profile trains: a step draws from torch's generator too.
    config = profile("smoke").with_overrides(train={"epochs": 2, "feature_noise": 0.1, "proprio_noise": 0.1},
                                             eval={"episodes": EPISODES, "every": 1},
                                             policy={"head": "mse", "dropout": 0.1})
    return RunRequest(SMALL_SUITE, algo, TASKS, data, out, config)


def _run(data: Path, out: Path, algo: str, evaluator: HashEvaluator | None = None) -> LifelongRun:
    run = LifelongRun.start(_request(data, out, algo), evaluator=evaluator or HashEvaluator())
    run.run()
    return run


def _outcomes(results: RunResults) -> list[tuple]:
    return [(e.after_task, e.epoch, e.task, e.successes, e.episode_results, e.reused_from) for e in results.evaluations]


def _tensors(state) -> dict[str, torch.Tensor]:
    """Every tensor in a (nested) state dict, by its path."""
    if isinstance(state, torch.Tensor):
        return {"": state}
    if isinstance(state, dict):
        return {f"{k}/{path}": t for k, v in state.items() for path, t in _tensors(v).items()}
    return {}


def _same_state(a, b) -> bool:
    ta, tb = _tensors(a), _tensors(b)
    return ta.keys() == tb.keys() and all(torch.equal(ta[k], tb[k]) for k in ta)


@pytest.fixture(scope="module")
def whole_runs(data: Path, tmp_path_factory) -> dict[str, LifelongRun]:
    """Each algorithm's uninterrupted run, made once."""
    return {algo: _run(data, tmp_path_factory.mktemp(algo) / "whole", algo) for algo in sorted(ALGORITHMS)}


@pytest.mark.parametrize("algo", sorted(ALGORITHMS))
def test_a_run_cut_at_any_evaluation_resumes_to_the_uninterrupted_run(data: Path, tmp_path: Path, whole_runs,
                                                                      algo: str):
    whole = whole_runs[algo]
    rolled = whole.evaluator.calls
    assert rolled >= 2
    for cut in sorted({1, rolled // 2 + 1, rolled}):  # inside a task's epochs, mid-run, the very last row
        out = tmp_path / f"cut{cut}"
        with pytest.raises(Interrupted):
            _run(data, out, algo, HashEvaluator(fail_at=cut))
        resumed = LifelongRun.open(out, evaluator=HashEvaluator()).run()
        assert resumed.matrix() == whole.results.matrix(), f"cut at rollout {cut}"
        assert _outcomes(resumed) == _outcomes(whole.results)
        last = len(whole.results.task_ids) - 1
        assert _same_state(torch.load(checkpoint_path(out, last), weights_only=False),
                           torch.load(checkpoint_path(whole.out, last), weights_only=False))


def _cut_inside_the_last_stage(data: Path, out: Path, algo: str) -> LifelongRun:
    """A run stopped at its last stage's epoch 2 as a kill would stop it: epoch 1's progress
    saved (the smoke profile saves after every epoch), epoch 2 trained but not saved."""
    whole_plan = algorithm_class(algo)(_request(data, out, algo).config, len(TASKS)).plan(len(TASKS))
    last = len(whole_plan) - 1

    def cut(stage: int, stats) -> None:
        if stage == last and stats.epoch == 2:
            raise Interrupted

    with pytest.raises(Interrupted):
        LifelongRun.start(_request(data, out, algo), Events(epoch_done=cut), evaluator=HashEvaluator()).run()
    assert partial_path(out, whole_plan[last].row).is_file()
    return LifelongRun.open(out, evaluator=HashEvaluator())


def _losses(results: RunResults) -> list[list[float]]:
    return [[epoch["loss"] for epoch in task] for task in results.train]


@pytest.mark.parametrize("algo", sorted(ALGORITHMS))
def test_a_task_cut_short_inside_its_epochs_goes_on_from_its_last_saved_epoch_as_if_never_stopped(
        data: Path, tmp_path: Path, whole_runs, algo: str):
    whole, out = whole_runs[algo], tmp_path / "cut"
    run = _cut_inside_the_last_stage(data, out, algo)
    last = len(run.plan) - 1
    k, progress = saved_progress(out, len(TASKS))  # what `t2s sweep status` shows of it
    assert (k, progress.last_epoch, len(progress.epochs)) == (run.plan[last].row, 1, 1)
    trained: list[tuple[int, int]] = []
    run.events = Events(epoch_done=lambda stage, stats: trained.append((stage, stats.epoch)))
    resumed = run.run()
    assert trained[0] == (last, 2)  # epoch 1 was not trained again (PackNet's retraining epochs follow)
    assert _losses(resumed) == _losses(whole.results)  # every step as the uninterrupted run took it
    assert _outcomes(resumed) == _outcomes(whole.results)
    k = run.plan[last].row
    assert _same_state(torch.load(checkpoint_path(out, k), weights_only=False),
                       torch.load(checkpoint_path(whole.out, k), weights_only=False))
    assert not partial_path(out, k).exists()


def test_an_unreadable_saved_epoch_is_set_aside_and_its_task_trains_again_from_its_start(
        data: Path, tmp_path: Path, whole_runs):
    whole, out = whole_runs["er"], tmp_path / "cut"
    _cut_inside_the_last_stage(data, out, "er")
    partial_path(out, len(TASKS) - 1).write_bytes(b"cut off mid-write")
    warnings: list[str] = []
    run = LifelongRun.open(out, Events(warned=warnings.append), evaluator=HashEvaluator())
    resumed = run.run()
    assert any("trains again from its start" in w for w in warnings), warnings
    assert _losses(resumed) == _losses(whole.results)
    assert _outcomes(resumed) == _outcomes(whole.results)


def test_evaluating_a_run_cut_short_inside_a_task_leaves_that_task_s_saved_epoch_alone(
        data: Path, tmp_path: Path, whole_runs):
    """`t2s eval` rolls out the last trained stage: the next stage's saved epoch is neither
    read (no warning for one that cannot be) nor set aside, so the run still goes on from it."""
    out = tmp_path / "cut"
    _cut_inside_the_last_stage(data, out, "er")
    saved = partial_path(out, len(TASKS) - 1)
    saved.write_bytes(b"cut off mid-write")
    warnings: list[str] = []
    run = LifelongRun.open(out, Events(warned=warnings.append), evaluator=HashEvaluator())
    episodes, _ = run.roll_out(0, episodes=1)
    assert len(episodes) == 1 and warnings == []
    assert saved.read_bytes() == b"cut off mid-write"


@pytest.mark.parametrize("algo", sorted(ALGORITHMS))
def test_the_state_dict_round_trip_gives_the_same_policy_for_every_task(whole_runs, tmp_path: Path, algo: str):
    run = whole_runs[algo]
    torch.save(run.algo.state_dict(), tmp_path / "state.pt")
    again = algorithm_class(algo)(run.config, len(TASKS))
    again.load_state_dict(torch.load(tmp_path / "state.pt", weights_only=False))
    assert _same_state(again.state_dict(), run.algo.state_dict())
    assert [again.fingerprint(j) for j in range(len(TASKS))] == [run.algo.fingerprint(j) for j in range(len(TASKS))]


@pytest.mark.parametrize("algo", sorted(ALGORITHMS))
def test_a_run_is_asked_for_again_only_by_the_settings_its_policy_reads(whole_runs, algo: str):
    """What a sweep checks before it reuses a stored run: T2S's pool settings make another
    T2S run, but no other algorithm's policy reads them."""
    run = whole_runs[algo]
    r = run.results

    def request(config) -> RunRequest:
        return RunRequest(r.suite, r.algo, r.task_ids, Path(r.data), run.out, config, dict(r.algo_options))

    assert request_differences(request(run.config), r) == []
    pools = run.config.with_overrides(policy={"key_std": 0.5, "mu": 0.25})
    expected = ["policy.mu: 0.25 → 0.9", "policy.key_std: 0.5 → 0.1"] if algo == "t2s" else []
    assert request_differences(request(pools), r) == expected
    assert request_differences(request(run.config.with_overrides(train={"epochs": 9})), r)[0].startswith("train.epochs")


@pytest.mark.parametrize("algo", sorted(ALGORITHMS))
def test_evaluating_a_task_leaves_the_weights_as_they_were(whole_runs, algo: str):
    run = whole_runs[algo]
    before = {k: v.clone() for k, v in _tensors(run.algo.state_dict()).items()}
    for j in range(len(TASKS)):
        with run.algo.evaluating(j):
            pass
        run.algo.fingerprint(j)
    assert _same_state(before, _tensors(run.algo.state_dict()))


@pytest.mark.parametrize("algo", sorted(ALGORITHMS))
def test_the_step_loss_is_finite_and_the_run_records_its_cost(whole_runs, algo: str):
    run = whole_runs[algo]
    last = len(TASKS) - 1  # a task the policy has (T2S adds a task's tokens when it starts)
    value = run.algo.step_loss(last)(_a_batch(run, last))
    assert value.dim() == 0 and torch.isfinite(value)
    results = run.results
    assert len(results.train) == len(run.plan)
    assert all(epoch["seconds"] > 0 and epoch["samples"] > 0 for stage in results.train for epoch in stage)
    # Every task is in the last row: lifelong algorithms' matrices are full, multitask's one row.
    assert 0.0 <= results.final_success() <= 1.0 and results.joint == (len(run.plan) == 1)


def test_an_option_that_sets_a_config_field_is_in_the_stored_config(data: Path, tmp_path: Path):
    from dataclasses import replace

    from t2s import T2SError

    request = replace(_request(data, tmp_path / "run", "t2s"), task_ids=[SMALL_TASK], algo_options={"mu": 0.5})
    run = LifelongRun.start(request, evaluator=HashEvaluator())
    run.run()
    stored = RunResults.load(tmp_path / "run")
    assert stored.config["policy"]["mu"] == 0.5 == run.algo.policy.config.mu and stored.algo_options == {"mu": 0.5}
    again = LifelongRun.start_or_continue(request)  # the same request continues it (nothing left to do)
    assert again.results.finished_tasks == 1
    with pytest.raises(T2SError, match=r"algo options: \{'mu': 0.9\} → \{'mu': 0.5\}.*policy.mu: 0.9 → 0.5"):
        LifelongRun.start_or_continue(replace(request, algo_options={"mu": 0.9}))


def test_a_run_records_every_option_and_a_later_default_cannot_move_it(data: Path, tmp_path: Path,
                                                                        monkeypatch: pytest.MonkeyPatch):
    """The options a run ran with, defaults filled in, are in its results: a t2s whose default
    changed since still resumes the run as it began, and a sweep asking for it again is told."""
    from t2s import T2SError

    request = replace(_request(data, tmp_path / "run", "t2s"), task_ids=[SMALL_TASK])
    LifelongRun.start(request, evaluator=HashEvaluator()).results.save(tmp_path / "run")  # nothing trained yet
    stored = RunResults.load(tmp_path / "run")
    assert stored.algo_options == {} and stored.algo_settings == {"mu": None, "guidance": None, "naive_tokens": False}
    monkeypatch.setitem(algorithm_class("t2s").option_defaults, "naive_tokens", True)
    assert LifelongRun.open(tmp_path / "run").algo.options["naive_tokens"] is False
    with pytest.raises(T2SError, match=r"algo settings .*'naive_tokens': True.* → .*'naive_tokens': False"):
        LifelongRun.start_or_continue(request)


# -- the baselines as LIBERO's (libero/lifelong/algos/er.py, ewc.py, packnet.py) ----------


def _short_run(data: Path, out: Path, algo: str, tasks: int = 2, options: dict | None = None,
               events: Events | None = None, **sections: dict) -> LifelongRun:
    """A run of the first ``tasks`` tasks with these algorithm options and config overrides."""
    req = _request(data, out, algo)
    config = req.config.with_overrides(**sections) if sections else req.config
    req = replace(req, task_ids=TASKS[:tasks], algo_options=options or {}, config=config)
    run = LifelongRun.start(req, events, evaluator=HashEvaluator())
    run.run()
    return run


def _windows(run: LifelongRun, k: int) -> WindowDataset:
    """Task k's training windows, as the run builds them."""
    return WindowDataset({k: run.features[k]}, run.config.policy.history, run.config.policy.chunk)


def _a_batch(run: LifelongRun, k: int) -> dict[str, torch.Tensor]:
    """A training batch of task k's windows."""
    return next(_windows(run, k).batches(run.config.train.batch_size, np.random.default_rng(0)))


def _distillation(algo: M2Distill, batch: dict[str, torch.Tensor], k: int) -> torch.Tensor:
    """The distillation terms on ``batch``, the student's forward run here."""
    return algo.distillation(batch, algo.policy(batch, k, latents=True), k)


def test_ewc_penalty_is_lambda_times_the_fisher_weighted_squared_distance_without_a_half(data: Path,
                                                                                         tmp_path: Path):
    run = _short_run(data, tmp_path / "run", "ewc")
    algo = run.algo
    generator = torch.Generator().manual_seed(0)
    with torch.no_grad():  # away from the anchor, where the penalty is zero
        for p in algo.policy.parameters():
            p.add_(0.01 * torch.randn(p.shape, generator=generator))
    params = dict(algo.policy.named_parameters())
    assert set(algo.fisher) == set(algo.anchor) == set(params)
    by_hand = sum(float((algo.fisher[n].double() * (params[n].detach().double() - algo.anchor[n].double()) ** 2).sum())
                  for n in algo.fisher)
    assert by_hand > 0
    term = algo.extra_loss(len(run.results.task_ids))
    assert float(term(_a_batch(run, 0)).detach()) == pytest.approx(algo.options["lam"] * by_hand, rel=1e-4)
    assert algo.options["lam"] == 5e4 and algo.options["gamma"] == 0.9 and "fisher_batches" not in algo.options


def test_ewc_fisher_is_one_full_pass_over_the_task_folded_online(data: Path, tmp_path: Path):
    # chunks of 2 actions: the likelihood scale counts one action's 7 entries, not the chunk's 14
    run = _short_run(data, tmp_path / "run", "ewc", policy={"chunk": 2, "dropout": 0.0},
                     train={"feature_noise": 0.0, "proprio_noise": 0.0})
    config = run.config

    def full_pass(k: int) -> tuple[dict[str, torch.Tensor], dict]:
        """Task k's Fisher recomputed from its checkpoint: every window once, in the seeded order."""
        state = torch.load(checkpoint_path(run.out, k), weights_only=False)
        algo = algorithm_class("ewc")(config, len(run.results.task_ids))
        algo.load_state_dict(state)
        policy, windows = algo.policy, _windows(run, k)
        params = dict(policy.named_parameters())
        total = {n: torch.zeros_like(p) for n, p in params.items()}
        rng = stream_rng(config.seed, "ewc.fisher", k)
        batches = seen = 0
        losses = 0.0
        policy.train()
        torch.manual_seed(stream_seed(config.seed, "ewc.fisher", k))  # no noise or dropout in this run: no draws
        for batch in windows.batches(config.train.batch_size, rng):
            policy.zero_grad(set_to_none=True)
            loss = policy.loss(batch, k)
            loss.backward()
            losses += float(loss.detach())
            for n, p in params.items():
                total[n] += p.grad ** 2
            batches, seen = batches + 1, seen + len(batch["task"])
        assert seen == len(windows) and batches == math.ceil(len(windows) / config.train.batch_size)
        # the MSE head's Fisher in LIBERO's likelihood units, one action's NLL: × 7 / (2σ²), σ² the pass's mean loss
        scale = config.policy.action_dim / (2 * losses / batches)
        assert run.algo.scales[k] == pytest.approx(scale)
        return {n: scale * t / batches for n, t in total.items()}, state

    first, state0 = full_pass(0)
    assert set(state0["fisher"]) == set(first)
    for n, f in first.items():
        torch.testing.assert_close(state0["fisher"][n], f, rtol=1e-5, atol=1e-12)
    assert any(float(f.abs().sum()) > 0 for f in first.values())
    second, _ = full_pass(1)
    params = dict(run.algo.policy.named_parameters())
    for n in first:  # F ← γ·F + F_k, and θ* the weights task 1 ended with
        torch.testing.assert_close(run.algo.fisher[n], 0.9 * state0["fisher"][n] + second[n], rtol=1e-5, atol=1e-12)
        assert torch.equal(run.algo.anchor[n], params[n].detach())


def test_ewc_without_calibration_keeps_the_measured_fisher(data: Path, tmp_path: Path):
    calibrated = _short_run(data, tmp_path / "calibrated", "ewc")
    raw = _short_run(data, tmp_path / "raw", "ewc", options={"calibrate": False})
    assert set(raw.algo.scales.values()) == {1.0} and min(calibrated.algo.scales.values()) > 1.0
    assert raw.results.extra["ewc_fisher_scales"] == {"0": 1.0, "1": 1.0}
    first = torch.load(checkpoint_path(calibrated.out, 0), weights_only=False)
    first_raw = torch.load(checkpoint_path(raw.out, 0), weights_only=False)
    for n, f in first["fisher"].items():  # task 0 trained alike; its Fisher differs by exactly c_0
        torch.testing.assert_close(f, calibrated.algo.scales[0] * first_raw["fisher"][n], rtol=1e-5, atol=1e-12)


def test_packnet_keeps_vectors_at_their_initial_values_and_retrains_as_long_as_a_task_trains(
        data: Path, tmp_path: Path, monkeypatch):
    from t2s.lifelong.algorithms import packnet

    real, retrained = packnet.train_task, []

    def counting(policy, task, windows, config, rng, **hooks):
        steps, after_step = [], hooks["after_step"]

        def step() -> None:
            steps.append(1)
            after_step()

        history = real(policy, task, windows, config, rng, **{**hooks, "after_step": step})
        retrained.append((task, len(history), len(steps), len(windows)))
        return history

    monkeypatch.setattr(packnet, "train_task", counting)  # the runner's own training calls stay unseen
    shown: list[int] = []  # the stage of each epoch the progress display was told of
    run = _short_run(data, tmp_path / "run", "packnet", tasks=3, events=Events(epoch_done=lambda s, e: shown.append(s)))
    epochs, batch_size = run.config.train.epochs, run.config.train.batch_size
    assert [task for task, *_ in retrained] == [0, 1, 2]
    for _, ran, steps, windows in retrained:
        assert ran == epochs and steps == epochs * math.ceil(windows / batch_size)
    for task in run.results.train:  # the retraining's epochs join each task's record, numbered on
        assert [e["epoch"] for e in task] == list(range(1, 2 * epochs + 1))
    assert shown == [0] * 2 * epochs + [1] * 2 * epochs + [2] * 2 * epochs  # and show in the run's progress

    init = dict(algorithm_class("packnet")(run.config, 3).policy.named_parameters())  # the seeded init
    trained = dict(run.algo.policy.named_parameters())
    vectors = [n for n, p in trained.items() if p.dim() < 2]
    assert vectors and any("bias" in n for n in vectors)
    for n in vectors:
        assert torch.equal(trained[n], init[n]), n
    assert any(not torch.equal(trained[n], init[n]) for n in trained if n not in vectors)  # the weights learnt


def test_packnet_releases_the_prune_fraction_of_a_tasks_entries_by_magnitude_rank():
    algo = algorithm_class("packnet")(profile("smoke"), 2)
    algo.start_task(0, None)
    generator = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for p in algo.packed.values():  # distinct magnitudes: no ties at the cut
            p.copy_((torch.randperm(p.numel(), generator=generator).reshape(p.shape) + 1.0) / p.numel())
    before = {n: p.detach().clone() for n, p in algo.packed.items()}
    algo.prune(0)
    for n, p in algo.packed.items():
        released = round(0.75 * p.numel())  # LIBERO: kthvalue(round(prune_perc · n)), then ≤ the cut
        assert int((algo.owner[n] == -1).sum()) == released
        kept = before[n][algo.owner[n] == 0]
        assert float(kept.abs().min()) > float(before[n][algo.owner[n] == -1].abs().max())
        assert torch.equal(p[algo.owner[n] == -1], torch.zeros(released))


@pytest.mark.parametrize("memory", ["first", "random"])
def test_er_keeps_the_first_or_a_seeded_random_n_memories_windows_of_each_task(data: Path, tmp_path: Path,
                                                                                memory: str):
    run = _short_run(data, tmp_path / "run", "er", options={"n_memories": 5, "memory": memory})
    assert sorted(run.algo.kept) == [0, 1]
    for k in range(2):
        own = _windows(run, k).index
        if memory == "first":  # LIBERO's truncated dataset: the first windows of the first demo
            start = run.features[k].episode_starts[0]
            assert np.array_equal(run.algo.kept[k][:, 1], start + np.arange(5))
            expected = own[:5]
        else:
            order = stream_rng(run.config.seed, "er.memory", k).permutation(len(own))
            expected = own[order[:5]]
        assert np.array_equal(run.algo.kept[k], expected) and np.all(run.algo.kept[k][:, 0] == k)


def test_er_replay_batches_get_the_training_input_noise(data: Path, tmp_path: Path):
    run = _short_run(data, tmp_path / "run", "er", options={"n_memories": 5})

    def replay_loss(feature_noise: float) -> float:
        config = run.config.with_overrides(train={"feature_noise": feature_noise})
        algo = algorithm_class("er")(config, 2, **run.results.algo_options)
        algo.load_state_dict(run.algo.state_dict())
        algo.features = run.features
        torch.manual_seed(0)
        return float(algo.extra_loss(1)(_a_batch(run, 1)).detach())  # the same replay batch each time: task 1's stream

    clean = replay_loss(0.0)
    assert replay_loss(0.0) == clean
    assert replay_loss(0.5) != pytest.approx(clean, rel=1e-6)


def _m2distill(run: LifelongRun, **options) -> M2Distill:
    """An M2Distill with ``run``'s memories and policy, about to train task 1."""
    algo = algorithm_class("m2distill")(run.config, 2, **{**run.results.algo_options, **options})
    algo.load_state_dict(run.algo.state_dict())
    algo.features = run.features
    algo.start_task(1, run.features[1])
    return algo


def test_m2distill_is_er_when_every_distillation_weight_is_zero(data: Path, tmp_path: Path):
    run = _short_run(data, tmp_path / "run", "er", options={"n_memories": 5})
    er = algorithm_class("er")(run.config, 2, **run.results.algo_options)
    er.load_state_dict(run.algo.state_dict())
    er.features = run.features
    zero = _m2distill(run, image=0.0, text=0.0, extra=0.0, policy=0.0)
    batch = _a_batch(run, 1)
    losses = []
    for algo in (er, zero):
        algo.policy.eval()
        torch.manual_seed(0)  # the replay batch's input noise
        losses.append(float(algo.step_loss(1)(batch).detach()))
    assert losses[0] == losses[1]


@pytest.mark.parametrize("head", ["mse", "gmm"])
def test_m2distill_terms_vanish_at_the_teacher_and_grow_as_the_student_moves(data: Path, tmp_path: Path, head: str):
    run = _short_run(data, tmp_path / "run", "m2distill", options={"n_memories": 5}, policy={"head": head})
    algo = _m2distill(run)
    algo.policy.eval()  # no dropout: the student is exactly the teacher
    batch = _a_batch(run, 1)
    assert float(_distillation(algo, batch, 1).detach()) == 0.0
    with torch.no_grad():
        for p in algo.policy.agentview.parameters():
            p.add_(0.05 * torch.randn_like(p))
    moved = _distillation(algo, batch, 1)
    assert float(moved.detach()) > 0
    moved.backward()
    assert all(p.grad.abs().sum() > 0 for p in algo.policy.agentview.parameters())
    assert all(p.grad is None for p in algo.teacher.parameters())
    # Only the image term sees a camera map move before the transformer; the text term does not.
    text_only = _m2distill(run, image=0.0, extra=0.0, policy=0.0)
    text_only.policy.load_state_dict(algo.policy.state_dict())
    text_only.policy.eval()
    assert float(_distillation(text_only, batch, 1).detach()) == 0.0


def test_m2distill_runs_one_student_forward_per_batch(data: Path, tmp_path: Path):
    """A training step of task 1: the student runs once on the current batch (its behaviour
    cloning and its distillation share that forward, dropout draw included) and once on the
    replay batch; the teacher once on each."""
    run = _short_run(data, tmp_path / "run", "m2distill", options={"n_memories": 5})
    algo = _m2distill(run)
    calls = {"student": 0, "teacher": 0}
    for name, net in (("student", algo.policy), ("teacher", algo.teacher)):
        net.register_forward_hook(lambda *_, name=name: calls.__setitem__(name, calls[name] + 1))
    windows = _windows(run, 1)
    train = replace(run.config.train, epochs=1)
    train_task(algo.policy, 1, windows, train, np.random.default_rng(0), step_loss=algo.step_loss(1))
    steps = math.ceil(len(windows) / train.batch_size)
    assert calls == {"student": 2 * steps, "teacher": 2 * steps}


def test_m2distill_needs_no_state_beyond_er_the_teacher_is_the_policy_at_the_tasks_start(data: Path,
                                                                                         tmp_path: Path):
    run = _short_run(data, tmp_path / "run", "m2distill", options={"n_memories": 5})
    state = run.algo.state_dict()
    assert set(state) == {"policy", "kept"}
    algo = _m2distill(run)
    assert _same_state(algo.teacher.state_dict(), run.algo.policy.state_dict())
    assert not any(p.requires_grad for p in algo.teacher.parameters()) and not algo.teacher.training


def test_the_gmm_monte_carlo_kl_matches_the_closed_form_for_one_gaussian():
    head = GMMHead(modes=1, chunk=2, action_dim=3)
    g = torch.Generator().manual_seed(0)

    def outputs() -> dict[str, torch.Tensor]:
        return {"means": 0.5 * torch.rand(64, 1, 2, 3, generator=g) - 0.25,
                "stds": 0.05 + 0.2 * torch.rand(64, 1, 2, 3, generator=g), "logits": torch.zeros(64, 1)}

    old, new = outputs(), outputs()
    closed = (torch.log(new["stds"] / old["stds"])  # KL between diagonal Gaussians, summed over the chunk
              + (old["stds"] ** 2 + (old["means"] - new["means"]) ** 2) / (2 * new["stds"] ** 2)
              - 0.5).sum((-1, -2, -3))
    algo = object.__new__(M2Distill)
    algo.options = {"kl_samples": 4000}
    algo.policy = type("P", (), {"head": head})()
    torch.manual_seed(0)
    assert float(algo.policy_divergence(old, new)) == pytest.approx(float(closed.mean()), rel=0.03)
    assert float(algo.policy_divergence(old, old)) == 0.0


def test_evaluations_can_start_at_other_init_states_and_are_then_other_evaluations(data: Path, tmp_path: Path):
    """``eval.first_state`` moves every evaluation of a run to states first_state.. (choosing a
    setting on states no reported run rolls out); their fingerprints differ from state 0's."""
    runs = {}
    for first in (0, 20):
        request = _request(data, tmp_path / f"from{first}", "sequential")
        request = replace(request, config=request.config.with_overrides(eval={"first_state": first}))
        run = LifelongRun.start(request, evaluator=HashEvaluator())
        runs[first] = run.run()
    shifted = runs[20].evaluations
    assert all([r["episode"] for r in e.episode_results] == list(range(20, 20 + EPISODES)) for e in shifted)
    assert {e.fingerprint for e in shifted}.isdisjoint({e.fingerprint for e in runs[0].evaluations})
    with pytest.raises(T2SError, match="init states beyond the 50"):
        profile("smoke").with_overrides(eval={"first_state": 49})
