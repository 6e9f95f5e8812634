"""Capacity plan: what the paper's whole grid costs, from the costs finished runs measured.

Reads finished runs — run directories, or report directories standing for the runs they keep
(``REPORT/runs/*/results.json``, which outlive the runs' own directories) — for their seconds
per training epoch, seconds per rolled-out evaluation episode and evaluations rolled out or
copied, and projects the wall time
of the grid — 3 suites × 7 methods × 3 seeds, plus the paper's ablations on one suite (μ 0.1
and 0.5, task-id guidance, naive per-task tokens, one shuffled order; 3 seeds each) — on one
machine like the measuring one and on N Ray nodes of that size (one cell per node at a time,
cells independent: ``t2s sweep --ray``).

Each algorithm's cell costs what its measured run cost (the median cell when several runs of
it are given); an algorithm without a measured run costs what its nearest measured kin cost
(``KIN``: the same training loop and the same evaluations rolled out) and the table says so.
Only finished lifelong runs count. Writes benchmarks/results/capacity_plan.md; what that file
holds from the line ``NOTES_MARKER`` on is written by hand (measurements from runs that are gone)
and is kept.

Run:  .venv/bin/python benchmarks/capacity_plan.py RUN_OR_REPORT_DIR [...] [--nodes 1,4,16]
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
from pathlib import Path

from t2s.files import write_text
from t2s.lifelong.results import RunResults
from t2s.report.report import stored_runs
from t2s.report.single_task import is_single_task

RESULTS = Path(__file__).resolve().parent / "results"
METHODS = ("sequential", "ewc", "er", "packnet", "multitask", "m2distill", "lotus", "t2s")
SUITES, SEEDS = 3, 3
ABLATION_T2S_CELLS = 5 * SEEDS  # μ 0.1, μ 0.5, task-id guidance, naive tokens, a shuffled order
#: The line after which capacity_plan.md is hand-written and kept across reruns.
NOTES_MARKER = "<!-- notes below are written by hand; capacity_plan.py keeps them -->"
#: Whose cost an unmeasured method is projected from, nearest first: EWC trains and evaluates as
#: SEQUENTIAL does (plus one Fisher pass a task); M2Distill and LOTUS replay as ER does (plus a
#: teacher's forward, or a skill library). Everything else falls back on SEQUENTIAL, which rolls
#: out every evaluation: an upper bound for the methods that copy some (T2S, PackNet).
KIN = {"ewc": ("sequential",), "m2distill": ("er", "sequential"), "lotus": ("er", "sequential"),
       "packnet": ("sequential",), "multitask": ("sequential",), "er": ("sequential",), "t2s": ("sequential",),
       "sequential": ()}


def cell_cost(run: RunResults) -> dict[str, float]:
    """Hours of one finished run: training, evaluation, and their sum; plus the unit costs."""
    ledger = run.time_ledger()
    # Each stage's median epoch × its epochs: an epoch during which the run was paused or shared the
    # cores is an outlier, not a cost, while stages differ for real (longer demos, LOTUS's skills).
    train_s = sum(statistics.median(e["seconds"] for e in stage) * len(stage) for stage in run.train if stage)
    s_per_epoch = train_s / max(sum(map(len, run.train)), 1)
    rolled = [e for e in run.evaluations if e.reused_from is None]
    episodes = sum(e.episodes for e in rolled)
    return {"train_h": train_s / 3600, "eval_h": ledger["evaluation_s"] / 3600,
            "total_h": (train_s + ledger["evaluation_s"]) / 3600, "s_per_epoch": s_per_epoch,
            "s_per_episode": ledger["evaluation_s"] / max(episodes, 1),
            "rolled_out": ledger["rolled_out"], "copied": ledger["copied"]}


def lifelong_runs(paths: list[Path]) -> list[tuple[Path, RunResults]]:
    """Each path's run, or every lifelong run a report directory keeps; an unfinished run is refused."""
    found = []
    for path in paths:
        for run_dir in stored_runs(path) or [path]:
            run = RunResults.load(run_dir)
            if run.finished_tasks < len(run.task_ids):
                raise SystemExit(f"unfinished run: {run_dir}")
            if not is_single_task(run):
                found.append((run_dir, run))
    return found


