"""Training windows, batched acting, the trainer, and `t2s train` / `t2s eval` end to end."""

from __future__ import annotations

import copy
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import SMALL_SUITE, SMALL_TASK, video_frames
from t2s import T2SError
from t2s.data import DemoFile
from t2s.data.dataset import WindowDataset
from t2s.data.features import build_features, open_features
from t2s.lifelong.config import RunConfig, profile
from t2s.lifelong.single_task import open_trained
from t2s.lifelong.trainer import train_task
from t2s.models import LinearPolicy, PolicyConfig, T2SPolicy

HISTORY, CHUNK = 4, 3


@pytest.fixture(scope="module")
def features(small_demos: Path, tmp_path_factory):
    [(path, _)] = build_features(small_demos, tmp_path_factory.mktemp("cache"))
    return open_features(path)


def test_windows_align_steps_with_their_chunk_targets_and_mask_past_the_end(features):
    data = WindowDataset({3: features}, HISTORY, CHUNK)
    assert len(data) == sum(features.lengths)
    ends = features.episode_starts + np.asarray(features.lengths) - 1
    rows = np.random.default_rng(0).choice(len(data), 40, replace=False).tolist() + [int(ends[0]), int(ends[1])]
    batch = data.gather(rows)
    assert (batch["proprio"].shape == (len(rows), HISTORY, 9)
            and batch["actions"].shape == (len(rows), HISTORY, CHUNK, 7))
    assert torch.all(batch["task"] == 3)
    for b, row in enumerate(rows):
        start, end = data.index[row, 1], data.index[row, 2]
        for t in range(HISTORY):
            for c in range(CHUNK):
                real = start + t + c <= end
                assert bool(batch["mask"][b, t, c]) == real
                if real:
                    np.testing.assert_array_equal(batch["actions"][b, t, c].numpy(), features.actions[start + t + c])
            if start + t <= end:
                np.testing.assert_array_equal(batch["proprio"][b, t].numpy(), features.proprio[start + t])
                np.testing.assert_array_equal(batch["agentview"][b, t].numpy(), features.agentview[start + t])
    last = batch["mask"][-1]
    assert last[0, 0] and last.sum() == 1, "a window at a demo's last step has exactly one real target"


