"""`t2s sweep`: a grid of real runs in one directory, cell by cell, resumable, with a status and a report."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import pytest

from conftest import SMALL_SIZE, SMALL_SUITE, SMALL_TASK
from t2s import T2SError
from t2s.lifelong.results import Evaluation, RunResults

SMOKE = ["--profile", "smoke", "--tasks", str(SMALL_TASK), "--set", "train.epochs=1", "--set", "eval.episodes=1",
         "--set", "eval.max_steps=3", "--set", "eval.workers=1", "--image-size", str(SMALL_SIZE),
         "--demos-per-task", "2", "--action-noise", "0"]


@pytest.fixture
def data_root(small_demos: Path, tmp_path: Path) -> Path:
    """The small demos as the root of a sweep's data: ROOT/<suite> (the sweep finds them complete)."""
    root = tmp_path / "data"
    shutil.copytree(small_demos, root / SMALL_SUITE)
    return root


#: A method of a user's own that fails once its run has started (what a sweep can only find out
#: by running it, unlike an unknown algorithm or an option value its class refuses).
FAILS_AT_ITS_FIRST_TASK = """
from t2s import T2SError
from t2s.lifelong.algorithms import Sequential


class FailsAtItsFirstTask(Sequential):
    def start_task(self, k, features):
        raise T2SError("this method fails at its first task")
"""


@pytest.mark.slow
def test_a_sweep_runs_every_cell_once_skips_finished_ones_and_reports_them(cli, data_root: Path, tmp_path: Path,
                                                                           monkeypatch):
    (tmp_path / "fails.py").write_text(FAILS_AT_ITS_FIRST_TASK)
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(filter(None, [str(tmp_path), os.environ.get("PYTHONPATH")])))
    out = tmp_path / "sweep"
    args = ["sweep", "--suites", SMALL_SUITE, "--algos", "sequential,t2s,fails:FailsAtItsFirstTask",
            "--grid", "mu=0.5,0.9", "--data-root", str(data_root), "--out", str(out), "--max-parallel", "2", *SMOKE]
    first = cli(*args)
    # The user's method fails inside its run: that cell fails with the reason, the others run.
    assert first.returncode == 2 and "1 of 4 cells failed" in first.stderr
    cells = {"sequential/seed0", "t2s_mu-0.5/seed0", "t2s_mu-0.9/seed0", "fails:FailsAtItsFirstTask/seed0"}
    assert {p.relative_to(out / SMALL_SUITE).as_posix() for p in (out / SMALL_SUITE).glob("*/seed*")} == cells
    mu = RunResults.load(out / SMALL_SUITE / "t2s_mu-0.5" / "seed0")
    assert mu.finished_tasks == 1 and mu.algo_options == {"mu": 0.5} and mu.config["policy"]["mu"] == 0.5
    failed = json.loads((out / SMALL_SUITE / "fails:FailsAtItsFirstTask" / "seed0" / "failed.json").read_text())
    assert "fails at its first task" in failed["reason"]

    status = cli("sweep", "status", str(out))
    assert status.returncode == 0 and "3 done, 1 failed;" in status.stdout and "fails at its first" in status.stdout
    assert "cell-hours stored so far" in status.stdout

    finished = cells - {"fails:FailsAtItsFirstTask/seed0"}
    before = {c: (out / SMALL_SUITE / c / "results.json").read_text() for c in finished}
    again = cli(*args)  # finished cells are skipped: their results are as they were
    assert again.returncode == 2
    assert {c: (out / SMALL_SUITE / c / "results.json").read_text() for c in before} == before
    other = cli(*args, "--seeds", "1")  # another spec into the same --out
    assert other.returncode == 2 and "other settings" in other.stderr and "seeds" in other.stderr

    report = cli("report", str(out))
    assert report.returncode == 0, report.stderr
    assert "1 cell(s) not finished are left out" in report.stdout
    text = (out / "report" / "report.md").read_text()  # one task per cell: the single-task table, per option
    assert f"| {SMALL_SUITE} task | sequential single | t2s (mu=0.5) single | t2s (mu=0.9) single |" in text


