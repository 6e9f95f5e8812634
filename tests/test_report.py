"""Reports: Table I with mean ± standard error over seeds, matrices, and PNGs that parse."""

from __future__ import annotations

import json
import re
from pathlib import Path

import matplotlib.image as mpimg
import pytest

from t2s import T2SError
from t2s.lifelong.results import Evaluation, RunResults
from t2s.report import write_report
from t2s.report.plots import stage_ends, stage_losses


def _run(tmp: Path, name: str, algo: str, seed: int, rates: list[list[float]], tokens: bool = False,
         audit: dict[str, bool] | None = None, options: dict | None = None, policy: dict | None = None,
         task_ids: tuple[int, int] = (8, 3), demos: tuple[str, str] | None = None,
         contents: tuple[str, str] | None = None) -> Path:
    """A finished two-task run with the given success matrix (epoch-1 evaluations too), which
    learned from demo files of these SHA-256s (None: a run from before they were recorded),
    whose contents have the SHA-256s ``contents`` (None: a run from before those)."""
    config = {"profile": "smoke", "train": {"epochs": 2}, "eval": {"episodes": 10, "max_steps": 30},
              **({"policy": policy} if policy else {})}
    run = RunResults("libero_goal", algo, list(task_ids), ["a", "b"], config, seed, {"git_commit": "abc"},
                     finished_tasks=2, algo_options=options or {},
                     data_spec={"seed": 0, "action_noise": 0.1, "expert_revision": 1},
                     features=[{"path": "", "key": "", "source_sha256": sha, "source_content_sha256": content}
                               for sha, content in zip(demos or (), contents or (None, None))])
    for i, row in enumerate(rates):
        run.train.append([{"epoch": 1, "loss": 0.1, "seconds": 120.0, "samples": 100}])
        run.evaluations.append(Evaluation(i, 1, i, 10, round(10 * row[i] / 2), seconds=60.0))
        for j in range(i + 1):
            run.evaluations.append(Evaluation(i, None, j, 10, round(10 * row[j]), seconds=60.0))
    if algo == "t2s":  # task 1's row copied task 0's first final evaluation, as T2S runs do
        run.evaluations[-2] = Evaluation(1, None, 0, 10, round(10 * rates[1][0]),
                                         reused_from={"after_task": 0, "epoch": None})
    if tokens:
        layer = {"task": 0, "shared": 0, "specific": 4, "trainable_fraction": 1.0, "pool_fraction": 0.5}
        later = {"task": 1, "shared": 2, "specific": 2, "trainable_fraction": 0.5, "pool_fraction": 0.25}
        run.extra = {"tokens": {"0": {"proprio": layer, "head_map": layer},
                                "1": {"proprio": later, "head_map": later}}}
    if audit is not None:
        run.extra["earlier_tasks_unchanged"] = audit
    if algo == "sequential":
        run.warnings = ["task 2 ('b'): its demos take up to 550 steps"]
    run.save(tmp / name)
    return tmp / name


def _plain(text: str) -> str:
    """``text`` without the episode-noise intervals after single runs' cells."""
    return re.sub(r" \[-?\d+, -?\d+\]", "", text)


def _run_sections(text: str) -> list[str]:
    """The report's per-run sections, in order."""
    return [part for part in text.split("\n## ")[1:] if ", seed " in part.splitlines()[0]]


def test_report_averages_seeds_and_writes_every_plot(tmp_path: Path):
    runs = [
        _run(tmp_path, "t2s0", "t2s", 0, [[0.8], [0.8, 0.9]], tokens=True),
        _run(tmp_path, "t2s1", "t2s", 1, [[0.6], [0.6, 0.7]], tokens=True),
        _run(tmp_path, "seq", "sequential", 0, [[0.9], [0.1, 0.9]]),
    ]
    path = write_report(runs, tmp_path / "report")
    text = path.read_text()
    # FWT: seeds 0 and 1 give 85 and 65 -> mean 75, standard error 10; NBT 0 for both
    assert "| t2s | 75.0 ± 10.0 (n=2) | 0.0 ± 0.0 | " in text
    assert "| sequential | 90.0 | 80.0 | 70.0 |" in _plain(text)  # AUC: mean((90+10)/2, 90)
    sections = _run_sections(text)
    assert "Training 4 min; evaluation 4 min for the 4 evaluations rolled out; 1 of 5 evaluations were copied" \
        in sections[0]
    assert "Training 4 min; evaluation 5 min for the 5 evaluations rolled out." in sections[2]
    assert "**Warning**: task 2 ('b'): its demos take up to 550 steps." in sections[2]
    assert "Warning" not in sections[0]
    pngs = sorted((tmp_path / "report").glob("*.png"))
    assert len(pngs) == 3 * 2 + 2, [p.name for p in pngs]  # matrix + curves each, tokens for T2S
    for png in pngs:
        assert png.name in text
        assert mpimg.imread(png).shape[0] > 100
    assert stage_losses(RunResults.load(runs[0])) == {"1": [0.1], "2": [0.1]}  # one loss curve a task
    curves = mpimg.imread(next(p for p in pngs if p.name.endswith("_curves.png")))
    assert curves.shape[1] > 1.5 * curves.shape[0]  # success and loss side by side


