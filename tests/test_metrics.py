"""FWT / NBT / AUC against matrices computed by hand, and the ways to read a run's diagonal."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from t2s import T2SError
from t2s.lifelong.metrics import compute, libero_curve_score
from t2s.lifelong.results import Evaluation, RunResults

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
    assert json.loads(cli("metrics", str(tmp_path), "--diag", "epoch1", "--json").stdout)["fwt"] == pytest.approx(0.3)
    wrong = cli("metrics", str(plain), "--diag", "epoch1")
    assert wrong.returncode == 2 and "results.json" in wrong.stderr and "Traceback" not in wrong.stderr