def test_a_grid_no_algorithm_takes_is_a_clear_error(cli, tmp_path: Path):
    refused = cli("sweep", "--suites", SMALL_SUITE, "--algos", "sequential", "--grid", "mu=0.5",
                  "--out", str(tmp_path / "sweep"))
    assert refused.returncode == 2 and "no algorithm of --algos sequential takes" in refused.stderr
    assert not (tmp_path / "sweep").exists()


@pytest.mark.parametrize(("args", "says"), [
    (["--algos", "sequential,sequentail"], "unknown algorithm 'sequentail'"),
    (["--algos", "sequential", "--tasks", "12"], "task id 12 is out of range"),
    (["--algos", "packnet", "--grid", "prune=0.5,2"], "packnet's prune must be in [0, 1], not 2"),
])
def test_a_cell_that_could_not_run_is_refused_before_the_sweep_or_its_demos_are_made(cli, tmp_path: Path, args, says):
    refused = cli("sweep", "--suites", SMALL_SUITE, *args, "--data-root", str(tmp_path / "demos"),
                  "--out", str(tmp_path / "sweep"))
    assert refused.returncode == 2 and says in refused.stderr and "Traceback" not in refused.stderr
    assert not (tmp_path / "demos").exists() and not (tmp_path / "sweep").exists()


def test_each_task_makes_one_one_task_run_per_task_and_a_grid_only_where_it_applies(tmp_path: Path):
    from t2s.lifelong.sweep import SweepSpec, cell_command

    spec = SweepSpec(suites=[SMALL_SUITE], algos=["t2s", "sequential"], seeds=[0, 1], profile="laptop",
                     grid={"mu": [0.5, 0.9]}, tasks="8,9", each_task=True, data={SMALL_SUITE: "data"})
    names = [c.name for c in spec.cells()]
    assert len(names) == len(set(names)) == 2 * (2 + 1) * 2  # tasks × (t2s × 2 mu + sequential) × seeds
    assert f"{SMALL_SUITE}/task9/t2s_mu-0.5/seed1" in names and f"{SMALL_SUITE}/task8/sequential/seed0" in names
    cell = next(c for c in spec.cells() if c.name == f"{SMALL_SUITE}/task9/t2s_mu-0.5/seed1")
    command = cell_command(spec, cell, tmp_path)
    assert command[command.index("--tasks") + 1] == "9" and command[command.index("--seed") + 1] == "1"
    assert command[command.index("--algo-option") + 1] == "mu=0.5"


def test_task_orders_are_an_axis_and_a_shuffled_cell_runs_its_order(tmp_path: Path):
    from t2s import T2SError
    from t2s.lifelong.sweep import SweepSpec, cell_command

    spec = SweepSpec(suites=[SMALL_SUITE], algos=["t2s", "sequential"], seeds=[0], profile="laptop",
                     orders=["default", "shuffle:3"], data={SMALL_SUITE: "data"})
    cells = {c.name: c for c in spec.cells()}
    assert sorted(cells) == [f"{SMALL_SUITE}/{a}/seed0" for a in ("sequential", "sequential_order-shuffle3")] + \
        [f"{SMALL_SUITE}/{a}/seed0" for a in ("t2s", "t2s_order-shuffle3")]
    shuffled = cell_command(spec, cells[f"{SMALL_SUITE}/t2s_order-shuffle3/seed0"], tmp_path)
    assert shuffled[shuffled.index("--order") + 1:shuffled.index("--order") + 4] == ["shuffle", "--order-seed", "3"]
    assert "--order" not in cell_command(spec, cells[f"{SMALL_SUITE}/t2s/seed0"], tmp_path)
    for bad in (["random"], ["shuffle:x"]):
        with pytest.raises(T2SError, match="--orders"):
            SweepSpec(suites=[SMALL_SUITE], algos=["t2s"], seeds=[0], profile="laptop", orders=bad).check()