def test_a_stage_that_trains_on_after_its_last_evaluation_ends_where_the_matrix_says(tmp_path: Path):
    """PackNet retrains after pruning: its stage's end is the diagonal, epochs after the curve."""
    run = RunResults.load(_run(tmp_path, "packnet", "packnet", 0, [[0.8], [0.8, 0.9]]))
    run.train[1] += [{"epoch": 2, "loss": 0.05, "seconds": 60.0, "samples": 100}]  # task 2 retrained one epoch
    assert [e.epoch for e in run.curve(1)] == [1]
    assert stage_ends(run) == {0: (1, 80.0), 1: (2, 90.0)}
    joint = RunResults.load(_run(tmp_path, "multitask", "multitask", 0, [[0.8], [0.8, 0.9]]))
    joint.joint, joint.stages = True, [[0, 1]]
    assert stage_ends(joint) == {}  # a joint stage's curve is not one task's


def test_report_states_the_no_forgetting_audit_and_flags_a_failed_one(tmp_path: Path):
    kept = _run(tmp_path, "kept", "t2s", 0, [[0.8], [0.8, 0.9]], tokens=True, audit={"1": True})
    broken = _run(tmp_path, "broken", "t2s", 1, [[0.8], [0.2, 0.9]], tokens=True, audit={"1": False})
    sections = _run_sections(write_report([kept, broken], tmp_path / "report").read_text())
    assert "bit-identical after tasks 2" in sections[0] and "FAILED" not in sections[0]
    assert "audit FAILED" in sections[1] and "task(s) [2]" in sections[1]


def test_unfinished_runs_are_refused(tmp_path: Path):
    run = RunResults("libero_goal", "t2s", [8, 3], ["a", "b"], {}, 0, {}, finished_tasks=1)
    run.save(tmp_path / "half")
    with pytest.raises(T2SError, match="--resume"):
        write_report([tmp_path / "half"], tmp_path / "out")


def test_report_json_records_every_run_with_every_diagonal_reading(tmp_path: Path):
    t2s = _run(tmp_path, "t2s0", "t2s", 0, [[0.8], [0.8, 0.9]], tokens=True)
    seq = _run(tmp_path, "seq", "sequential", 0, [[0.9], [0.1, 0.9]])
    path = write_report([t2s, seq], tmp_path / "report")
    text = path.read_text()
    for diag in ("final", "epoch1", "libero"):
        assert f"### Diagonal `{diag}`" in text
    data = json.loads((tmp_path / "report" / "report.json").read_text())
    first, second = data["runs"]
    assert (first["suite"], first["algorithm"], first["seed"], first["profile"], first["commit"]) == \
        ("libero_goal", "t2s", 0, "smoke", "abc")
    assert first["config"]["train"]["epochs"] == 2 and first["episodes_per_evaluation"] == 10
    assert first["data_spec"] == {"seed": 0, "action_noise": 0.1, "expert_revision": 1}
    assert first["success_matrix"] == [[0.8, None], [0.8, 0.9]]
    # final diagonal 0.8, 0.9; epoch-1 evaluations hold half of it (4/10, 4/10 rounded down from 4.5)
    assert first["metrics"]["final"]["fwt"] == pytest.approx(0.85)
    assert first["metrics"]["epoch1"]["fwt"] == pytest.approx((0.4 + 0.4) / 2)
    assert first["metrics"]["epoch1"]["nbt"] == pytest.approx(0.4 - 0.8)
    assert set(first["metrics"]["libero"]) == {"fwt", "nbt", "auc"}
    # tokens: task 1 trains all 8 of its active tokens (of 16 in the pools), task 2 trains 4
    tokens = first["trainable_tokens"]
    assert [t["trainable_of_active"] for t in tokens["per_task"]] == [1.0, 0.5]
    assert [t["trainable_of_pool"] for t in tokens["per_task"]] == [0.5, 0.25]
    assert tokens["mean"] == {"trainable_of_active": 0.75, "trainable_of_pool": 0.375}
    assert "| trained / active tokens % | 100.0 | 50.0 | 75.0 |" in text
    assert "trainable_tokens" not in second and second["metrics"]["final"]["nbt"] == pytest.approx(0.8)


