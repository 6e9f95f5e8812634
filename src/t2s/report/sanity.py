"""The checks a reader of Table I makes first, made for them: does each number sit where the
methods' design and the paper put it, and where not, say so.

Per suite, every run learned each task from the same demo file, or no comparison is fair;
and under the ``final`` reading of the diagonal, means over a row's runs (seeds):

- every replay, distillation or packing method forgets less than SEQUENTIAL (NBT);
- Multitask, trained on every task at once, is the upper bound on mean final success;
- every pair of methods the paper separates (means further apart than their two standard
  errors) is in the paper's order, for FWT, NBT and AUC alike.

A check that fails is listed with its numbers: a contradiction to look into, not a verdict.
Each check also says whether the difference it reads is beyond episode noise (the 95 %
interval of that difference over the runs' episode resamples, ``t2s.lifelong.bootstrap``):
a ✗ within it says the episodes cannot tell the two apart, not that the order is reversed.
"""

from __future__ import annotations

from collections import defaultdict
from itertools import combinations

from t2s.lifelong.bootstrap import interval
from t2s.lifelong.results import RunResults
from t2s.report.paper import TABLE_I
from t2s.report.summary import row_labels, row_values

FORGET_LESS = ("er", "packnet", "m2distill", "lotus", "t2s")
INTRO = ("What a reader checks first, per suite: every run learned each task from the same demo file; then under "
         "the `final` reading (means over a row's seeds; rows with options or another task order left out): "
         "replay, distillation, packing and T2S forget less than SEQUENTIAL; Multitask is the upper bound on "
         "mean final success; every pair of methods the paper "
         "separates (means further apart than their two standard errors) is in the paper's order. A ✗ is a "
         "contradiction to look into, with its numbers; each line says whether the difference it reads is beyond "
         "episode noise (its 95 % interval over the runs' episode resamples excludes 0) or within it (the "
         "episodes cannot order the two).")
METRICS = (("fwt", "FWT", 1), ("nbt", "NBT", -1), ("auc", "AUC", 1))  # key, name, +1: higher is better


Means = dict[str, dict[str, dict[str, float]]]  # suite -> algorithm -> metric -> mean %


