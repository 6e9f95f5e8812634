"""The lifelong runner: every algorithm on two tasks (smoke), resume equality, the registry."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import asdict, replace
from pathlib import Path

import h5py
import pytest
import torch

from conftest import SMALL_SIZE, SMALL_SUITE, SMALL_TASK, run_cli, video_frames
from t2s import T2SError
from t2s.data.features import Encoders, build_features
from t2s.data.generate import DatasetSpec
from t2s.data.hdf5 import find_demo_files
from t2s.lifelong.algorithms import ALGORITHMS, algorithm_class
from t2s.lifelong.config import profile
from t2s.lifelong.results import RESULTS_FILE, RunResults
from t2s.lifelong.runner import LifelongRun, RunRequest, checkpoint_path
from t2s.report.summary import metrics_by_diag

#: Two "tasks" of the run: the same demos learnt twice (positions 0 and 1), so two real
#: tasks' worth of protocol runs on one small dataset.
TASKS = [SMALL_TASK, SMALL_TASK]


@pytest.fixture(scope="module")
def data(small_demos: Path) -> Path:
    build_features(small_demos)
    return small_demos


def start_run(request: RunRequest) -> RunResults:
    return LifelongRun.start(request).run()


def resume_run(out: Path) -> RunResults:
    return LifelongRun.open(out).run()


def _request(data: Path, out: Path, algo: str, **options) -> RunRequest:
    config = profile("smoke").with_overrides(train={"epochs": 1}, eval={"episodes": 1, "max_steps": 3, "workers": 1})
    return RunRequest(SMALL_SUITE, algo, TASKS, data, out, config, options)


@pytest.mark.slow
@pytest.mark.parametrize("algo", sorted(ALGORITHMS))
def test_every_algorithm_runs_the_protocol_on_two_tasks(data: Path, tmp_path: Path, algo: str):
    results = start_run(_request(data, tmp_path / algo, algo))
    assert results.finished_tasks == 2
    stored = RunResults.load(tmp_path / algo)
    assert stored.config["profile"] == "smoke" and stored.provenance["versions"]["torch"] == torch.__version__
    assert stored.data_spec == asdict(DatasetSpec(image_size=SMALL_SIZE))  # how its demos were made
    if stored.joint:
        assert [(e.after_task, e.task) for e in stored.evaluations] == [(1, 0), (1, 1)]
        assert 0.0 <= stored.final_success() <= 1.0
        return
    rows = [(e.after_task, e.epoch, e.task) for e in stored.evaluations]
    assert rows == [(0, 1, 0), (0, None, 0), (1, 1, 1), (1, None, 1), (1, None, 0)]
    assert all(len(e.episode_results) == e.episodes == 1 for e in stored.evaluations)
    assert len(stored.metrics().per_task) == 2 and checkpoint_path(tmp_path / algo, 1).is_file()


def test_t2s_old_task_outputs_survive_the_run_bit_for_bit(data: Path, tmp_path: Path):
    """The T2S invariant through the whole runner: learning task 1 leaves task 0's policy as it was."""
    from t2s.models.policy import T2SPolicy

    out = tmp_path / "run"
    start_run(_request(data, out, "t2s"))
    outputs = []
    for k in (0, 1):
        policy = T2SPolicy(profile("smoke").policy, num_tasks=2)
        policy.load_state_dict(torch.load(checkpoint_path(out, k), weights_only=False)["policy"])
        policy.eval()
        with torch.no_grad():
            outputs.append(policy(policy.dummy_batch(3, 2, seed=1), 0)["features"])
    assert torch.equal(outputs[0], outputs[1])


def test_t2s_audits_its_invariant_and_the_audit_catches_a_change(data: Path, tmp_path: Path, monkeypatch):
    results = start_run(_request(data, tmp_path / "kept", "t2s"))
    assert results.extra["earlier_tasks_unchanged"] == {"1": True}
    # Fresh tokens beside shared ones, per layer, before and after each task's training.
    balance = results.extra["token_balance"]
    first, second = balance["0"]["start"]["head_map"], balance["1"]["start"]["head_map"]
    assert first["shared"] == 0 and first["fresh_weight_share"] == pytest.approx(1.0)
    assert second["shared"] > 0 and 0.0 < second["fresh_weight_share"] < 1.0 and second["shared_key_norm"] > 0
    assert balance["1"]["end"]["head_map"]["shared_key_norm"] == second["shared_key_norm"]  # frozen

    from t2s.lifelong.algorithms.t2s_algo import T2S

    audit = T2S.end_task

    def end_task_after_a_bug(self, k, data):  # a bug that nudges tokens every task uses
        with torch.no_grad():
            for p in self.policy.parameters():
                p.add_(1e-3)
        audit(self, k, data)

    monkeypatch.setattr(T2S, "end_task", end_task_after_a_bug)
    results = start_run(_request(data, tmp_path / "broken", "t2s"))
    assert results.extra["earlier_tasks_unchanged"] == {"1": False}


