"""Ray env-pool overhead: one evaluation with its envs as processes and as Ray actors.

The same evaluation as ``rollout.py``'s ``eval_2_workers`` (libero_goal task 8, a laptop T2S
acting as the 10th task, each env encoding its two cameras) with ``EnvPool(backend=...)``
``process`` and ``ray`` (a Ray instance started in the child, as many CPUs as envs, so each
env is an actor on this machine), each in a fresh process, alternated, medians of ``--reps``.
As in a run's evaluation without videos, a step returns the features, not the images
(``EnvSpec(images=False)``). What Ray adds per step is an actor call and its reply instead
of a pipe message, and its own daemons (GCS, raylet) on the same cores.

Writes benchmarks/results/ray_pool.md.

Run:  .venv/bin/python benchmarks/ray_pool.py [--suite libero_goal --task 8] [--reps 5] [--steps 100]
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics

from rollout import RESULTS, ROOT, run_child

BACKENDS = ("process", "ray")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--suite", default="libero_goal")
    parser.add_argument("--task", type=int, default=8)
    parser.add_argument("--reps", type=int, default=5)
    parser.add_argument("--steps", type=int, default=100, help="steps per env")
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    load = " ".join(f"{x:.1f}" for x in os.getloadavg())
    rates: dict[str, list[float]] = {b: [] for b in BACKENDS}
    for rep in range(args.reps):
        for backend in BACKENDS:
            r = run_child("evaluation", args, ROOT / "src", steps=args.steps, workers=args.workers, backend=backend,
                          images=False)
            rates[backend].append(r["steps_per_s"])
        print(f"rep {rep + 1}/{args.reps}:", {b: round(v[-1], 2) for b, v in rates.items()}, flush=True)
    med = {b: statistics.median(v) for b, v in rates.items()}
    overhead = 1 - med["ray"] / med["process"]
    lines = [
        "# Ray env-pool overhead: evaluation envs as processes vs as Ray actors", "",
        f"Machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores; load average at start "
        f"{load}. {args.suite} task {args.task}, {args.workers} envs, {args.steps} steps each, two 128×128 "
        "cameras encoded in each env (features sent, not images), laptop T2S acting in the main process.",
        f"Command: `.venv/bin/python benchmarks/ray_pool.py --suite {args.suite} --task {args.task} "
        f"--reps {args.reps} --steps {args.steps} --workers {args.workers}`; each variant in a fresh process, "
        f"alternated, medians of {args.reps}.", "",
        "| backend | env steps/s (all envs), median | runs | vs process |", "|---|---|---|---|",
        *[f"| {b} | {med[b]:.2f} | {', '.join(f'{x:.1f}' for x in rates[b])} | {med[b] / med['process']:.2f}× |"
          for b in BACKENDS], "",
        f"Ray's overhead: {100 * overhead:.1f} % of the process pool's throughput.",
    ]
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "ray_pool.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
