"""``report.md``: Table I of the paper from stored runs, each run's matrix and plots; one-task
runs (single-task success) in a table of their own (``t2s.report.single_task``).

A report keeps a copy of every run it reads (``REPORT/runs/NN_…/results.json``), so it can be
written again with newer code, or its runs reported beside new ones, after the run
directories themselves are gone (``t2s report REPORT [RUN…]``).
"""

from __future__ import annotations

import contextlib
import json
from collections import defaultdict
from pathlib import Path

from t2s import T2SError
from t2s.files import write_text
from t2s.lifelong.algorithms import algorithm_class
from t2s.lifelong.bootstrap import DRAWS, resample
from t2s.lifelong.config import RunConfig
from t2s.lifelong.metrics import DIAGS
from t2s.lifelong.results import RESULTS_FILE, RunResults, eval_states, results_file, stage_label
from t2s.report import plots
from t2s.report.ablations import ablations_md
from t2s.report.paper import NOTE as PAPER_NOTE
from t2s.report.paper import TABLE_I, paper_cells
from t2s.report.sanity import sanity_md
from t2s.report.single_task import is_single_task, single_task_md
from t2s.report.summary import (
    DIAG_MEANINGS,
    mean_se,
    row_intervals,
    row_labels,
    row_values,
    run_record,
    trainable_tokens,
)

SUITE_ORDER = ("libero_object", "libero_goal", "libero_spatial")
RUNS_DIR = "runs"  # REPORT/runs/<name>/results.json: the report's copy of each run it read


def _cell(values: list[float | None], bounds: tuple[float, float] | None = None) -> str:
    """Mean ± SE over runs in %; a single run's value with its episode-noise interval, if given."""
    percents = [100 * v for v in values if v is not None]
    if not percents:
        return "–"
    mean, se = mean_se(percents)
    if len(percents) > 1:
        return f"{mean:.1f} ± {se:.1f}"
    return f"{mean:.1f}" if bounds is None else f"{mean:.1f} {_bracket(bounds)}"


def _bracket(bounds: tuple[float, float]) -> str:
    return f"[{100 * bounds[0]:.0f}, {100 * bounds[1]:.0f}]"


def _noise_md(run: RunResults, intervals: dict[str, list[tuple[float, float] | None]]) -> list[str]:
    """A run's FWT / NBT / AUC under each reading with their episode-noise intervals: Table I
    gives a row of several seeds as mean ± SE, so each seed's own numbers are here."""
    if run.joint:
        return []
    readings = []
    for diag, bounds in intervals.items():
        values = row_values(run, diag)
        if values[0] is None:
            continue
        cells = ["–" if v is None or b is None else f"{100 * v:.1f} {_bracket(b)}" for v, b in zip(values, bounds)]
        readings.append(f"{diag} {' / '.join(cells)}")
    staged = [stage_label(g) for g in run.stage_groups() if len(g) > 1]
    over = f" They are over stages: tasks {', '.join(staged)} count as one, the mean of its tasks." if staged else ""
    return [f"FWT / NBT / AUC, each with its 95 % episode-noise interval: {'; '.join(readings)}.{over}", ""]


def table_one(runs: list[RunResults], diag: str,
              intervals: list[dict[str, list[tuple[float, float] | None]]] | None = None) -> str:
    """Markdown table: algorithms as rows, FWT / NBT / AUC per suite, mean ± SE over runs (a row
    of one run: its value and, from ``intervals`` (per run, per diag), its episode-noise
    interval); after each algorithm's rows, the paper's numbers for it (``t2s.report.paper``)."""
    groups: dict[tuple[str, str], list[int]] = defaultdict(list)
    base: dict[str, str] = {}  # row label -> the algorithm it runs
    profiles = {run.config.get("profile") for run in runs}
    for index, (run, label) in enumerate(zip(runs, row_labels(runs))):  # other options, orders or profiles: other rows
        row = label + (f" · {run.config.get('profile')}" if len(profiles) > 1 else "")
        groups[(row, run.suite)].append(index)
        base[row] = run.algo
    values = [row_values(run, diag) for run in runs]
    suites = sorted({s for _, s in groups}, key=lambda s: (SUITE_ORDER.index(s) if s in SUITE_ORDER else 9, s))
    rows = sorted(base, key=lambda r: (base[r], r))
    header = "| algorithm | " + " | ".join(f"{s} FWT ↑ | NBT ↓ | AUC ↑" for s in suites) + " |"
    lines = [header, "|---|" + "---|---|---|" * len(suites)]
    for i, row in enumerate(rows):
        cells = []
        for suite in suites:
            found = groups.get((row, suite), [])
            if not found:
                cells += ["", "", ""]
                continue
            bounds = intervals[found[0]][diag] if intervals and len(found) == 1 else [None] * 3
            cells += [_cell([values[r][k] for r in found], bounds[k]) for k in range(3)]
            cells[-3] += f" (n={len(found)})" if len(found) > 1 else ""
        lines.append(f"| {row} | " + " | ".join(cells) + " |")
        last_of_algo = i + 1 == len(rows) or base[rows[i + 1]] != base[row]
        if last_of_algo and base[row] in TABLE_I:
            paper = [cell for suite in suites for cell in paper_cells(base[row], suite)]
            lines.append(f"| *paper: {base[row]}* | " + " | ".join(f"*{c}*" for c in paper) + " |")
    return "\n".join(lines)