def _configured(request: RunRequest, **sections: dict) -> RunRequest:
    return replace(request, config=request.config.with_overrides(**sections))


def _stage(e) -> tuple[int, int | None, int]:
    return e.after_task, e.epoch, e.task


def test_a_run_on_augmented_views_needs_them_built_then_trains_and_replays_from_them(data: Path, tmp_path: Path):
    plain = _request(data, tmp_path / "plain", "er")
    request = _configured(replace(plain, out=tmp_path / "views"), train={"feature_views": 2})
    with pytest.raises(T2SError, match="2 augmented views.*t2s features build --data .* --views 2"):
        start_run(request)
    build_features(data, encoders=Encoders(views=2))
    results, without = start_run(request), start_run(plain)
    assert results.finished_tasks == 2 and RunResults.load(request.out).config["train"]["feature_views"] == 2
    for task in (0, 1):  # the same seed and batches, other inputs (task 1 also replays task 0's views)
        assert results.train[task][0]["loss"] != without.train[task][0]["loss"]


def test_t2s_copies_the_evaluations_its_invariant_makes_identical(data: Path, tmp_path: Path):
    mse = {"head": "mse"}  # no sampling: the rollouts depend on the policy and the seeds only
    copied = start_run(_configured(_request(data, tmp_path / "copied", "t2s"), policy=mse))
    # One epoch per task: the final evaluation is the epoch-1 policy again; task 0 is untouched by task 1.
    assert {_stage(e): e.reused_from for e in copied.evaluations if e.reused_from} == {
        (0, None, 0): {"after_task": 0, "epoch": 1},
        (1, None, 1): {"after_task": 1, "epoch": 1},
        (1, None, 0): {"after_task": 0, "epoch": 1},
    }
    assert "3 of 5 evaluations were copied" in copied.cost_note()
    assert copied.warnings[0].startswith("task 1 (") and "more than eval.max_steps=3" in copied.warnings[0]
    _forget_warnings(tmp_path / "copied")  # as a run finished before warnings were recorded
    assert resume_run(tmp_path / "copied").evaluations == copied.evaluations
    assert RunResults.load(tmp_path / "copied").warnings == copied.warnings  # resuming it records them
    rolled = start_run(_configured(_request(data, tmp_path / "rolled", "t2s"), policy=mse,
                                   eval={"reuse_identical": False}))
    assert "copied" not in rolled.cost_note() and all(e.fingerprint for e in rolled.evaluations)
    assert [(_stage(e), e.fingerprint, e.episode_results) for e in copied.evaluations] == \
        [(_stage(e), e.fingerprint, e.episode_results) for e in rolled.evaluations]


@pytest.mark.parametrize("select, kept", [("last", 2), ("libero", 0)])
def test_a_task_ends_with_its_last_epoch_or_by_libero_rule_its_strictly_best(
    data: Path, tmp_path: Path, select: str, kept: int
):
    """``last`` reports nothing selected on the reported states; ``libero`` evaluates from epoch 0
    and keeps the strictly best: with every episode failing (3-step cap) that is the untrained
    policy of epoch 0, whose evaluation the final one then repeats exactly (and copies)."""
    request = _configured(_request(data, tmp_path / select, "t2s"), policy={"head": "mse"}, train={"epochs": 2},
                          eval={"select": select})
    results = start_run(replace(request, task_ids=[SMALL_TASK]))
    epochs = [e.epoch for e in results.evaluations if e.epoch is not None]
    assert epochs == ([0, 1, 2] if select == "libero" else [1, 2])
    final = next(e for e in results.evaluations if e.epoch is None)
    assert final.reused_from == {"after_task": 0, "epoch": kept}


def test_every_zero_evaluates_only_the_trained_policy_and_has_no_epoch1_reading(data: Path, tmp_path: Path):
    request = _configured(_request(data, tmp_path / "run", "t2s"), policy={"head": "mse"}, train={"epochs": 2},
                          eval={"every": 0})
    results = start_run(replace(request, task_ids=[SMALL_TASK]))
    assert [(e.epoch, e.reused_from) for e in results.evaluations] == [(2, None), (None, {"after_task": 0, "epoch": 2})]
    readings = metrics_by_diag(results)
    assert readings["epoch1"] is None and readings["final"] is not None and readings["libero"] is not None
    with pytest.raises(T2SError, match="eval.every=-1"):
        profile("smoke").with_overrides(eval={"every": -1})