def test_one_at_a_time_varies_each_option_and_order_alone_around_the_defaults(tmp_path: Path):
    from t2s.lifelong.sweep import SweepSpec, open_sweep

    spec = SweepSpec(suites=[SMALL_SUITE], algos=["t2s", "sequential"], seeds=[0], profile="laptop",
                     grid={"mu": [0.1, 0.9], "guidance": ["task_id"], "naive_tokens": [True]},
                     orders=["default", "shuffle:0"], data={SMALL_SUITE: "data"}, one_at_a_time=True)
    names = sorted(c.name.split("/")[1] for c in spec.cells())
    assert names == ["sequential", "sequential_order-shuffle0", "t2s", "t2s_guidance-task_id", "t2s_mu-0.1",
                     "t2s_mu-0.9", "t2s_naive_tokens-True", "t2s_order-shuffle0"]  # 1 + 4 + 1 for t2s, not 2·1·1·2
    full = SweepSpec(**{**vars(spec), "one_at_a_time": False})
    assert len([c for c in full.cells() if c.algo == "t2s"]) == 2 * 1 * 1 * 2
    with pytest.raises(T2SError, match="naive_tokens replaces the token guidance"):  # a cell T2S refuses
        open_sweep(tmp_path / "product", full)
    assert not (tmp_path / "product").exists()
    open_sweep(tmp_path, spec)
    runnable = SweepSpec(**{**vars(full), "grid": {"mu": [0.1, 0.9], "guidance": ["task_id"]}})
    with pytest.raises(T2SError, match="one_at_a_time: False → True"):  # the same out asked for a product
        open_sweep(tmp_path, runnable)


def _stored_run(spec, cell, out: Path, epochs: int | None = None, successes: int = 5) -> None:
    """A finished run in the cell's directory, as its ``t2s run`` would have started it
    (with ``epochs``: another number of epochs, i.e. another run), ``successes`` of 10 episodes."""
    from t2s.lifelong.algorithms import algorithm_class
    from t2s.lifelong.sweep import cell_request

    req = cell_request(spec, cell, out)
    config = algorithm_class(req.algo)(req.config, len(req.task_ids), **req.algo_options).config
    if epochs is not None:
        config = config.with_overrides(train={"epochs": epochs})
    run = RunResults(req.suite, req.algo, list(req.task_ids), ["a"], config.to_dict(), req.config.seed, {},
                     finished_tasks=1, algo_options=dict(req.algo_options))
    run.train.append([{"epoch": 1, "loss": 0.1, "seconds": 1800.0, "samples": 10}])  # half an hour each
    run.evaluations.append(Evaluation(0, None, 0, 10, successes, seconds=1800.0))
    run.save(out / cell.name)


def test_a_cell_holding_a_run_with_other_settings_is_never_continued_nor_reported(tmp_path: Path):
    """A finished run with the cell's very settings (e.g. one already measured, copied in) is
    the cell, done; one with other settings is ``mismatched``: left alone and left out."""
    from t2s.lifelong.sweep import SweepSpec, cell_status, finished_runs, open_sweep, run_cells

    spec = open_sweep(tmp_path, SweepSpec(suites=[SMALL_SUITE], algos=["sequential"], seeds=[0, 1],
                                          profile="smoke", tasks=str(SMALL_TASK), data={SMALL_SUITE: "data"}))
    same, other = spec.cells()
    _stored_run(spec, same, tmp_path)
    _stored_run(spec, other, tmp_path, epochs=7)
    done = cell_status(spec, tmp_path, same)
    assert done.state == "done" and done.hours == pytest.approx(1.0)  # its training and evaluation, summed
    mismatched = cell_status(spec, tmp_path, other)
    assert mismatched.state == "mismatched" and "train.epochs: 2 → 7" in mismatched.reason
    before = (tmp_path / other.name / "results.json").read_text()
    assert [s.state for s in run_cells(spec, tmp_path)] == ["done", "mismatched"]  # nothing launched
    assert (tmp_path / other.name / "results.json").read_text() == before
    assert finished_runs(tmp_path) == [tmp_path / same.name]