def test_report_sets_each_maps_capacity_beside_the_twins(tmp_path: Path):
    from t2s.lifelong.config import profile

    run = _run(tmp_path, "t2s0", "t2s", 0, [[0.8], [0.8, 0.9]], tokens=True)
    stored = RunResults.load(run)
    stored.config = {**profile("laptop").to_dict(), "eval": {**profile("laptop").to_dict()["eval"]}}
    stored.save(run)
    text = write_report([run], tmp_path / "report").read_text()
    # laptop: q/k/v/out use 64 tokens for 128 → 128 (rank ≤ 64), the twin's Linear(128, 128) is full rank
    assert "| transformer.blocks.0.attn.q | 128 → 128 | 64 | 16,384 | 64 | Linear | 16,512 | 128 |" in text
    assert "| head_map | 128 → 56 | 512 | 94,208 | 56 | MLP(512) | 94,776 | 56 |" in text


def test_runs_with_other_algorithm_options_are_other_rows_never_averaged(tmp_path: Path):
    runs = [_run(tmp_path, "mu09", "t2s", 0, [[0.8], [0.8, 0.9]]),
            _run(tmp_path, "mu05", "t2s", 0, [[0.4], [0.4, 0.5]], options={"mu": 0.5})]
    text = write_report(runs, tmp_path / "report").read_text()
    assert "| t2s | 85.0 | 0.0 |" in _plain(text) and "| t2s (mu=0.5) | 45.0 | 0.0 |" in _plain(text)
    assert "## t2s (mu=0.5) on libero_goal, seed 0" in text
    records = json.loads((tmp_path / "report" / "report.json").read_text())["runs"]
    assert [r["algo_options"] for r in records] == [{}, {"mu": 0.5}]


def test_runs_of_one_method_that_differ_in_a_setting_are_refused_not_averaged_as_seeds(tmp_path: Path):
    from t2s.lifelong.config import profile

    def stored(policy: dict) -> dict:
        config = profile("smoke").with_overrides(policy=policy).to_dict()
        del config["policy"]["key_std"]  # as runs from before the setting existed
        return config

    def run(name: str, algo: str, seed: int, config: dict) -> Path:
        path = _run(tmp_path, name, algo, seed, [[0.8], [0.8, 0.9]])
        results = RunResults.load(path)
        results.config = config
        results.save(path)
        return path

    old = stored({})
    new = profile("smoke").to_dict()
    # The twin reads no pool setting: an old and a new SEQUENTIAL run are two seeds of one setting.
    assert "(n=2)" in write_report([run("seq_old", "sequential", 0, old), run("seq_new", "sequential", 1, new)],
                                   tmp_path / "seq").read_text()
    # Two T2S runs whose keys were drawn differently are not.
    with pytest.raises(T2SError, match=r"t2s_new .* differ in policy.key_std: 0.02 → 0.1.*report them separately"):
        write_report([run("t2s_old", "t2s", 0, old), run("t2s_new", "t2s", 1, new)], tmp_path / "t2s")