def _ledger_md(run_dirs: list[Path], runs: list[RunResults]) -> list[str]:
    """Where each run's time went: what a sweep's cells cost, for planning the next one."""
    lines = ["| run | training min | evaluation min | evaluations rolled out | copied | total min |",
             "|---|---|---|---|---|---|"]
    for run_dir, run in zip(run_dirs, runs):
        ledger = run.time_ledger()
        lines.append(f"| `{run_dir}` | {ledger['training_s'] / 60:.1f} | {ledger['evaluation_s'] / 60:.1f} | "
                     f"{ledger['rolled_out']} | {ledger['copied']} | "
                     f"{(ledger['training_s'] + ledger['evaluation_s']) / 60:.1f} |")
    return ["## Time ledger", "", "Summed from each run's stored timings (across resumed sessions too).", "",
            *lines, ""]


def _matrix_md(run: RunResults) -> str:
    matrix = run.matrix()
    lines = ["| after \\ task | " + " | ".join(str(j + 1) for j in range(len(matrix))) + " |",
             "|---|" + "---|" * len(matrix)]
    for label, i in run.filled_rows():
        lines.append(f"| {label} | " + " | ".join("" if v is None else f"{100 * v:.0f}" for v in matrix[i]) + " |")
    return "\n".join(lines)


def _tokens_md(run: RunResults) -> list[str]:
    """T2S: how much of each task's network it trained, beside the paper's claim."""
    tokens = trainable_tokens(run)
    if tokens is None:
        return []
    per_task = tokens["per_task"]
    header = "| task | " + " | ".join(str(t["task"] + 1) for t in per_task) + " | mean | paper |"
    lines = [header, "|---|" + "---|" * (len(per_task) + 2)]
    for key, label in (("trainable_of_active", "trained / active tokens %"), ("trainable_of_pool", "trained / pool %")):
        cells = [f"{100 * t[key]:.1f}" for t in per_task]
        lines.append(f"| {label} | " + " | ".join(cells) + f" | {100 * tokens['mean'][key]:.1f} | "
                     f"{100 * tokens['paper_mean']:.0f} (unspecified which) |")
    note = (f"The paper does not say which share its {100 * tokens['paper_mean']:.0f} % is. Fresh tokens are "
            f"disjoint across tasks, so the mean trained / pool share is at most 1/{len(per_task)}, and the first "
            "task trains all its active tokens: over several tasks only the pool share can come near it.")
    return ["Trainable tokens per task, summed over all Pattention layers:", "", *lines, "", note, ""]


def _capacity_md(policy: dict) -> list[str]:
    """Per map: one T2S task's tokens, active parameters and rank bound beside the twin's."""
    from t2s.models.capacity import capacity
    from t2s.models.policy import PolicyConfig

    try:
        rows = capacity(PolicyConfig.stored(policy))
    except (TypeError, T2SError):  # a config of another t2s version
        return []
    lines = ["| map | d_in → d_out | T2S tokens j | T2S active params | T2S rank ≤ | twin | twin params | twin rank |",
             "|---|---|---|---|---|---|---|---|"]
    lines += [f"| {r.name} | {r.d_in} → {r.d_out} | {r.t2s_tokens} | {r.t2s_parameters:,} | {r.t2s_rank} | "
              f"{r.twin_kind} | {r.twin_parameters:,} | {r.twin_rank} |" for r in rows]
    lines.append(f"| all | | {sum(r.t2s_tokens for r in rows)} | {sum(r.t2s_parameters for r in rows):,} | | | "
                 f"{sum(r.twin_parameters for r in rows):,} | |")
    return lines