def method_costs(runs: list[tuple[Path, RunResults]]) -> dict[str, tuple[dict[str, float], str]]:
    """Each method's cell cost and where it comes from: its median measured run, else its kin's."""
    by_method: dict[str, list[tuple[Path, RunResults]]] = {}
    for run_dir, run in runs:
        by_method.setdefault(run.algo, []).append((run_dir, run))
    measured = {}
    for method, method_runs in by_method.items():
        costs = sorted(((cell_cost(r), d, r) for d, r in method_runs), key=lambda c: c[0]["total_h"])
        cost, run_dir, run = costs[len(costs) // 2]
        measured[method] = (cost, f"measured: `{run_dir}` ({run.suite}, profile {run.config['profile']}"
                                  + (f"; the median of {len(costs)} runs" if len(costs) > 1 else "") + ")")
    costs = dict(measured)
    for method in METHODS:
        kin = next((k for k in KIN[method] if k in measured), None)
        if method not in costs and kin is not None:
            costs[method] = (measured[kin][0], f"projected: {kin.upper()}'s cost (not measured yet)")
    missing = [m for m in METHODS if m not in costs]
    if missing:
        raise SystemExit(f"no measured run to cost {', '.join(missing)} from: give a finished SEQUENTIAL run")
    return costs


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("runs", nargs="+", type=Path, help="run directories or report directories")
    parser.add_argument("--nodes", default="1,4,16")
    args = parser.parse_args()
    costs = method_costs(lifelong_runs(args.runs))
    rows, per_method = [], {}
    for method in METHODS:
        cost, source = costs[method]
        per_method[method] = cost["total_h"]
        rows.append(f"| {method} | {cost['s_per_epoch']:.1f} | {cost['s_per_episode']:.1f} | {cost['rolled_out']} | "
                    f"{cost['copied']} | {cost['train_h']:.2f} | {cost['eval_h']:.2f} | {cost['total_h']:.2f} | "
                    f"{source} |")
    table_cells = {m: SUITES * SEEDS for m in METHODS}
    grid_h = sum(per_method[m] * n for m, n in table_cells.items()) + per_method["t2s"] * ABLATION_T2S_CELLS
    cells = sum(table_cells.values()) + ABLATION_T2S_CELLS
    longest = max(per_method.values())
    nodes = [int(n) for n in args.nodes.split(",")]
    plan = [f"| {n} | {max(grid_h / n, longest):.0f} h ({max(grid_h / n, longest) / 24:.1f} days) |" for n in nodes]
    lines = [
        "# Capacity plan: the paper's grid from measured costs", "",
        f"Machine of the measured runs: {platform.processor() or platform.machine()}, {os.cpu_count()} cores "
        "(a cell uses both: 2 env workers and the policy). Command: `.venv/bin/python benchmarks/capacity_plan.py "
        + " ".join(str(d) for d in args.runs) + f" --nodes {args.nodes}`.", "",
        "One cell = one lifelong run of one suite (10 tasks), laptop profile. Training: each task's median epoch × "
        "its epochs (s / epoch: their mean), so epochs during which it was paused or shared the cores do not "
        "count. Evaluation: the seconds the run stored, an upper bound where it shared the machine with other "
        "jobs (every run below did at times, and was paused for benchmarks):", "",
        "| method | s / epoch | s / episode | evaluations rolled out | copied | training h | evaluation h | "
        "cell h | source |", "|---|---|---|---|---|---|---|---|---|", *rows, "",
        f"The grid: {SUITES} suites × {len(METHODS)} methods × {SEEDS} seeds = {SUITES * len(METHODS) * SEEDS} "
        f"cells, plus {ABLATION_T2S_CELLS} T2S ablation cells on one suite = {cells} cells, "
        f"{grid_h:.0f} cell-hours. Wall time on N nodes of this size (one cell per node at a time, cell-hours / N; "
        f"never less than the longest cell, {longest:.1f} h):", "",
        "| nodes | wall time |", "|---|---|", *plan, "",
        "Evaluation dominates every method that changes its weights for every task: all its evaluations are "
        "rolled out. T2S's earlier tasks' tokens are frozen, so their later evaluations repeat the first one "
        "exactly and are copied (`eval.reuse_identical`).",
    ]
    out = RESULTS / "capacity_plan.md"
    text = "\n".join(lines) + "\n" + kept_notes(out)
    RESULTS.mkdir(exist_ok=True)
    write_text(out, text)
    print(text)


def kept_notes(path: Path) -> str:
    """The hand-written tail of an earlier plan (from ``NOTES_MARKER`` on), or nothing."""
    text = path.read_text() if path.exists() else ""
    start = text.find(NOTES_MARKER)
    return "" if start < 0 else "\n" + text[start:]


if __name__ == "__main__":
    main()