def test_the_papers_numbers_follow_each_algorithms_rows_and_a_ledger_says_where_time_went(tmp_path: Path):
    runs = [_run(tmp_path, "t2s_mu", "t2s", 0, [[0.8], [0.8, 0.9]], options={"mu": 0.5}),
            _run(tmp_path, "t2s", "t2s", 0, [[0.8], [0.8, 0.9]]),
            _run(tmp_path, "seq", "sequential", 0, [[0.9], [0.1, 0.9]]),
            _run(tmp_path, "mine", "my_method", 0, [[0.5], [0.5, 0.5]])]
    path = write_report(runs, tmp_path / "report")
    table = path.read_text().split("### Diagonal `final`")[1].split("###")[0]
    rows = [line.split(" | ")[0].removeprefix("| ") for line in table.splitlines() if line.startswith("| ")]
    # the paper's row once after all of an algorithm's rows; none for an algorithm it does not have
    assert rows[1:] == ["my_method", "sequential", "*paper: sequential*", "t2s", "t2s (mu=0.5)", "*paper: t2s*"]
    assert "| *paper: t2s* | *84.0 ± 1.0* | *-1.0 ± 2.0* | *70.0 ± 2.0* |" in table  # libero_goal
    ledger = path.read_text().split("## Time ledger")[1]
    assert f"| `{runs[2]}` | 4.0 | 5.0 | 5 | 0 | 9.0 |" in ledger  # 2 epochs × 2 min; 5 evaluations × 1 min
    assert f"| `{runs[1]}` | 4.0 | 4.0 | 4 | 1 | 8.0 |" in ledger
    data = json.loads((tmp_path / "report" / "report.json").read_text())
    assert data["paper_table_i"]["er"]["libero_spatial"] == [[65, 3], [27, 3], [56, 1]]
    assert data["runs"][2]["time"] == {"training_s": 240.0, "evaluation_s": 300.0, "rolled_out": 5, "copied": 0}


def test_ablations_compare_runs_that_differ_in_one_setting_with_a_table_and_a_figure_each(tmp_path: Path):
    usual = {"mu": 0.9, "guidance": "language"}
    runs = [_run(tmp_path, "s0", "t2s", 0, [[0.8], [0.8, 0.9]], tokens=True, policy=usual),
            _run(tmp_path, "s1", "t2s", 1, [[0.6], [0.6, 0.7]], tokens=True, policy=usual),
            # as a sweep's --grid makes them: the option, and the setting it puts in the config
            _run(tmp_path, "mu", "t2s", 0, [[0.4], [0.4, 0.5]], tokens=True, policy={**usual, "mu": 0.5},
                 options={"mu": 0.5}),
            _run(tmp_path, "naive", "t2s", 0, [[0.2], [0.2, 0.3]], tokens=True, policy={**usual, "guidance": "naive"},
                 options={"naive_tokens": True}),
            _run(tmp_path, "order", "t2s", 0, [[1.0], [1.0, 1.0]], tokens=True, policy=usual, task_ids=(3, 8)),
            # μ 0.5 with naive tokens differs in two settings: in no ablation
            _run(tmp_path, "both", "t2s", 0, [[0.0], [0.0, 0.0]], tokens=True, policy={"mu": 0.5, "guidance": "naive"},
                 options={"mu": 0.5, "naive_tokens": True}),
            _run(tmp_path, "seq", "sequential", 0, [[0.9], [0.1, 0.9]])]
    text = write_report(runs, tmp_path / "report").read_text()
    final = text.split("### Diagonal `final`")[1].split("###")[0]
    # Table I keeps the ablations apart: the other order is not a second seed of the usual one.
    assert "| t2s | 75.0 ± 10.0 (n=2) |" in final and "| t2s · order 3,8 | 100.0 [100, 100] |" in final
    section = text.split("## Ablations (T2S)")[1].split("## Time ledger")[0]
    mu = section.split("### libero_goal: mu")[1].split("###")[0]
    # final FWT: the usual runs 85 and 65 -> 75 ± 10; μ 0.5: 45 (the run with two changes left out)
    assert "| 0.5 | 1 | " in mu and "| 0.9 | 2 | " in mu
    assert mu.split("| 0.9 | 2 | ")[1].split(" | ")[3] == "75.0 ± 10.0"
    assert mu.split("| 0.5 | 1 | ")[1].split(" | ")[3] == "45.0 ± 0.0"
    guidance = section.split("### libero_goal: guidance")[1].split("###")[0]
    assert "| language | 2 |" in guidance and "| naive | 1 |" in guidance
    order = section.split("### libero_goal: order")[1]
    assert "| 8,3 | 2 |" in order and "| 3,8 | 1 |" in order  # the task ids in the order learnt
    for name in ("ablation_libero_goal_mu", "ablation_libero_goal_guidance", "ablation_libero_goal_tokens",
                 "ablation_libero_goal_order"):
        png = tmp_path / "report" / f"{name}.png"
        assert f"({png.name})" in section and mpimg.imread(png).shape[0] > 100