def _invariant_md(run: RunResults) -> list[str]:
    """T2S's own audit: were the earlier tasks' outputs bit-identical after each new task?"""
    audit = run.extra.get("earlier_tasks_unchanged")
    if not audit:
        return []
    changed = [int(k) + 1 for k, same in audit.items() if not same]
    checked = f"after tasks {', '.join(str(int(k) + 1) for k in audit)}"
    if changed:
        return [f"**No-forgetting audit FAILED**: earlier tasks' outputs changed while learning task(s) "
                f"{changed} (checked {checked}); this is a bug, please report it.", ""]
    samples = run.config.get("policy", {}).get("head") == "gmm" and not run.config.get("eval", {}).get("greedy")
    why = ("so a change in an earlier task's success comes from the evaluation (the sampling head's actions, drawn "
           "afresh at each evaluation), not from forgetting" if samples else
           "and with this deterministic head each earlier task's later evaluations repeat its first one exactly")
    return [f"No-forgetting audit: every earlier task's outputs on a fixed probe batch were bit-identical "
            f"{checked}, {why}.", ""]


def _discovery_md(run: RunResults) -> list[str]:
    """LOTUS's skill discovery: skills found, and per task the skills its segments use."""
    found = run.extra.get("lotus_discovery")
    if not found:
        return []
    per_task = "; ".join(f"task {int(t) + 1}: skills {row['skills']}, mean segment {row['mean_segment_length']:.0f}"
                         for t, row in found["tasks"].items())
    return [f"Skill discovery (LOTUS): {found['skills']} skills from {found['segments']} segments (mean length "
            f"{found['mean_segment_length']:.0f} steps); {per_task}.", ""]


def write_report(run_dirs: list[Path], out: Path) -> Path:
    """Write ``out/report.md``, ``out/report.json`` and the plots of every run; returns the report's path."""
    if not run_dirs:
        raise T2SError("give at least one run directory")
    runs = [RunResults.load(d) for d in run_dirs]
    unfinished = [str(d) for d, r in zip(run_dirs, runs) if r.finished_tasks < len(r.task_ids)]
    if unfinished:
        raise T2SError(f"unfinished run(s): {', '.join(unfinished)}; finish them with `t2s run --resume RUN`")
    _check_no_run_twice(run_dirs, runs)
    _check_averaged_runs_agree(run_dirs, runs)
    out = Path(out)
    _check_kept_runs_included(runs, out)
    out.mkdir(parents=True, exist_ok=True)
    names = [_run_name(i, run) for i, run in enumerate(runs)]
    by_name = {name: run for name, run in zip(names, runs) if not is_single_task(run)}
    lifelong = list(by_name.values())
    draws = {name: resample(run) for name, run in by_name.items()}  # episode noise (t2s.lifelong.bootstrap)
    intervals = {name: {diag: row_intervals(d, diag) for diag in DIAGS} for name, d in draws.items()}
    parts = [
        "# t2s report", "",
        "Success rates in %. FWT, NBT and AUC under each reading of the diagonal r[m][m] (`t2s metrics "
        "--diag`); the off-diagonal entries are always the evaluations after each task was finished. NBT "
        "averages tasks 1..M−1; mean ± standard error where several runs share suite, algorithm, its "
        "options and profile; a row of one run gives in brackets its 95 % episode-noise interval "
        f"({DRAWS} bootstrap resamples of every evaluation's episodes: how far the same policies' "
        "numbers move on other episodes; blind to training noise, which only several seeds show). "
        "Multitask rows give the mean final success in the FWT column (no transfer metrics). " + PAPER_NOTE, "",
    ]
    for diag in DIAGS if lifelong else ():
        parts += [f"### Diagonal `{diag}`: {DIAG_MEANINGS[diag]}", "",
                  table_one(lifelong, diag, list(intervals.values())), ""]
    parts += sanity_md(lifelong, list(draws.values()))
    parts += single_task_md(runs)
    parts += _single_task_runs_md(run_dirs, runs)
    for name, run_dir, run in zip(names, run_dirs, runs):
        if is_single_task(run):
            continue
        drawn = [plots.success_matrix(run, out / f"{name}_matrix.png"),
                 plots.learning_curves(run, out / f"{name}_curves.png"),
                 plots.token_usage(run, out / f"{name}_tokens.png")]
        figures = [figure for figure in drawn if figure]
        config = run.config
        parts += [
            f"## {run.label} on {run.suite}, seed {run.seed}", "",
            f"Run `{run_dir}`; profile `{config['profile']}`, {config['train']['epochs']} epochs, "
            f"{config['eval']['episodes']} episodes per evaluation (max {config['eval']['max_steps']} steps"
            f"{_states(config['eval'])}); "
            f"each task ended with {_selection(config)}; "
            f"task order {run.task_ids}; t2s commit `{run.provenance.get('git_commit')}`.", "",
            *[f"**Warning**: {message}." for message in run.warnings], *([""] if run.warnings else []),
            _matrix_md(run), "",
            *_noise_md(run, intervals[name]),
            *_tokens_md(run),
            *_invariant_md(run),
            *_discovery_md(run),
            run.cost_note(), "",
            *[f"![{f.stem}]({f.name})" for f in figures], "",
        ]
    policies = {json.dumps(r.config.get("policy"), sort_keys=True) for r in runs if r.config.get("policy")}
    for policy in sorted(policies):
        table = _capacity_md(json.loads(policy))
        if table:
            parts += ["## Capacity of one task's network, per map", "",
                      "T2S: a task's j tokens (key + value each) are its active parameters; its output lies in "
                      "the span of its j value tokens. The `nn.Linear` twin of the baselines, same sizes. Policy "
                      f"config `{policy}`.", "", *table, ""]
    parts += ablations_md(lifelong, out)
    parts += _ledger_md(run_dirs, runs)
    _store_runs(run_dirs, names, out)
    path = out / "report.md"
    write_text(path, "\n".join(parts) + "\n")
    records = [{**run_record(d, r, intervals.get(name)), "stored": f"{RUNS_DIR}/{name}/{RESULTS_FILE}"}
               for name, d, r in zip(names, run_dirs, runs)]
    write_text(out / "report.json", json.dumps({"runs": records, "diags": DIAG_MEANINGS,
                                                        "paper_table_i": TABLE_I}, indent=1) + "\n")
    return path