@pytest.mark.parametrize("algo, architecture", [("t2s", "t2s"), ("sequential", "linear")])
def test_t2s_train_trains_what_task_0_of_a_one_task_run_trains(data: Path, tmp_path: Path, algo: str,
                                                               architecture: str):
    """The same seeds: dropout and input noise draw from torch's generator, so a seed mismatch
    shows; the run's in-training evaluation between the epochs must not shift the draws."""
    from t2s.lifelong.single_task import train_single

    request = _configured(_request(data, tmp_path / "run", algo), policy={"dropout": 0.1}, train={"epochs": 2,
                          "feature_noise": 0.1, "proprio_noise": 0.2})
    start_run(replace(request, task_ids=[SMALL_TASK]))
    train_single(SMALL_SUITE, SMALL_TASK, data, tmp_path / "single", request.config, architecture=architecture)
    run = torch.load(checkpoint_path(tmp_path / "run", 0), weights_only=False)["policy"]
    single = torch.load(checkpoint_path(tmp_path / "single", 0), weights_only=False)["policy"]
    assert single.keys() == run.keys()
    for key, value in single.items():
        if isinstance(value, torch.Tensor):
            assert torch.equal(value, run[key]), key


def _forget_warnings(out: Path) -> None:
    path = out / RESULTS_FILE
    stored = json.loads(path.read_text())
    del stored["warnings"]
    path.write_text(json.dumps(stored))


@pytest.mark.parametrize("algo, head", [("sequential", "mse"), ("t2s", "gmm")])
def test_a_changed_policy_or_a_sampling_head_is_rolled_out_again(data: Path, tmp_path: Path, algo: str, head: str):
    results = start_run(_configured(_request(data, tmp_path / "run", algo), policy={"head": head}))
    copied = {_stage(e) for e in results.evaluations if e.reused_from}
    # Sequential fine-tuning changed task 0's weights; a GMM head samples with a per-evaluation seed.
    assert copied == ({(0, None, 0), (1, None, 1)} if head == "mse" else set())


def test_videos_show_every_evaluation_episode_of_a_run(data: Path, tmp_path: Path):
    out = tmp_path / "run"
    results = start_run(replace(_request(data, out, "sequential"), video=True))
    folders = {p.relative_to(out / "videos").as_posix() for p in (out / "videos").glob("*/*")}
    assert folders == {"after00/task00-epoch001", "after00/task00-final", "after01/task01-epoch001",
                       "after01/task01-final", "after01/task00-final"}
    for e in results.evaluations:
        stage = "final" if e.epoch is None else f"epoch{e.epoch:03d}"
        (episode,) = e.episode_results
        (video,) = (out / "videos" / f"after{e.after_task:02d}" / f"task{e.task:02d}-{stage}").iterdir()
        assert video.name == f"ep000-{'success' if episode['success'] else 'fail'}.mp4"
        assert video_frames(video) == episode["steps"] + 1


USER_ALGORITHM = '''
import torch
from t2s.lifelong.algorithms import Sequential

class Recorder(Sequential):
    """Sequential fine-tuning that notes how many torch threads its own hooks ran on."""
    threads = []

    def end_task(self, k, data):
        Recorder.threads.append(torch.get_num_threads())

    def report(self):
        return {"hook_threads": Recorder.threads}
'''


def test_an_algorithm_from_outside_t2s_runs_with_its_hooks_pinned_to_the_run_threads(
        data: Path, tmp_path: Path, monkeypatch):
    (tmp_path / "my_lifelong.py").write_text(USER_ALGORITHM)
    monkeypatch.syspath_prepend(str(tmp_path))
    torch.set_num_threads(2)
    request = _request(data, tmp_path / "run", "my_lifelong:Recorder")
    results = start_run(request)
    assert results.finished_tasks == 2
    assert results.extra["hook_threads"] == [request.config.train.threads] * 2
    assert torch.get_num_threads() == 2  # restored after the run


def test_unknown_algorithm_and_options_are_clear_errors():
    with pytest.raises(T2SError, match="unknown algorithm 'nope'.*t2s"):
        algorithm_class("nope")
    with pytest.raises(T2SError, match="no option"):
        algorithm_class("ewc")(profile("smoke"), 2, lamda=3)