def test_sanity_checks_mark_what_holds_and_what_contradicts_the_paper(tmp_path: Path):
    runs = [_run(tmp_path, "seq", "sequential", 0, [[0.9], [0.1, 0.9]]),   # NBT 80
            _run(tmp_path, "er", "er", 0, [[0.6], [0.5, 0.6]]),            # NBT 10, FWT 60
            _run(tmp_path, "ewc", "ewc", 0, [[0.9], [0.9, 0.9]]),          # NBT 0, FWT 90: beats er
            _run(tmp_path, "mu", "t2s", 0, [[0.0], [0.0, 0.0]], options={"mu": 0.5})]  # an ablation: left out
    text = write_report(runs, tmp_path / "report").read_text()
    section = text.split("## Sanity checks")[1].split("\n## ")[0]
    assert "- ✓ er forgets less than sequential: NBT 10.0 vs 80.0" in section
    # the paper (libero_goal): er's NBT 36 ± 1 beats ewc's 48 ± 3, its AUC 47 beats 6; ewc's FWT 32 is below er's 53
    assert "- ✗ paper: er better than ewc on FWT (53 vs 32); here 60.0 vs 90.0" in section
    assert "- ✗ paper: er better than ewc on NBT (36 vs 48); here 10.0 vs 0.0" in section
    assert "- ✗ paper: sequential better than ewc on FWT (55 vs 32); here 90.0 vs 90.0" in section  # a tie is no order
    assert "- ✓ paper: er better than sequential on NBT (36 vs 70); here 10.0 vs 80.0" in section
    assert "er better than sequential on FWT" not in section and "sequential better than er on FWT" not in section
    assert "t2s" not in section and "multitask" not in section


def test_a_single_runs_cells_carry_its_episode_noise_and_each_check_says_if_a_difference_exceeds_it(tmp_path: Path):
    runs = [_run(tmp_path, "seq", "sequential", 0, [[0.9], [0.1, 0.9]]),   # NBT 80, FWT 90
            _run(tmp_path, "er", "er", 0, [[0.6], [0.5, 0.6]]),            # NBT 10
            _run(tmp_path, "ewc", "ewc", 0, [[0.9], [0.9, 0.9]]),          # FWT 90: a tie with sequential
            _run(tmp_path, "t2s0", "t2s", 0, [[0.8], [0.8, 0.9]]),
            _run(tmp_path, "t2s1", "t2s", 1, [[0.6], [0.6, 0.7]])]
    text = write_report(runs, tmp_path / "report").read_text()
    final = text.split("### Diagonal `final`")[1].split("###")[0]
    cells = re.search(r"\| sequential \| 90\.0 \[(\d+), (\d+)\] \| 80\.0 \[(\d+), (\d+)\] \| 70\.0 \[(\d+), (\d+)\] \|",
                      final)
    assert cells, final
    bounds = [int(v) for v in cells.groups()]
    for (low, high), value in zip(zip(bounds[::2], bounds[1::2]), (90, 80, 70)):
        assert low <= value <= high and low < high  # ten episodes of a 90 % task are not certain
    assert "| t2s | 75.0 ± 10.0 (n=2) | 0.0 ± 0.0 | " in final  # seeds: their standard error instead
    section = text.split("## Sanity checks")[1].split("\n## ")[0]
    assert "- ✓ er forgets less than sequential: NBT 10.0 vs 80.0 (beyond episode noise" in section
    assert "- ✗ paper: sequential better than ewc on FWT (55 vs 32); here 90.0 vs 90.0 (within episode noise" in section
    # T2S's task-1 evaluation after task 2 copies the first one: one draw, so its NBT never moves
    t2s_section = next(part for part in _run_sections(text) if part.startswith("t2s on libero_goal, seed 0"))
    assert "final 85.0 [" in t2s_section and "/ 0.0 [0, 0] /" in t2s_section
    records = json.loads((tmp_path / "report" / "report.json").read_text())["runs"]
    for record in records:
        for diag, metrics in record["metrics"].items():
            low, high = record["episode_intervals"][diag]["fwt"]
            assert low <= metrics["fwt"] <= high