def stored_runs(report_dir: Path) -> list[Path] | None:
    """The runs a report directory keeps, in its order; None if ``report_dir`` is not a report."""
    runs = Path(report_dir) / RUNS_DIR
    if not ((Path(report_dir) / "report.json").is_file() and runs.is_dir()):
        return None
    kept = [d for d in runs.iterdir() if (d / RESULTS_FILE).is_file()]
    return sorted(kept, key=lambda d: (int(d.name.split("_")[0]) if d.name.split("_")[0].isdigit() else 0, d.name))


def with_runs_for_their_copies(run_dirs: list[Path], copies: set[Path]) -> list[Path]:
    """``run_dirs`` with each report's copy (one of ``copies``) that is given beside the run it
    copies replaced, in its place, by that run, and the run's own place dropped.

    A report extended with a sweep that is still filling keeps copies of the cells it read last
    time; the cells themselves are as new as any copy (a resume appends), so they are the ones
    to read. Two run directories of one run are left as they are (`write_report` refuses them).
    """
    identity = {d: RunResults.load(d).identity() for d in run_dirs}
    live = {identity[d]: d for d in run_dirs if d not in copies}
    substitutes = {live[identity[d]] for d in run_dirs if d in copies and identity[d] in live}
    return [live.get(identity[d], d) if d in copies else d for d in run_dirs if d in copies or d not in substitutes]


def _run_name(index: int, run: RunResults) -> str:
    task = f"_task{run.task_ids[0]}" if is_single_task(run) else ""
    return f"{index + 1:02d}_{run.suite}_{run.algo}{task}_seed{run.seed}"


def _check_kept_runs_included(runs: list[RunResults], out: Path) -> None:
    """Refuse, before anything is written, to drop a run ``out`` keeps that this report leaves out:
    it may be the only copy left of a run whose directory is gone. A kept run is included when
    one of ``runs`` has its ``identity`` (the same run, perhaps saved again since)."""
    included = {run.identity() for run in runs}
    dropped = [d for d in stored_runs(out) or [] if RunResults.load(d).identity() not in included]
    if dropped:
        raise T2SError(
            f"{out} already keeps run(s) this report leaves out: {', '.join(d.name for d in dropped)} "
            f"(maybe their only copy); add {out} to the runs to report them again, or choose another --out"
        )


def _store_runs(run_dirs: list[Path], names: list[str], out: Path) -> None:
    """Copy each run's results.json into ``out/runs``, byte for byte; then drop the copies no
    name now holds (each is one of these runs, saved earlier: ``_check_kept_runs_included``)."""
    old = stored_runs(out) or []
    for name, run_dir in zip(names, run_dirs):
        write_text(out / RUNS_DIR / name / RESULTS_FILE, results_file(run_dir).read_text(encoding="utf-8"))
    for stale in (d for d in old if d.name not in names):
        (stale / RESULTS_FILE).unlink()
        with contextlib.suppress(OSError):  # left as it is if someone put other files there
            stale.rmdir()