def test_status_says_how_far_the_unfinished_task_of_a_partial_cell_is(tmp_path: Path):
    import torch

    from t2s.lifelong.config import RunConfig
    from t2s.lifelong.runner import partial_path
    from t2s.lifelong.sweep import SweepSpec, cell_status, open_sweep
    from t2s.lifelong.trainer import EpochStats, TrainProgress

    spec = open_sweep(tmp_path, SweepSpec(suites=[SMALL_SUITE], algos=["sequential"], seeds=[0],
                                          profile="smoke", tasks=str(SMALL_TASK), data={SMALL_SUITE: "data"}))
    cell = spec.cells()[0]
    _stored_run(spec, cell, tmp_path)
    run = RunResults.load(tmp_path / cell.name)
    run.finished_tasks, run.trained_tasks, run.evaluations = 0, 1, []  # trained, killed before its row
    run.save(tmp_path / cell.name)
    status = cell_status(spec, tmp_path, cell)
    assert status.state == "partial" and status.now == "task 1/1: trained, 0/1 of its row evaluated"
    run.trained_tasks = 0  # cut short inside its training instead, after its epoch 3
    run.save(tmp_path / cell.name)
    progress = TrainProgress([EpochStats(e, 0.1, 1.0, 8) for e in (1, 2, 3)], {}, {}, {}, torch.get_rng_state())
    partial_path(tmp_path / cell.name, 0).parent.mkdir(exist_ok=True)
    torch.save({"progress": progress.to_dict()}, partial_path(tmp_path / cell.name, 0))
    epochs = RunConfig.from_dict(run.config).train.epochs
    cut = cell_status(spec, tmp_path, cell)
    assert cut.now == f"task 1/1: epoch 3/{epochs} saved"
    assert cut.hours == pytest.approx(status.hours + 3 / 3600)  # its saved epochs' training counts as stored


def test_status_names_a_stage_of_several_tasks_by_all_of_them():
    """LOTUS's protocol trains tasks 1–6 as one stage: its progress is theirs, not task 6's."""
    import torch

    from t2s.lifelong.config import profile
    from t2s.lifelong.sweep import unfinished_task
    from t2s.lifelong.trainer import EpochStats, TrainProgress

    smoke = profile("smoke")
    run = RunResults("libero_goal", "lotus", list(range(8)), ["x"] * 8, smoke.to_dict(), 0, {},
                     stages=[[0, 1, 2, 3, 4, 5], [6], [7]])
    progress = TrainProgress([EpochStats(1, 0.1, 1.0, 8)], {}, {}, {}, torch.get_rng_state())
    epochs = smoke.train.epochs
    assert unfinished_task(run, (5, progress)) == f"tasks 1–6/8: epoch 1/{epochs} saved"
    run.trained_tasks = 6
    assert unfinished_task(run, None) == "tasks 1–6/8: trained, 0/6 of its row evaluated"
    run.trained_tasks = run.finished_tasks = 6
    assert unfinished_task(run, (6, progress)) == f"task 7/8: epoch 1/{epochs} saved"
    assert unfinished_task(run, None) == "task 7/8: no epoch saved yet"  # its training has just begun


def test_settings_of_a_head_the_policy_does_not_have_make_no_other_run():
    from t2s.lifelong.config import profile

    mse = profile("smoke").with_overrides(policy={"head": "mse"})
    assert mse.differences(mse.with_overrides(policy={"min_std": 1e-4, "modes": 3})) == []
    gmm = profile("smoke").with_overrides(policy={"head": "gmm"})
    assert gmm.differences(gmm.with_overrides(policy={"min_std": 1e-4})) == ["policy.min_std: 0.05 → 0.0001"]
    assert mse.differences(gmm) == ["policy.head: 'mse' → 'gmm'"]


def test_pool_settings_make_another_t2s_run_but_not_another_twin_run():
    from t2s.lifelong.config import profile
    from t2s.models.policy import POOL_ONLY, LinearPolicy, T2SPolicy

    base = profile("smoke")
    other = base.with_overrides(policy={"mu": 0.5, "key_std": 0.3})
    assert base.differences(other, unread=LinearPolicy.unread) == []
    assert base.differences(other, unread=T2SPolicy.unread) == ["policy.mu: 0.9 → 0.5", "policy.key_std: 0.1 → 0.3"]
    softmax = base.with_overrides(policy={"normalisation": "softmax"})  # softmax keys are unit whatever key_std
    assert softmax.differences(softmax.with_overrides(policy={"key_std": 0.3})) == []
    assert set(POOL_ONLY) <= {f for f in base.policy.in_effect()}