def test_sanity_checks_that_every_run_learned_from_the_same_demos(tmp_path: Path):
    same = ("a" * 64, "b" * 64)
    runs = [_run(tmp_path, "seq", "sequential", 0, [[0.9], [0.1, 0.9]], demos=same),
            _run(tmp_path, "t2s", "t2s", 0, [[0.9], [0.9, 0.9]], demos=same),
            _run(tmp_path, "old", "er", 0, [[0.9], [0.5, 0.9]])]  # no hashes recorded: not compared
    section = write_report(runs, tmp_path / "same").read_text().split("## Sanity checks")[1]
    assert "- ✓ all 2 runs learned each task from the same demo file" in section
    runs.append(_run(tmp_path, "other", "er", 1, [[0.9], [0.5, 0.9]], demos=("a" * 64, "c" * 64)))
    section = write_report(runs, tmp_path / "differ").read_text().split("## Sanity checks")[1]
    assert "- ✗ the runs did not all learn from the same demo files" in section
    assert "task 3: sequential seed 0, t2s seed 0 (bbbbbbbb) / er seed 1 (cccccccc)" in section
    assert "task 8" not in section.split("\n- ")[1]  # task 8's file is the same in every run


def test_demos_made_again_are_the_same_demos_by_content(tmp_path: Path):
    """Regenerated at another commit, equal demos differ as files but not in content."""
    content = ("1" * 64, "2" * 64)
    runs = [_run(tmp_path, "seq", "sequential", 0, [[0.9], [0.1, 0.9]], demos=("a" * 64, "b" * 64), contents=content),
            _run(tmp_path, "t2s", "t2s", 0, [[0.9], [0.9, 0.9]], demos=("c" * 64, "d" * 64), contents=content)]
    section = write_report(runs, tmp_path / "same").read_text().split("## Sanity checks")[1]
    assert "- ✓ all 2 runs learned each task from the same demos" in section
    runs.append(_run(tmp_path, "er", "er", 0, [[0.9], [0.5, 0.9]], demos=("a" * 64, "b" * 64),
                     contents=("1" * 64, "3" * 64)))
    section = write_report(runs, tmp_path / "differ").read_text().split("## Sanity checks")[1]
    assert "- ✗ the runs did not all learn from the same demos: task 3:" in section
    assert "(33333333)" in section and "compared as files" not in section
    runs.append(_run(tmp_path, "old", "ewc", 0, [[0.9], [0.5, 0.9]], demos=("a" * 64, "b" * 64)))  # no content hash
    section = write_report(runs, tmp_path / "files").read_text().split("## Sanity checks")[1]
    assert "- ✗ the runs did not all learn from the same demo files (compared as files" in section


def _single(tmp: Path, name: str, algo: str, seed: int, task: int, successes: list[bool],
            success_steps: int = 10) -> Path:
    """A finished one-task run (a cell of ``t2s sweep --each-task``) whose episode i, from init
    state i, succeeded as ``successes[i]`` (in ``success_steps`` steps; a failure at the cap, 30)."""
    config = {"profile": "smoke", "train": {"epochs": 2}, "eval": {"episodes": len(successes), "max_steps": 30}}
    run = RunResults("libero_goal", algo, [task], ["a"], config, seed, {"git_commit": "abc"}, finished_tasks=1)
    run.train.append([{"epoch": 2, "loss": 0.1, "seconds": 60.0, "samples": 100}])
    episodes = [{"episode": i, "seed": i, "success": ok, "steps": success_steps if ok else 30,
                 "failure": "" if ok else "timeout"}
                for i, ok in enumerate(successes)]
    rolled = Evaluation(0, 2, 0, len(successes), sum(successes), episode_results=episodes, seconds=30.0)
    run.evaluations += [rolled, Evaluation(0, None, 0, len(successes), sum(successes), episode_results=episodes,
                                           reused_from={"after_task": 0, "epoch": 2})]
    run.save(tmp / name)
    return tmp / name


