"""Ray env-pool overhead: one evaluation with its envs as processes and as Ray actors.

The same evaluation as ``rollout.py``'s ``eval_2_workers`` (libero_goal task 8, a laptop T2S
acting as the 10th task, each env encoding its two cameras) with ``EnvPool(backend=...)``
``process`` and ``ray`` (a Ray instance started in the child, as many CPUs as envs, so each
env is an actor on this machine), each in a fresh process. The variants run back to back in
each repetition, in reversed order every other one, and the overhead is the median of the
per-repetition ratios: this VM's speed drifts by ±15 % over minutes, which a ratio of two
adjacent runs cancels and a ratio of two medians does not.
``ray`` runs its actors as Ray starts every worker, at nice 15 (the raylet's
``worker_niceness``); ``ray_nice0`` starts the same instance with ``RAY_worker_niceness=0``,
so the env actors compete for the cores on equal terms with the process that acts;
``process_ray_idle`` is the process pool with a Ray instance started beside it, idle: what
Ray's daemons alone cost. ``--variants`` picks which run (default ``process,ray``).
As in a run's evaluation without videos, a step returns the features, not the images
(``EnvSpec(images=False)``). The steps go over a socket to each actor, not through Ray
(``t2s.envs.ray_pool``); what Ray adds is its daemons (GCS, raylet) on the same cores.
Beside the rate, each run counts the CPU seconds its whole process tree (envs, Ray's daemons
and actors) spent per env step: a cost the VM's drift hardly moves.

Writes benchmarks/results/ray_pool.md.

Run:  .venv/bin/python benchmarks/ray_pool.py [--suite libero_goal --task 8] [--reps 5] [--steps 100]
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics

from rollout import RESULTS, ROOT, run_child

#: variant -> (EnvPool backend, extra environment of the child, whether the child starts Ray)
VARIANTS = {
    "process": ("process", {}, False),
    "process_ray_idle": ("process", {}, True),
    "ray": ("ray", {}, True),
    "ray_nice0": ("ray", {"RAY_worker_niceness": "0"}, True),
}
QUIET_RAY = {"RAY_AUTH_MODE": "disabled", "RAY_USAGE_STATS_ENABLED": "0"}  # no token file left in ~/.ray


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--suite", default="libero_goal")
    parser.add_argument("--task", type=int, default=8)
    parser.add_argument("--reps", type=int, default=5)
    parser.add_argument("--steps", type=int, default=100, help="steps per env")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--variants", default="process,ray", help=f"comma-separated, of {', '.join(VARIANTS)}")
    args = parser.parse_args()
    load = " ".join(f"{x:.1f}" for x in os.getloadavg())
    variants = {v: VARIANTS[v] for v in args.variants.split(",")}
    rates: dict[str, list[float]] = {v: [] for v in variants}
    cpu: dict[str, list[float]] = {v: [] for v in variants}
    for rep in range(args.reps):
        order = list(variants) if rep % 2 == 0 else list(reversed(variants))
        for variant in order:
            backend, env, start_ray = variants[variant]
            r = run_child("evaluation", args, ROOT / "src", env={**QUIET_RAY, **env}, steps=args.steps,
                          workers=args.workers, backend=backend, images=False, start_ray=start_ray)
            rates[variant].append(r["steps_per_s"])
            cpu[variant].append(r["cpu_ms_per_step"])
        print(f"rep {rep + 1}/{args.reps}:", {b: round(v[-1], 2) for b, v in rates.items()}, flush=True)
    med = {b: statistics.median(v) for b, v in rates.items()}
    ratios = {v: [x / p for x, p in zip(rates[v], rates["process"])] for v in variants if v != "process"}
    lines = [
        "# Ray env-pool overhead: evaluation envs as processes vs as Ray actors", "",
        f"Machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores; load average at start "
        f"{load}. {args.suite} task {args.task}, {args.workers} envs, {args.steps} steps each, two 128×128 "
        "cameras encoded in each env (features sent, not images), laptop T2S acting in the main process.",
        f"Command: `.venv/bin/python benchmarks/ray_pool.py --suite {args.suite} --task {args.task} "
        f"--reps {args.reps} --steps {args.steps} --workers {args.workers} --variants {args.variants}`; "
        f"each variant in a fresh process, back to back in each of {args.reps} repetitions (order reversed "
        "every other one).", "",
        "| variant | env steps/s (all envs), median | runs | median ratio to process in the same repetition "
        "| CPU ms per env step (all processes), median | cores busy, median |", "|---|---|---|---|---|---|",
        *[f"| {v} | {med[v]:.2f} | {', '.join(f'{x:.1f}' for x in rates[v])} | "
          f"{statistics.median(ratios[v]) if v in ratios else 1:.2f}× | {statistics.median(cpu[v]):.1f} | "
          f"{statistics.median(x * c / 1000 for x, c in zip(rates[v], cpu[v])):.2f} of {os.cpu_count()} |"
          for v in variants], "",
        *[f"Overhead of `{v}`: {100 * (1 - statistics.median(r)):.1f} % of the process pool's throughput (median "
          f"of the {len(r)} paired ratios; quartiles {_quartiles(r)})." for v, r in ratios.items()],
    ]
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "ray_pool.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


def _quartiles(ratios: list[float]) -> str:
    q1, _, q3 = statistics.quantiles(ratios, n=4) if len(ratios) > 1 else (ratios[0],) * 3
    return f"{q1:.2f}×–{q3:.2f}×"


if __name__ == "__main__":
    main()