def test_status_piped_to_a_log_is_the_whole_table_uncut(capsys):
    from t2s.cli.sweep import print_status
    from t2s.lifelong.sweep import Cell, CellStatus

    reason = "PackNet's prune must be in [0, 1], not 2: rerun with --grid prune=0.75"
    statuses = [CellStatus(Cell("libero_spatial", "m2distill", 2, {"policy": 0.1}, task=9), "running", 0, 1),
                CellStatus(Cell("libero_spatial", "packnet", 2, {"prune": 2}), "failed", reason=reason)]
    print_status(statuses)  # captured: not a terminal, as in `t2s sweep status DIR > log`
    text = capsys.readouterr().out
    assert all(s.cell.name in text for s in statuses)
    assert "│ running " in text and "│ failed " in text and reason in text


def test_hours_left_costs_each_unfinished_cell_as_its_finished_kin_less_what_it_has_stored(capsys):
    from t2s.cli.sweep import print_status
    from t2s.lifelong.sweep import Cell, CellStatus, hours_left

    def cell(algo: str, seed: int, suite: str = "libero_goal") -> Cell:
        return Cell(suite, algo, seed)

    statuses = [CellStatus(cell("t2s", 0), "done", hours=1.0), CellStatus(cell("t2s", 1), "done", hours=3.0),
                CellStatus(cell("t2s", 2), "done", hours=2.5),  # median 2.5
                CellStatus(cell("t2s", 3), "partial", hours=0.5, projected=9.0),  # 2.0 left: kin before itself
                CellStatus(cell("t2s", 4), "pending"),  # 2.5
                CellStatus(cell("t2s", 5), "partial", hours=4.0),  # already past its kin: 0, not negative
                CellStatus(cell("t2s", 6), "mismatched", hours=9.0),  # never run as the cell
                CellStatus(cell("t2s", 0, "libero_object"), "pending"),  # another suite: no finished kin
                CellStatus(cell("sequential", 0), "failed", hours=0.2),  # no finished kin, nothing evaluated
                CellStatus(cell("ewc", 0), "running", hours=2.0, projected=8.5)]  # no kin: its own projection
    assert hours_left(statuses) == [0.0, 0.0, 0.0, pytest.approx(2.0), pytest.approx(2.5), 0.0, 0.0, None, None,
                                    pytest.approx(6.5)]
    print_status(statuses)
    text = " ".join(capsys.readouterr().out.split())  # rich wraps lines at the terminal's width
    assert "about 11.0 cell-hours left for the 4 unfinished cell(s) costed" in text
    assert "2 more with nothing to go by" in text
    assert "≈ 6.5" in text


def _lifelong_results(tasks: int, finished: int, train_s: list[float], evaluations: list[Evaluation],
                      stages: list[list[int]] | None = None) -> RunResults:
    from t2s.lifelong.config import profile

    config = profile("smoke").with_overrides(train={"epochs": 4}, eval={"every": 0})
    run = RunResults("libero_goal", "sequential", list(range(tasks)), ["x"] * tasks, config.to_dict(), 0, {},
                     finished_tasks=finished, trained_tasks=len(train_s), stages=stages or [])
    run.train = [[{"epoch": e, "loss": 0.1, "seconds": s / 4, "samples": 1} for e in range(1, 5)] for s in train_s]
    run.evaluations = evaluations
    return run