#: A smoke run on the two tasks, as the resume tests start it (``--data``, ``--algo`` and ``--out`` appended).
RESUMABLE = ["run", "--suite", SMALL_SUITE, "--tasks", f"{SMALL_TASK},{SMALL_TASK}", "--profile", "smoke",
             "--set", "train.epochs=1", "--set", "eval.episodes=1", "--set", "eval.max_steps=3",
             "--set", "eval.workers=1"]


@pytest.fixture(scope="module")
def uninterrupted(data: Path, tmp_path_factory):
    """The uninterrupted run of an algorithm (made once per module), to compare resumed ones with."""
    runs: dict[str, Path] = {}

    def run(algo: str) -> Path:
        if algo not in runs:
            out = tmp_path_factory.mktemp(f"uninterrupted_{algo}") / "run"
            done = run_cli(*RESUMABLE, "--data", str(data), "--algo", algo, "--out", str(out))
            assert done.returncode == 0, done.stderr
            runs[algo] = out
        return runs[algo]

    return run


def _assert_same_run(whole: Path, resumed: Path) -> None:
    """The same matrix, episodes and final weights as the uninterrupted run."""
    a, b = RunResults.load(whole), RunResults.load(resumed)
    assert a.matrix() == b.matrix()
    def strip(r):
        return [(e.after_task, e.epoch, e.task, e.successes, [x["steps"] for x in e.episode_results])
                for e in r.evaluations]
    assert strip(a) == strip(b)
    final_a, final_b = (torch.load(checkpoint_path(d, 1), weights_only=False)["policy"] for d in (whole, resumed))
    assert all(torch.equal(final_a[k], final_b[k]) for k in final_a if isinstance(final_a[k], torch.Tensor))


def test_a_run_refuses_to_continue_on_demos_whose_content_changed(data: Path, tmp_path: Path):
    """Demos made again under the run's data path must be the ones it began on, or it stops."""
    copy = tmp_path / "data"
    shutil.copytree(data, copy)
    out = tmp_path / "run"
    start_run(_request(copy, out, "sequential"))
    LifelongRun.open(out)  # the same demos: it continues
    with h5py.File(find_demo_files(copy)[0], "r+") as file:  # one action of one demo, changed
        file["data/demo_0/actions"][0, 0] += 0.5
    build_features(copy)
    with pytest.raises(T2SError, match="whose content differs") as refused:
        LifelongRun.open(out)
    assert str(copy) in str(refused.value) and "another --out" in str(refused.value)