def test_mixed_task_batches_keep_the_order_asked_for(features):
    data = WindowDataset({0: features, 5: features}, HISTORY, CHUNK)
    rows = [len(data) - 1, 0, len(data) // 2 + 1, 1]
    batch = data.gather(rows)
    assert batch["task"].tolist() == [int(data.index[r, 0]) for r in rows]
    np.testing.assert_array_equal(batch["proprio"][1].numpy(), data.gather([0])["proprio"][0].numpy())


def _policy(head: str = "mse") -> T2SPolicy:
    policy = T2SPolicy(PolicyConfig.profile("test", visual_dim=1280, history=HISTORY, chunk=CHUNK, head=head), 1)
    policy.add_task(0, torch.nn.functional.normalize(torch.randn(384), dim=0))
    return policy


def test_batched_acting_equals_acting_on_each_rollout_alone():
    policy = _policy()
    g = torch.Generator().manual_seed(0)
    histories = []
    for length in (1, 3, HISTORY + 2):  # ragged windows, one past the history length
        h = policy.new_history(torch.nn.functional.normalize(torch.randn(384, generator=g), dim=0))
        for _ in range(length):
            h.push(torch.randn(9, generator=g), torch.randn(1280, generator=g), torch.randn(1280, generator=g))
        histories.append(h)
    alone = [policy.act(copy.deepcopy(h), 0) for h in histories]
    together = policy.act_batch(histories, 0)
    torch.testing.assert_close(together, torch.stack(alone), rtol=1e-5, atol=1e-6)


def test_training_lowers_the_loss_and_the_same_seed_gives_the_same_policy(features):
    """Input noise included: it is drawn from torch's seeded generator."""
    data = WindowDataset({0: features}, HISTORY, CHUNK)
    config = profile("smoke").with_overrides(train={"feature_noise": 0.1, "proprio_noise": 0.2}).train
    runs = []
    for _ in range(2):
        torch.manual_seed(0)
        policy = _policy("gmm")
        stats = train_task(policy, 0, data, config, np.random.default_rng(0))
        runs.append((policy, stats))
    (first, stats), (second, _) = runs
    assert stats[-1].loss < stats[0].loss and stats[0].samples == len(data)
    for a, b in zip(first.state_dict().values(), second.state_dict().values()):
        if isinstance(a, torch.Tensor):
            assert torch.equal(a, b)


def test_unknown_override_is_refused():
    with pytest.raises(T2SError, match="unknown train setting"):
        profile("smoke").with_overrides(train={"epoch": 3})


def test_selection_rule_is_checked_and_an_old_best_epoch_run_is_not_continued_under_another_rule():
    with pytest.raises(T2SError, match="select must be one of"):
        profile("smoke").with_overrides(eval={"select": "best"})
    stored = profile("smoke").to_dict()
    del stored["eval"]["select"]
    with pytest.raises(T2SError, match="kept each task's best epoch"):
        RunConfig.from_dict({**stored, "eval": {**stored["eval"], "keep_best": True}})
    plain = RunConfig.from_dict({**stored, "eval": {**stored["eval"], "keep_best": False}})
    assert plain.eval.select == "last"


def test_the_evaluation_backend_is_checked_and_older_runs_read_as_the_process_pool():
    with pytest.raises(T2SError, match="backend must be one of"):
        profile("smoke").with_overrides(eval={"backend": "mpi"})
    stored = profile("smoke").to_dict()
    del stored["eval"]["backend"]  # runs stored before the field existed
    assert RunConfig.from_dict(stored).eval.backend == "process"


def test_two_settings_after_one_set_get_a_hint(cli):
    slip = cli("train", "--suite", SMALL_SUITE, "--task", str(SMALL_TASK), "--set", "train.epochs=1", "eval.episodes=2")
    assert slip.returncode == 2 and "--set train.epochs=1 --set eval.episodes=2" in slip.stderr.replace("\n", "")
    assert "Traceback" not in slip.stderr


def test_train_refuses_a_task_out_of_range_by_name_before_reading_any_data(cli, tmp_path: Path):
    refused = cli("train", "--suite", SMALL_SUITE, "--task", "99", "--data", str(tmp_path / "nothing"),
                  "--out", str(tmp_path / "run"))
    assert refused.returncode == 2 and "task id 99 is out of range" in refused.stderr
    assert "epoch" not in refused.stderr and not (tmp_path / "run").exists()


@pytest.mark.slow
def test_train_then_eval_cli_writes_runs_that_record_everything(cli, small_demos: Path, tmp_path: Path):
    run, data = tmp_path / "run", tmp_path / "demos"
    data.mkdir()
    for file in small_demos.glob("*_demo.hdf5"):  # a copy without the features other tests built
        shutil.copy(file, data)
    small_demos = data
    missing = cli("train", "--suite", SMALL_SUITE, "--task", str(SMALL_TASK), "--data", str(small_demos),
                  "--out", str(run), "--profile", "smoke")
    assert missing.returncode == 2 and "t2s features build" in missing.stderr and "epoch" not in missing.stderr
    assert cli("features", "build", "--data", str(small_demos)).returncode == 0
    trained = cli("train", "--suite", SMALL_SUITE, "--task", str(SMALL_TASK), "--data", str(small_demos),
                  "--out", str(run), "--profile", "smoke", "--set", "train.epochs=1")
    assert trained.returncode == 0, trained.stderr
    assert "task 1/1: put the bowl on the plate\n  epoch 1: loss" in trained.stdout  # t2s run's progress, logged
    stored = json.loads((run / "results.json").read_text())  # a one-task lifelong run, trained, not evaluated
    assert stored["config"]["train"]["epochs"] == 1 and stored["config"]["profile"] == "smoke"
    assert stored["provenance"]["versions"]["torch"] == torch.__version__ and "git_commit" in stored["provenance"]
    assert (stored["trained_tasks"], stored["finished_tasks"], stored["evaluations"]) == (1, 0, [])
    assert stored["features"][0]["source_sha256"] and stored["features"][0]["key"]
    [demo_file] = small_demos.glob("*_demo.hdf5")
    with DemoFile(demo_file) as demos:
        assert stored["features"][0]["source_content_sha256"] == demos.content_sha256()
    again = cli("train", "--suite", SMALL_SUITE, "--task", str(SMALL_TASK), "--data", str(small_demos),
                "--out", str(run), "--profile", "smoke")
    assert again.returncode == 2 and "--overwrite" in again.stderr
    wrong = cli("eval", str(run), "--render-profile", "upstream")
    assert wrong.returncode == 2 and "render profile" in wrong.stderr
    evaluated = cli("eval", str(run), "--episodes", "2", "--workers", "2")
    assert evaluated.returncode == 0, evaluated.stderr
    assert "  episode 1: " in evaluated.stdout and "\r" not in evaluated.stdout + evaluated.stderr  # a log's lines
    report = json.loads((run / "eval.json").read_text())
    assert [r["episode"] for r in report["results"]] == [0, 1] and report["episodes"] == 2
    assert all(r["steps"] <= report["max_steps"] for r in report["results"])
    assert len({r["seed"] for r in report["results"]}) == 2
    beyond = cli("eval", str(run), "--first-state", "49", "--episodes", "2")
    assert beyond.returncode == 2 and "init states 49..50" in beyond.stderr
    held_out = cli("eval", str(run), "--first-state", "1", "--episodes", "1", "--workers", "1")
    assert held_out.returncode == 0, held_out.stderr
    later = json.loads((run / "eval_states_1-1.json").read_text())
    assert later["first_state"] == 1 and json.loads((run / "eval.json").read_text()) == report  # kept
    assert later["results"] == report["results"][1:]  # init state 1 is the same episode either way
    # t2s eval is the run's own final evaluation: completing the run rolls out the same episodes.
    completed = cli("run", "--resume", str(run))
    assert completed.returncode == 0, completed.stderr
    (final,) = json.loads((run / "results.json").read_text())["evaluations"]
    assert (final["epoch"], final["episode_results"]) == (None, report["results"])


@pytest.mark.slow
def test_the_linear_twin_trains_and_evaluates_through_the_same_commands(cli, small_demos: Path, tmp_path: Path):
    run = tmp_path / "twin"
    assert cli("features", "build", "--data", str(small_demos)).returncode == 0
    args = ("train", "--suite", SMALL_SUITE, "--task", str(SMALL_TASK), "--data", str(small_demos),
            "--out", str(run), "--profile", "smoke", "--set", "train.epochs=1")
    unknown = cli(*args, "--policy", "mlp")
    assert unknown.returncode == 2 and "unknown policy architecture" in unknown.stderr
    assert cli(*args, "--policy", "linear").returncode == 0
    assert json.loads((run / "results.json").read_text())["algo"] == "sequential"
    assert type(open_trained(run).algo.policy) is LinearPolicy
    evaluated = cli("eval", str(run), "--episodes", "1", "--workers", "1", "--video", str(tmp_path / "videos"))
    assert evaluated.returncode == 0, evaluated.stderr
    (episode,) = json.loads((run / "eval.json").read_text())["results"]
    (video,) = (tmp_path / "videos").iterdir()
    assert video.name == f"ep000-{'success' if episode['success'] else 'fail'}.mp4"
    assert video_frames(video) == episode["steps"] + 1  # the reset's observation, then one per step


@pytest.mark.slow
def test_a_policy_that_also_takes_the_end_effector_position_trains_and_acts_on_it(cli, small_demos: Path,
                                                                                 tmp_path: Path):
    run = tmp_path / "ee"
    assert cli("features", "build", "--data", str(small_demos)).returncode == 0
    args = ("train", "--suite", SMALL_SUITE, "--task", str(SMALL_TASK), "--data", str(small_demos),
            "--out", str(run), "--profile", "smoke", "--set", "train.epochs=1")
    unknown = cli(*args, "--set", "policy.proprio=ee")
    assert unknown.returncode == 2 and "joints+ee_pos" in unknown.stderr  # the choices, named
    assert cli(*args, "--set", "policy.proprio=joints+ee_pos").returncode == 0
    stored = json.loads((run / "results.json").read_text())["config"]["policy"]
    assert stored["proprio"] == "joints+ee_pos" and "proprio_dim" not in stored
    assert open_trained(run).algo.policy.config.proprio_dim == 12
    trained = torch.load(run / "checkpoints" / "task_0.pt", weights_only=False)["policy"]
    with DemoFile(next(small_demos.glob("*_demo.hdf5"))) as demos:
        ee_pos = np.concatenate([d.obs["ee_pos"] for d in demos])
    np.testing.assert_allclose(trained["proprio_mean"][9:].numpy(), ee_pos.mean(0), rtol=1e-4)  # fitted on it
    evaluated = cli("eval", str(run), "--episodes", "1", "--workers", "1")  # the workers send ee_pos too
    assert evaluated.returncode == 0, evaluated.stderr
