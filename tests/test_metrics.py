"""FWT / NBT / AUC against matrices computed by hand, the ways to read a run's diagonal, and
their episode-noise intervals."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from t2s import T2SError
from t2s.lifelong.bootstrap import interval, resample
from t2s.lifelong.metrics import compute, libero_curve_score
from t2s.lifelong.results import Evaluation, RunResults
from t2s.report.summary import row_intervals

THREE = [[0.8, None, None], [0.6, 0.9, None], [0.4, 0.7, 1.0]]


def test_three_tasks_by_hand():
    m = compute(THREE)
    assert m.fwt == pytest.approx((0.8 + 0.9 + 1.0) / 3)
    # NBT_0 = mean(0.8-0.6, 0.8-0.4) = 0.3; NBT_1 = 0.9-0.7 = 0.2; the last task has none
    assert [t.nbt for t in m.per_task] == [pytest.approx(0.3), pytest.approx(0.2), None]
    assert m.nbt == pytest.approx(0.25)
    # AUC_0 = (0.8+0.6+0.4)/3, AUC_1 = (0.9+0.7)/2, AUC_2 = 1.0
    assert [t.auc for t in m.per_task] == [pytest.approx(0.6), pytest.approx(0.8), pytest.approx(1.0)]
    assert m.auc == pytest.approx(0.8)


def test_improving_old_tasks_gives_negative_nbt():
    m = compute([[0.5, None], [0.7, 0.6]])
    assert (m.fwt, m.nbt, m.auc) == (pytest.approx(0.55), pytest.approx(-0.2), pytest.approx(0.6))


def test_a_replaced_diagonal_changes_fwt_nbt_and_auc():
    m = compute(THREE, diag=[0.2, 0.5, 0.9], diag_name="epoch1")
    assert m.fwt == pytest.approx(1.6 / 3) and m.diag == "epoch1"
    assert m.per_task[0].nbt == pytest.approx(((0.2 - 0.6) + (0.2 - 0.4)) / 2)
    assert m.per_task[1].auc == pytest.approx((0.5 + 0.7) / 2)


@pytest.mark.parametrize("bad, message", [
    ([[0.5, 0.1], [0.7, 0.6]], "above the diagonal"),
    ([[0.5, None], [None, 0.6]], "row 1, column 0"),
    ([[50.0]], "fractions"),
    ([[0.5, None]], "square"),
])
def test_malformed_matrices_are_refused(bad, message):
    with pytest.raises(T2SError, match=message):
        compute(bad)


def test_libero_reading_counts_points_after_the_best_at_the_best():
    assert libero_curve_score([0.2, 0.6, 0.4, 0.5]) == pytest.approx((0.2 + 0.6 * 3) / 4)


def _run() -> RunResults:
    run = RunResults("libero_goal", "t2s", [8, 3], ["a", "b"], {}, 0, {}, finished_tasks=2)
    for after, epoch, task, s in [(0, 1, 0, 4), (0, 5, 0, 8), (0, None, 0, 8), (1, 1, 1, 2), (1, 5, 1, 9),
                                  (1, None, 0, 6), (1, None, 1, 9)]:
        run.evaluations.append(Evaluation(after, epoch, task, 10, s))
    return run


def test_run_results_give_matrix_and_each_diagonal(tmp_path: Path):
    run = _run()
    assert run.matrix() == [[0.8, None], [0.6, 0.9]]
    assert run.metrics("epoch1").fwt == pytest.approx(0.3)
    assert run.metrics("libero").fwt == pytest.approx(((0.4 + 0.8) / 2 + (0.2 + 0.9) / 2) / 2)
    run.save(tmp_path)
    assert RunResults.load(tmp_path).matrix() == run.matrix()


def test_cli_reads_runs_and_plain_matrices(cli, tmp_path: Path):
    plain = tmp_path / "m.json"
    plain.write_text(json.dumps({"success_matrix": THREE}))
    out = cli("metrics", str(plain), "--json")
    assert out.returncode == 0, out.stderr
    data = json.loads(out.stdout)
    assert data["nbt"] == pytest.approx(0.25) and data["diag"] == "final" and len(data["per_task"]) == 3
    table = cli("metrics", str(plain))
    assert "25.0" in table.stdout and "80.0" in table.stdout  # percentages
    _run().save(tmp_path)
    of_run = json.loads(cli("metrics", str(tmp_path), "--diag", "epoch1", "--json").stdout)
    assert of_run["fwt"] == pytest.approx(0.3)
    assert of_run["time"]["rolled_out"] == 7 and of_run["time"]["copied"] == 0 and data["time"] is None
    assert "7 evaluations rolled out" in cli("metrics", str(tmp_path)).stdout
    wrong = cli("metrics", str(plain), "--diag", "epoch1")
    assert wrong.returncode == 2 and "results.json" in wrong.stderr and "Traceback" not in wrong.stderr


def _lifelong(episodes: int, rates: list[list[float]], copies: bool = False) -> RunResults:
    """A finished run with these final rows (and epoch-1 evaluations at half the diagonal); with
    ``copies``, every later evaluation of a task copies its first one, as T2S's frozen tasks do."""
    run = RunResults("libero_goal", "t2s", list(range(len(rates))), ["x"] * len(rates), {}, 0, {},
                     finished_tasks=len(rates))
    for i, row in enumerate(rates):
        run.evaluations.append(Evaluation(i, 1, i, episodes, round(episodes * row[i] / 2)))
        for j in range(i + 1):
            copy = copies and j < i  # the source's outcome, as a copy has it
            rate = rates[j][j] if copy else row[j]
            run.evaluations.append(Evaluation(i, None, j, episodes, round(episodes * rate),
                                              reused_from={"after_task": j, "epoch": None} if copy else None))
    return run