def test_one_task_runs_get_a_single_task_table_beside_the_lifelong_diagonal_not_table_one(tmp_path: Path):
    """20 episodes alone, 10 (states 0–9) lifelong: the gap counts the one-task episodes of states 0–9 only."""
    ok, ko = [True], [False]
    singles = [_single(tmp_path, "t3s0", "t2s", 0, 3, ok * 10 + ok * 6 + ko * 4, 25),  # 80 %, 100 % on states 0–9
               _single(tmp_path, "t3s1", "t2s", 1, 3, ok * 6 + ko * 4 + ok * 6 + ko * 4, 20),  # 60 %, 60 %
               _single(tmp_path, "t8s0", "t2s", 0, 8, ok * 9 + ko + ok * 9 + ko),  # 90 %, 90 %
               _single(tmp_path, "q3s0", "sequential", 0, 3, ok * 14 + ko * 6)]  # 70 %
    lifelong = _run(tmp_path, "t2s", "t2s", 0, [[0.8], [0.8, 0.9]])  # task 8 first (80 %), then task 3 (90 %)
    text = write_report([*singles, lifelong], tmp_path / "report").read_text()
    table_one = _plain(text.split("## Single-task success")[0])
    assert "| t2s | 85.0 | " in table_one and "| sequential |" not in table_one  # one-task runs never averaged in
    assert "One-task runs of libero_goal roll out init states 0–19." in text
    assert ("| libero_goal task | sequential single | t2s single | t2s lifelong | t2s single on states 0–9 | t2s Δ |"
            in text)
    assert "| 3 | 70 | 70 ± 10 (n=2) | 90 | 80 ± 20 (n=2) | +10 |" in text
    assert "| 8 |  | 90 | 80 | 90 | -10 |" in text
    # sequential has no run of task 8: the means compare every column on task 3, and say so
    assert "| mean over tasks 3 | 70.0 | 70.0 | 90.0 | 80.0 | 10.0 |" in text
    alone = write_report([singles[0], singles[2]], tmp_path / "alone").read_text()
    assert "| mean over tasks | 85.0 |" in alone  # (80 + 90) / 2
    # Steps to success over both seeds' successes: 12 in 20 steps, 16 in 25: the median is 25 (the mean 23).
    assert "| 3 | 10 (max 10) of 30 | 25 (max 25) of 30 |" in text and "| 8 |  | 10 (max 10) of 30 |" in text
    assert len(_run_sections(text)) == 1  # the lifelong run's; each one-task run is one line
    assert f"- `{singles[1]}`: t2s on libero_goal task 3, seed 1, 60 % of 20 episodes" in text


def test_a_report_keeps_its_runs_so_it_can_be_rewritten_and_extended_without_them(tmp_path: Path):
    import shutil

    from conftest import run_cli

    t2s = _run(tmp_path, "t2s0", "t2s", 0, [[0.8], [0.8, 0.9]], tokens=True)
    seq = _run(tmp_path, "seq", "sequential", 0, [[0.9], [0.1, 0.9]])
    first = write_report([t2s, seq], tmp_path / "report").read_text()
    kept = sorted(p.name for p in (tmp_path / "report" / "runs").iterdir())
    assert kept == ["01_libero_goal_t2s_seed0", "02_libero_goal_sequential_seed0"]
    assert (tmp_path / "report/runs" / kept[0] / "results.json").read_bytes() == (t2s / "results.json").read_bytes()
    shutil.rmtree(t2s)
    shutil.rmtree(seq)
    # rewritten in place from its own copies: the same tables
    done = run_cli("report", str(tmp_path / "report"))
    assert done.returncode == 0, done.stderr
    assert _tables(first) == _tables((tmp_path / "report" / "report.md").read_text())
    # extended: its runs beside a new one, in a new report; the new run is the third seed-0 row
    er = _run(tmp_path, "er", "er", 0, [[0.9], [0.7, 0.9]])
    done = run_cli("report", str(tmp_path / "report"), str(er), "--out", str(tmp_path / "more"))
    assert done.returncode == 0, done.stderr
    text = (tmp_path / "more" / "report.md").read_text()
    assert all(row in _plain(text) for row in ("| t2s | 85.0 |", "| sequential | 90.0 |", "| er | 90.0 |"))
    assert len(list((tmp_path / "more" / "runs").iterdir())) == 3