def test_a_cell_projects_its_own_hours_from_its_stored_costs_and_the_protocol():
    """Three tasks, eval.every=0 (each task evaluated after its last epoch, that evaluation copied
    into its row): after two finished tasks the projection is exact for a run that keeps costing
    what it cost so far; earlier tasks costed as rolled out until one has been evaluated."""
    from t2s.lifelong.sweep import projected_hours

    def own(k: int, s: float) -> list[Evaluation]:
        return [Evaluation(k, 4, k, 10, 5, seconds=s), Evaluation(k, None, k, 10, 5, seconds=0.0,
                                                                  reused_from={"after_task": k, "epoch": 4})]

    done_two = [*own(0, 600.0), *own(1, 600.0), Evaluation(1, None, 0, 10, 0, seconds=1200.0)]
    run = _lifelong_results(3, 2, [1800.0, 1800.0], done_two)
    # 3 tasks × 1800 s training + 3 × 2 own evaluations averaging 300 s + 3 earlier ones at 1200 s
    assert projected_hours(run, None) == pytest.approx((3 * 1800 + 6 * 300 + 3 * 1200) / 3600)

    first = _lifelong_results(3, 1, [1800.0], own(0, 600.0))  # no earlier task evaluated yet: as rolled out
    assert projected_hours(first, None) == pytest.approx((3 * 1800 + 6 * 300 + 3 * 600) / 3600)

    assert projected_hours(_lifelong_results(3, 0, [], []), None) is None  # nothing evaluated

    # LOTUS's protocol in small: tasks 0–1 together (3600 s, each evaluated once after it, 200 s),
    # then task 2 trained (1800 s, its last epoch rolled out, 300 s, and copied) with task 0 evaluated after it
    base = [Evaluation(1, None, t, 10, 5, seconds=200.0) for t in (0, 1)]
    after_2 = [*own(2, 300.0), Evaluation(2, None, 0, 10, 0, seconds=500.0)]
    staged = _lifelong_results(4, 2, [3600.0, 1800.0], [*base, *after_2], stages=[[0, 1], [2], [3]])
    # training: both stored, task 3 as task 2; own evaluations: 2 × 1 at 200 s for the base stage, then
    # 2 per one-task stage (eval.every=0: the last epoch and after it) at 150 s; 2 + 3 earlier ones at 500 s
    assert projected_hours(staged, None) == pytest.approx((3600 + 2 * 1800 + 400 + 2 * 300 + 5 * 500) / 3600)


def test_choose_takes_the_highest_auc_off_the_reported_states_a_tie_going_to_the_nearest_value(cli, tmp_path: Path):
    from t2s.lifelong.selection import choose_option
    from t2s.lifelong.sweep import SweepSpec, open_sweep

    def sweep(out: Path, successes: dict[float, int | None], overrides: list[str]) -> Path:
        """A sweep over M2Distill's policy weight whose cell of weight w succeeded successes[w] of 10 times
        (None: not run yet)."""
        spec = open_sweep(out, SweepSpec(suites=[SMALL_SUITE], algos=["m2distill"], seeds=[0], profile="smoke",
                                         tasks=str(SMALL_TASK), grid={"policy": list(successes)},
                                         overrides=overrides, data={SMALL_SUITE: "data"}))
        for cell in spec.cells():
            if (n := successes[cell.options["policy"]]) is not None:
                _stored_run(spec, cell, out, successes=n)
        return out

    held_out = ["eval.first_state=20"]
    tie = sweep(tmp_path / "tie", {0.1: 5, 1: 7, 10: 7}, held_out)
    choice = choose_option(tie, "policy", near=1)
    assert choice.chosen == 1 and choice.mean(10) == pytest.approx(0.7) and choice.states.start == 20
    with pytest.raises(T2SError, match="tie at AUC 70.0"):
        choose_option(tie, "policy")  # no rule to break it: refused, not guessed
    clear = choose_option(sweep(tmp_path / "clear", {0.1: 8, 1: 7, 10: 1}, held_out), "policy", near=1)
    assert clear.chosen == 0.1
    # each value's AUC with its episode noise: 8 and 7 of 10 overlap, 8 and 1 of 10 do not
    (low8, high8), (low7, high7), (low1, high1) = (clear.intervals[v] for v in (0.1, 1, 10))
    assert low8 <= 0.8 <= high8 and low7 < high8 and high1 < low8
    with pytest.raises(T2SError, match="which include the reported runs'"):
        choose_option(sweep(tmp_path / "reported", {0.1: 8, 1: 7}, []), "policy", near=1)
    with pytest.raises(T2SError, match="1 cell.* not finished"):
        choose_option(sweep(tmp_path / "part", {0.1: 8, 1: None}, held_out), "policy", near=1)
    printed = cli("sweep", "choose", str(tie), "--option", "policy", "--near", "1")
    assert printed.returncode == 0, printed.stderr
    said = " ".join(printed.stdout.split())
    assert "chosen: policy=1 " in said and "episode interval" in said
    assert "m2distill's is 0.1): run it with --algo-option policy=1" in said  # not the default: set it
    said = " ".join(cli("sweep", "choose", str(tmp_path / "clear"), "--option", "policy").stdout.split())
    assert "chosen: policy=0.1 " in said and "it is the default already: `--algos m2distill` runs it" in said