def _means(runs: list[RunResults]) -> Means:
    """suite -> algorithm (runs without options, in the usual order) -> metric -> mean % (and ``final``:
    mean final success)."""
    values: dict[tuple[str, str], dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
    for run, label in zip(runs, row_labels(runs)):
        if label != run.algo:  # options or another task order: an ablation, not the method as the paper runs it
            continue
        row = values[(run.suite, run.algo)]
        row["final"].append(100 * run.final_success())
        if not run.joint:
            for (key, _, _), value in zip(METRICS, row_values(run, "final")):
                if value is not None:
                    row[key].append(100 * value)
    out: Means = defaultdict(dict)
    for (suite, algo), row in values.items():
        out[suite][algo] = {k: sum(v) / len(v) for k, v in row.items() if v}
    return out


def _same_demos(runs: list[RunResults], suite: str) -> tuple[bool, str] | None:
    """Whether every run of ``suite`` learned each task from the same demos.

    Methods compare fairly only on the same demos. Demos are compared by content
    (``DemoFile.content_sha256``) where every run recorded it, so demos generated again at
    another commit count as the same; otherwise by the files' SHA-256. Runs from before the
    hashes were recorded are left out, and None means fewer than two runs are left to compare.
    """
    compared = [(run, label) for run, label in zip(runs, row_labels(runs)) if run.suite == suite and run.features]
    if len(compared) < 2:
        return None
    by_content = all(entry.get("source_content_sha256") for run, _ in compared for entry in run.features)
    hash_key, what = ("source_content_sha256", "demos") if by_content else ("source_sha256", "demo files")
    files: dict[int, dict[str, list[str]]] = defaultdict(lambda: defaultdict(list))
    for run, label in compared:
        for task, entry in zip(run.task_ids, run.features):
            files[task][str(entry[hash_key])].append(f"{label} seed {run.seed}")
    differ = {task: by_file for task, by_file in sorted(files.items()) if len(by_file) > 1}
    if not differ:
        return True, f"all {len(compared)} runs learned each task from the same {what}"
    detail = "; ".join(f"task {task}: " + " / ".join(f"{', '.join(who)} ({sha[:8]})" for sha, who in by_file.items())
                       for task, by_file in differ.items())
    caveat = "" if by_content else (" (compared as files: demos made again by another commit differ as files even "
                                    "where they are equal, and a run from before content hashes has none)")
    return False, f"the runs did not all learn from the same {what}{caveat}: {detail}"


def _noise(resampled: list[Means], suite: str, first: tuple[str, str], second: tuple[str, str]) -> str:
    """Whether ``first``'s mean minus ``second``'s (each (algorithm, metric)) is beyond episode
    noise: the 95 % interval of that difference over the runs' resamples, and whether it holds 0."""
    low, high = interval([means[suite][first[0]][first[1]] - means[suite][second[0]][second[1]]
                          for means in resampled])
    if not low <= 0 <= high:
        return f" (beyond episode noise: the difference's 95 % interval is [{low:.1f}, {high:.1f}])"
    return f" (within episode noise: the difference's 95 % interval [{low:.1f}, {high:.1f}] holds 0)"


def sanity_md(runs: list[RunResults], draws: list[list[RunResults]]) -> list[str]:
    """The report's sanity section: one line per check that applies, ✓ or ✗ with the numbers and
    whether the difference it reads is beyond the episode noise of ``draws`` (each run's
    resamples, ``t2s.lifelong.bootstrap.resample``)."""
    resampled = [_means([d[b] for d in draws]) for b in range(len(draws[0]))] if draws else []
    lines = []
    for suite, algos in sorted(_means(runs).items()):
        demos = _same_demos(runs, suite)
        checks = [] if demos is None else [demos]
        seq = algos.get("sequential", {}).get("nbt")
        for algo in FORGET_LESS:
            nbt = algos.get(algo, {}).get("nbt")
            if seq is not None and nbt is not None:
                checks.append((nbt < seq, f"{algo} forgets less than sequential: NBT {nbt:.1f} vs {seq:.1f}"
                               + _noise(resampled, suite, ("sequential", "nbt"), (algo, "nbt"))))
        others = {a: v["final"] for a, v in algos.items() if a != "multitask"}
        if "multitask" in algos and others:
            best, top = max(others, key=lambda a: others[a]), algos["multitask"]["final"]
            checks.append((top >= others[best], f"multitask is the upper bound on mean final success: {top:.1f} vs "
                           f"the best other, {best}, {others[best]:.1f}"
                           + _noise(resampled, suite, ("multitask", "final"), (best, "final"))))
        for a, b in combinations(sorted(a for a in algos if suite in TABLE_I.get(a, {})), 2):
            for i, (key, name, better) in enumerate(METRICS):
                (pa, sa), (pb, sb) = TABLE_I[a][suite][i], TABLE_I[b][suite][i]
                if abs(pa - pb) <= sa + sb or key not in algos[a] or key not in algos[b]:
                    continue
                first, second = (a, b) if (pa - pb) * better > 0 else (b, a)
                paper = {a: pa, b: pb}
                ours = algos[first][key] - algos[second][key]
                checks.append((ours * better > 0, f"paper: {first} better than {second} on {name} ({paper[first]:.0f} "
                               f"vs {paper[second]:.0f}); here {algos[first][key]:.1f} vs {algos[second][key]:.1f}"
                               + _noise(resampled, suite, (first, key), (second, key))))
        if checks:
            lines += [f"**{suite}**:", ""] + [f"- {'✓' if ok else '✗'} {text}" for ok, text in checks] + [""]
    if not lines:
        return []
    return ["## Sanity checks", "", INTRO, "", *lines]