def _check_no_run_twice(run_dirs: list[Path], runs: list[RunResults]) -> None:
    """One run given twice (its directory and a report's copy of it) would count as two seeds."""
    first_seen: dict[str, Path] = {}
    for run_dir, run in zip(run_dirs, runs):
        key = run.identity()
        if key in first_seen:
            raise T2SError(f"{first_seen[key]} and {run_dir} are the same run (or copies of it, saved at other "
                           "times): give it once")
        first_seen[key] = run_dir


def _check_averaged_runs_agree(run_dirs: list[Path], runs: list[RunResults]) -> None:
    """Refuse to average runs as seeds of one method when they differ in another setting.

    The tables average every run of a suite, row (method, options, task order), profile and
    kind (lifelong or one task) as seeds; a run with another setting in effect — a ``--set``, or
    an older run from before a default changed — would be averaged in unseen.
    """
    groups: dict[tuple, list[int]] = defaultdict(list)
    for i, (run, label) in enumerate(zip(runs, row_labels(runs))):
        kind = ("one task", run.task_ids[0]) if is_single_task(run) else ("lifelong",)
        groups[(run.suite, label, run.config.get("profile"), kind)].append(i)
    for members in groups.values():
        first = members[0]
        for i in members[1:]:
            apart = _settings_apart(runs[first], runs[i])
            if apart:
                raise T2SError(
                    f"{run_dirs[first]} and {run_dirs[i]} are runs of {runs[i].label} on {runs[i].suite} that differ "
                    f"in {'; '.join(apart)}: a report averages such runs as seeds of one setting; report them "
                    "separately (one `t2s report` each)"
                )


def _settings_apart(a: RunResults, b: RunResults) -> list[str]:
    """``setting: a's → b's`` for each setting in effect that differs, seeds aside."""
    seeds = ("seed", "policy.seed")
    try:
        config_a, config_b = RunConfig.from_dict(a.config), RunConfig.from_dict(b.config)
    except T2SError:  # stored by a version this one cannot resolve: compare them as stored
        flat_a, flat_b = _flat(a.config), _flat(b.config)
        return [f"{k}: {flat_a.get(k)!r} → {flat_b.get(k)!r}" for k in sorted(flat_a.keys() | flat_b.keys())
                if k not in seeds and flat_a.get(k) != flat_b.get(k)]
    return [d for d in config_a.differences(config_b, _unread(a, config_a)) if d.split(":")[0] not in seeds]


def _flat(config: dict, prefix: str = "") -> dict[str, object]:
    out: dict[str, object] = {}
    for key, value in config.items():
        out.update(_flat(value, f"{prefix}{key}.") if isinstance(value, dict) else {f"{prefix}{key}": value})
    return out


def _unread(run: RunResults, config: RunConfig) -> tuple[str, ...]:
    """The policy settings the run's algorithm never reads (``Algorithm.unread``); none if it cannot be built here."""
    try:
        return algorithm_class(run.algo)(config, len(run.task_ids), **run.options_ran).unread
    except T2SError:  # a user's algorithm not importable here: compare every setting
        return ()


def _single_task_runs_md(run_dirs: list[Path], runs: list[RunResults]) -> list[str]:
    """One line per one-task run (its matrix is its one number): where it is and how it ran."""
    lines = [f"- `{d}`: {r.label} on {r.suite} task {r.task_ids[0]}, seed {r.seed}, {100 * r.rate(0, 0):.0f} % "
             f"of {r.config['eval']['episodes']} episodes{_states(r.config['eval'])}; profile "
             f"`{r.config['profile']}`; commit `{r.provenance.get('git_commit')}`; {r.cost_note()}"
             for d, r in zip(run_dirs, runs) if is_single_task(r)]
    return ["One-task runs:", "", *lines, ""] if lines else []


def _states(evaluation: dict) -> str:
    states = eval_states(evaluation)
    return f", init states {states.start}–{states.stop - 1}" if states.start else ""


def _selection(config: dict) -> str:
    select = config["eval"].get("select")
    if select == "last":
        return "its last epoch's weights (`eval.select=last`: no number selected on the states it is reported on)"
    if select == "libero":
        return ("the best of its in-training evaluations from epoch 0 on (`eval.select=libero`, LIBERO's rule: "
                "selected on the very init states it is reported on)")
    if config["eval"].get("keep_best"):
        return "the best of its in-training evaluations (older t2s, `eval.keep_best`: selected on the reported states)"
    return "its last epoch's weights"