def test_a_report_never_drops_a_run_it_keeps_nor_counts_one_run_twice(tmp_path: Path):
    t2s = _run(tmp_path, "t2s0", "t2s", 0, [[0.8], [0.8, 0.9]], tokens=True)
    seq = _run(tmp_path, "seq", "sequential", 0, [[0.9], [0.1, 0.9]])
    before = write_report([t2s, seq], tmp_path / "report").read_text()
    with pytest.raises(T2SError, match="keeps run.* this report leaves out: 02_libero_goal_sequential_seed0"):
        write_report([t2s], tmp_path / "report")
    assert (tmp_path / "report" / "report.md").read_text() == before  # refused before writing anything
    assert (tmp_path / "report/runs/02_libero_goal_sequential_seed0/results.json").is_file()
    with pytest.raises(T2SError, match="are the same run"):
        write_report([t2s, tmp_path / "report/runs/01_libero_goal_t2s_seed0"], tmp_path / "other")
    # the same run saved again (a resume records itself): still the same run, and it replaces its copy
    resumed = RunResults.load(t2s)
    resumed.provenance["resumed"] = [{"at_task": 2, "git_commit": "def"}]
    resumed.save(t2s)
    with pytest.raises(T2SError, match="are the same run"):
        write_report([t2s, tmp_path / "report/runs/01_libero_goal_t2s_seed0"], tmp_path / "other")
    write_report([t2s, seq], tmp_path / "report")
    assert RunResults.load(tmp_path / "report/runs/01_libero_goal_t2s_seed0").provenance["resumed"]


def _tables(text: str) -> list[str]:
    """The report's table rows, less the lines naming where each run was read from."""
    return [line for line in text.splitlines() if line.startswith("|") and "`" not in line]


def test_a_joint_run_shows_the_one_row_it_filled_and_its_loss_but_no_success_curve(tmp_path: Path):
    config = {"profile": "smoke", "train": {"epochs": 2}, "eval": {"episodes": 10, "max_steps": 30}}
    run = RunResults("libero_goal", "multitask", [8, 3, 5], ["a", "b", "c"], config, 0, {"git_commit": "abc"},
                     finished_tasks=3, joint=True, stages=[[0, 1, 2]])
    run.train.append([{"epoch": 1, "loss": 0.1, "seconds": 120.0, "samples": 300}])
    run.evaluations += [Evaluation(2, None, j, 10, successes, seconds=60.0) for j, successes in enumerate((4, 10, 7))]
    run.save(tmp_path / "mt")
    report = write_report([tmp_path / "mt"], tmp_path / "report")
    text = report.read_text()
    assert "| 1–3 | 40 | 100 | 70 |" in text
    assert "| 1 |  |" not in text and "| 3 | 40" not in text  # no empty rows, nor a row named after one task
    assert "| multitask | 70.0 | – | – |" in _plain(text)  # its mean final success, no transfer metrics
    assert stage_losses(run) == {"1–3": [0.1]}  # one stage, labelled by its tasks
    curves = mpimg.imread(next(report.parent.glob("*_curves.png")))
    assert curves.shape[0] > 0.5 * curves.shape[1]  # the loss panel alone: no evaluation during training to plot
    height, width = mpimg.imread(next(report.parent.glob("*_matrix.png"))).shape[:2]
    assert height < width  # one row of three tasks: wider than tall


def test_a_report_extended_with_a_run_it_keeps_a_copy_of_reads_the_run_in_the_copys_place(tmp_path: Path):
    import shutil

    from conftest import run_cli

    t2s = _run(tmp_path, "t2s0", "t2s", 0, [[0.8], [0.8, 0.9]], tokens=True)
    seq = _run(tmp_path, "seq", "sequential", 0, [[0.9], [0.1, 0.9]])
    write_report([t2s, seq], tmp_path / "report")
    resumed = RunResults.load(t2s)  # the run went on after the report copied it (a sweep's cell, say)
    resumed.provenance["resumed"] = [{"at_task": 2, "git_commit": "def"}]
    resumed.save(t2s)
    er = _run(tmp_path, "er", "er", 0, [[0.9], [0.7, 0.9]])
    done = run_cli("report", str(tmp_path / "report"), str(er), str(t2s), "--out", str(tmp_path / "report"))
    assert done.returncode == 0, done.stderr
    kept = sorted(p.name for p in (tmp_path / "report" / "runs").iterdir())
    assert kept == ["01_libero_goal_t2s_seed0", "02_libero_goal_sequential_seed0", "03_libero_goal_er_seed0"]
    assert RunResults.load(tmp_path / "report/runs/01_libero_goal_t2s_seed0").provenance["resumed"]
    # two directories of one run are still refused: neither is a report's copy
    shutil.copytree(t2s, tmp_path / "t2s_copied")
    done = run_cli("report", str(t2s), str(tmp_path / "t2s_copied"), "--out", str(tmp_path / "other"))
    assert done.returncode != 0 and "are the same run" in done.stdout + done.stderr