@pytest.mark.slow
def test_killed_run_resumes_to_the_same_results(cli, data: Path, uninterrupted, tmp_path: Path):
    common = [*RESUMABLE, "--data", str(data), "--algo", "er"]
    cut = tmp_path / "cut"
    proc = subprocess.Popen([sys.executable, "-m", "t2s.cli.main", *common, "--out", str(cut)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 600
    while not checkpoint_path(cut, 0).exists():  # task 0 done: the kill lands in task 1, seconds long
        assert proc.poll() is None and time.monotonic() < deadline
        time.sleep(0.02)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    finished = RunResults.load(cut).finished_tasks
    assert finished <= 1
    resumed = cli("run", "--resume", str(cut))
    assert resumed.returncode == 0, resumed.stderr
    _assert_same_run(uninterrupted("er"), cut)
    git_commit = RunResults.load(uninterrupted("er")).provenance["git_commit"]
    assert RunResults.load(cut).provenance["resumed"] == [{"at_task": finished, "git_commit": git_commit}]
    again = cli(*common, "--out", str(cut))
    assert again.returncode == 2 and "--resume" in again.stderr


DIES_MID_ROW = '''
import os
import signal
from pathlib import Path

from t2s.lifelong.algorithms.{module} import {base}


class DiesMidRow({base}):
    """{base} that kill -9s its own process when it first evaluates task {victim} in the last row."""
    marker = Path({marker!r})

    def start_task(self, k, features):
        self.learning = k
        super().start_task(k, features)

    def evaluating(self, j):
        in_last_row = getattr(self, "learning", 1) == 1  # multitask: both tasks started, one row
        if in_last_row and j == {victim} and not self.marker.exists():
            self.marker.touch()
            os.kill(os.getpid(), signal.SIGKILL)
        return super().evaluating(j)
'''


@pytest.mark.slow
@pytest.mark.parametrize("algo, module, base, victim", [("er", "er", "ExperienceReplay", 0),
                                                        ("multitask", "multitask", "Multitask", 1)])
def test_a_run_killed_inside_a_row_resumes_there_without_training_again(
        cli, data: Path, uninterrupted, tmp_path: Path, monkeypatch, algo: str, module: str, base: str, victim: int):
    source = DIES_MID_ROW.format(module=module, base=base, victim=victim, marker=str(tmp_path / "killed"))
    (tmp_path / "dies_mid_row.py").write_text(source)
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(filter(None, [str(tmp_path), os.environ.get("PYTHONPATH")])))
    cut = tmp_path / "cut"
    killed = cli(*RESUMABLE, "--data", str(data), "--algo", "dies_mid_row:DiesMidRow", "--out", str(cut))
    assert killed.returncode == -signal.SIGKILL
    before = RunResults.load(cut)
    assert (before.finished_tasks, before.trained_tasks) == ((1, 2) if algo == "er" else (0, 2))
    assert [(e.after_task, e.epoch) for e in before.evaluations][-1] == (1, None)  # one of the row's done
    resumed = cli("run", "--resume", str(cut))
    assert resumed.returncode == 0, resumed.stderr
    after = RunResults.load(cut)
    assert after.train == before.train  # the epochs (and their timings) kept: not trained again
    assert after.evaluations[:len(before.evaluations)] == before.evaluations
    assert (after.finished_tasks, after.trained_tasks) == (2, 2)
    assert after.joint == (algo == "multitask")  # stored: a user's module:Class reads as what it is
    assert "the rest of its row" in resumed.stdout
    _assert_same_run(uninterrupted(algo), cut)


def test_off_a_terminal_a_run_logs_its_epochs_as_lines_not_progress_bar_frames(capsys):
    from t2s.cli.run import LOG_EVERY_EPOCHS, progress_events
    from t2s.lifelong.trainer import EpochStats

    events = progress_events()  # pytest captures the output: not a terminal, as a sweep cell's log.txt
    events.task_started(0, 2, "put the bowl on the plate")
    for epoch in range(1, 2 * LOG_EVERY_EPOCHS + 2):
        events.epoch_done(0, EpochStats(epoch, 1 / epoch, 2.0, 10))
    out = capsys.readouterr()
    assert "\r" not in out.out + out.err
    assert out.out.splitlines() == ["task 1/2: put the bowl on the plate", "  epoch 1: loss 1.0000 in 2.0 s",
                                    "  epoch 10: loss 0.1000 in 2.0 s", "  epoch 20: loss 0.0500 in 2.0 s"]


def test_reproduce_refuses_an_option_its_algorithm_refuses_before_making_demos(cli, tmp_path: Path):
    refused = cli("reproduce", "--suite", SMALL_SUITE, "--algo", "er", "--algo-option", "n_memories=0",
                  "--data", str(tmp_path / "demos"), "--out", str(tmp_path / "run"))
    assert refused.returncode == 2 and "er's n_memories must be at least 1, not 0" in refused.stderr
    assert not (tmp_path / "demos").exists() and not (tmp_path / "run").exists()


@pytest.mark.slow
def test_reproduce_runs_every_stage_and_points_to_the_report(cli, data: Path, tmp_path: Path):
    out = tmp_path / "run"
    args = ["reproduce", "--suite", SMALL_SUITE, "--tasks", str(SMALL_TASK), "--profile", "smoke",
            "--demos-per-task", "2", "--image-size", str(SMALL_SIZE), "--data", str(data), "--out", str(out),
            "--action-noise", "0", "--set", "eval.episodes=1", "--set", "eval.max_steps=3", "--set", "train.epochs=1"]
    done = cli(*args)
    assert done.returncode == 0, done.stderr
    assert f"report: {out / 'report' / 'report.md'}" in done.stdout.replace("\n", "")
    assert (out / "report" / "report.md").is_file() and RunResults.load(out).finished_tasks == 1
    assert "wall time of this invocation" in done.stdout and "total" in done.stdout
    again = cli(*args)  # every stage finds its work done
    assert again.returncode == 0, again.stderr
    other = cli(*args[:-1], "train.epochs=2")  # the same --out asked for other settings
    assert other.returncode != 0 and "train.epochs: 2 → 1" in other.stderr and "Traceback" not in other.stderr
    # The default is DART demos, another dataset: not into these plain demos' directory.
    dart = cli(*[a for a in args if a not in ("--action-noise", "0")])
    assert dart.returncode == 2 and "action noise 0.1" in dart.stderr and "never overwritten" in dart.stderr
    assert RunResults.load(out).finished_tasks == 1