ROWS = [[0.8], [0.7, 0.5], [0.6, 0.4, 0.9]]


def test_episode_resamples_draw_each_count_again_and_keep_the_run_otherwise():
    run = _lifelong(10, ROWS)
    draws = resample(run, draws=400)
    counts = np.array([[e.successes for e in d.evaluations] for d in draws])
    assert counts.min() >= 0 and counts.max() <= 10 and len({tuple(c) for c in counts}) > 300
    assert all(d.task_ids == run.task_ids and d.finished_tasks == run.finished_tasks for d in draws)
    # Binomial(episodes, rate): the resampled FWT is centred on the run's own
    assert np.mean([d.metrics().fwt for d in draws]) == pytest.approx(run.metrics().fwt, abs=0.02)
    again = resample(run, draws=400)
    assert [d.evaluations for d in again] == [d.evaluations for d in draws]  # seeded by the run's identity
    other = _lifelong(10, ROWS)
    other.seed = 1
    assert [d.evaluations for d in resample(other, draws=400)] != [d.evaluations for d in draws]


def test_a_copied_evaluation_is_one_draw_with_its_source_so_frozen_tasks_never_forget_in_a_resample():
    run = _lifelong(10, ROWS, copies=True)
    assert run.metrics().nbt == 0
    for d in resample(run, draws=200):
        assert d.metrics().nbt == 0 and d.matrix()[2][0] == d.matrix()[0][0]
    assert row_intervals(resample(run), "final")[1] == (0.0, 0.0)
    fingerprinted = _lifelong(10, ROWS)  # copies as runs record them now: the same fingerprint
    for e in fingerprinted.evaluations:
        e.fingerprint = f"task{e.task}" if e.epoch is None else f"task{e.task}-epoch{e.epoch}"
    assert row_intervals(resample(fingerprinted), "final")[1] == (0.0, 0.0)


def test_episode_intervals_hold_the_value_narrow_with_more_episodes_and_vanish_at_certain_rates():
    few, many = (row_intervals(resample(_lifelong(n, ROWS)), "final") for n in (10, 100))
    fwt = _lifelong(10, ROWS).metrics().fwt
    for bounds in (few, many):
        assert bounds[0][0] < fwt < bounds[0][1]
    for narrow, wide in zip(many, few):
        assert narrow[1] - narrow[0] < wide[1] - wide[0]
    certain = row_intervals(resample(_lifelong(10, [[1.0], [0.0, 1.0]])), "final")
    assert certain == [(1.0, 1.0), (1.0, 1.0), (0.75, 0.75)]  # every episode a success or a failure
    assert np.isnan(interval([])).all()  # no values, no interval


def test_cli_gives_a_runs_episode_interval_and_none_for_a_plain_matrix(cli, tmp_path: Path):
    _lifelong(10, ROWS).save(tmp_path)
    data = json.loads(cli("metrics", str(tmp_path), "--json").stdout)
    low, high = data["episode_interval"]["fwt"]
    assert low < data["fwt"] < high and data["episode_interval"]["nbt"] is not None
    assert "episode interval" in cli("metrics", str(tmp_path)).stdout
    plain = tmp_path / "m.json"
    plain.write_text(json.dumps({"success_matrix": THREE}))
    assert json.loads(cli("metrics", str(plain), "--json").stdout)["episode_interval"] is None
