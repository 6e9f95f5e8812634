"""Rollout benchmark: where a closed-loop env step goes, and evaluation steps/s against LIBERO.

Variants, each in a fresh process, alternated ``--reps`` times (medians):

- ``upstream_loop``: LIBERO as a user gets it: its ``OffScreenRenderEnv`` (upstream visuals,
  both 128×128 cameras), a fixed action per step, no encoder, one process;
- ``raw_loop``: t2s's env in the ``fast`` render profile, the same loop;
- ``eval_1_worker`` / ``eval_2_workers``: ``EnvPool`` with W worker envs, each encoding its
  cameras with the frozen EfficientNet-Lite0, and a ``PolicyActor`` (laptop-profile T2S, the
  10th task of a 10-task pool) batched over the live envs in the main process;
- ``eval_2_workers_baseline``: the same evaluation run by the code of ``--baseline``
  (default: the commit the throughput issue was filed at), checked out in a temporary git
  worktree, and ``eval_2_workers@COMMIT`` for the intermediate commits in ``INTERMEDIATE_COMMITS``;
- levers (``LEVERS``): the same evaluation with one change undone or tried.

``breakdown_ms``: one worker in closed loop with ``EnvSpec.profile`` (``t2s.envs.step_timing``):
exclusive milliseconds per env step in physics, controller, observables, each camera's render,
each camera's encoding (one call per camera while profiling), the policy, IPC and waiting,
and episode resets; the parts sum to the measured wall time per step.

Writes benchmarks/results/rollout.md (and ``--json PATH``).

Run:  .venv/bin/python benchmarks/rollout.py [--suite libero_goal --task 8] [--reps 3] [--steps 60] [--json PATH]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
BASELINE = "68c4a77"  # main when the throughput issue was filed: 22.7 steps/s with 2 workers then
ACTION = [0.2, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0]
NUM_TASKS = 10
#: name -> (extra environment variables for the evaluation's processes, what it changes)
LEVERS: dict[str, tuple[dict[str, str], str]] = {
    "eval_2_workers_llvmpipe_threads": (
        {"LP_NUM_THREADS": str(os.cpu_count())}, "Mesa's default back: llvmpipe renders with a thread per core"),
}
#: Later commits measured like the baseline, to attribute the gain to its steps.
INTERMEDIATE_COMMITS = {"cdce77f": "T2S acts in Policy.acting; lockstep envs, llvmpipe threads"}


# -- measurements, each run in a child process (``--child``) ---------------------------------
def tree_cpu_seconds(root: int | None = None) -> float:
    """CPU seconds (user + system) of a process and all its descendants, from /proc: what a
    run of envs costs whatever hosts them (the env workers are children of the run; a local
    Ray's daemons are children of the process that started it, its actors of its raylet)."""
    ticks = os.sysconf("SC_CLK_TCK")
    children: dict[int, list[int]] = {}
    cpu: dict[int, float] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rpartition(")")[2].split()
        except OSError:  # the process ended meanwhile
            continue
        pid = int(stat.parent.name)
        children.setdefault(int(fields[1]), []).append(pid)  # fields[1]: the parent's pid
        cpu[pid] = (int(fields[11]) + int(fields[12])) / ticks  # utime, stime
    total, todo = 0.0, [root or os.getpid()]
    while todo:
        pid = todo.pop()
        total += cpu.get(pid, 0.0)
        todo += children.get(pid, [])
    return total


def upstream_loop(suite: str, task: int, steps: int) -> dict:
    from t2s.envs.gl import configure_gl
    from t2s.envs.suites import evaluation_init_states, get_task

    configure_gl()
    from libero.libero.envs import OffScreenRenderEnv

    env = OffScreenRenderEnv(bddl_file_name=get_task(suite, task).bddl_file, camera_heights=128, camera_widths=128)
    env.seed(0)
    env.reset()
    env.set_init_state(evaluation_init_states(suite, task)[0])
    return {"steps_per_s": _loop(env, steps)}


def raw_loop(suite: str, task: int, steps: int) -> dict:
    from t2s.envs.libero_env import make_env
    from t2s.envs.suites import evaluation_init_states

    env = make_env(suite, task)
    env.reset_to(evaluation_init_states(suite, task)[0], seed=0)
    return {"steps_per_s": _loop(env, steps)}


def _loop(env, steps: int) -> float:
    import numpy as np

    action = np.array(ACTION)
    env.step(action)  # first-step costs (buffers, caches) are not the loop's
    start = time.perf_counter()
    for _ in range(steps):
        env.step(action)
    return steps / (time.perf_counter() - start)


def evaluation(suite: str, task: int, steps: int, workers: int, profile: bool = False, backend: str = "",
               images: bool | None = None, start_ray: bool = False) -> dict:
    """Steps/s of ``workers`` envs running ``steps`` steps each, using only the API that the
    baseline commit has too (its PolicyActor was no context manager). ``backend="ray"``: the
    envs are Ray actors of a Ray instance started here, ``workers`` CPUs (benchmarks/ray_pool.py);
    ``start_ray``: that instance is started whatever the backend, to weigh its mere presence."""
    import torch
    import torch.nn.functional as F

    from t2s.envs.rollout import EnvPool, EnvSpec, PolicyActor
    from t2s.envs.suites import evaluation_init_states
    from t2s.models import PolicyConfig, T2SPolicy

    torch.set_num_threads(1)
    torch.manual_seed(0)
    states = evaluation_init_states(suite, task)
    policy = T2SPolicy(PolicyConfig.profile("laptop"), NUM_TASKS)
    base = torch.randn(384)
    for t in range(NUM_TASKS):
        policy.add_task(t, F.normalize(base + 0.5 * torch.randn(384), dim=0))
    language = F.normalize(base, dim=0).numpy()
    extra = {"profile": True} if profile else {}
    if backend == "ray" or start_ray:
        import ray

        ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False, logging_level="ERROR")
    pool_args = (backend,) if backend else ()  # the baseline's EnvPool takes no backend
    if images is not None:  # nor does its EnvSpec take images
        extra["images"] = images
    with EnvPool(EnvSpec(suite, task, vision="pooled", **extra), workers, *pool_args) as pool:
        rates = []
        for measured_steps in (5, steps):  # a short warm-up evaluation, then the measured one
            actor = PolicyActor(policy, NUM_TASKS - 1, language)
            with actor if hasattr(actor, "__enter__") else contextlib.nullcontext(actor):
                start, cpu_start = time.perf_counter(), tree_cpu_seconds()
                results = pool.evaluate(actor, states, range(workers), max_steps=measured_steps, seed=0)
                seconds, cpu = time.perf_counter() - start, tree_cpu_seconds() - cpu_start
            done = sum(r.steps for r in results)
            rates.append(done / seconds)
            breakdown = pool.step_breakdown() if profile else {}
    return {"steps_per_s": rates[-1], "breakdown_ms": breakdown, "ms_per_step": 1000 / rates[-1],
            "cpu_ms_per_step": 1000 * cpu / done}


MEASURES = {"upstream_loop": upstream_loop, "raw_loop": raw_loop, "evaluation": evaluation}


# -- orchestration --------------------------------------------------------------------------
def run_child(measure: str, args: argparse.Namespace, src: Path, env: dict[str, str] | None = None,
              **kwargs) -> dict:
    spec = json.dumps({"measure": measure, "suite": args.suite, "task": args.task, **kwargs})
    child_env = {**os.environ, "PYTHONPATH": str(src), **(env or {})}
    out = subprocess.run([sys.executable, __file__, "--child", spec], env=child_env, capture_output=True,
                         text=True, timeout=1800)
    if out.returncode != 0:
        raise RuntimeError(f"{measure} {kwargs} failed:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


@contextlib.contextmanager
def checkout(*commits: str):
    """The repository at each commit in a temporary worktree; their ``src`` paths."""
    with tempfile.TemporaryDirectory() as tmp, contextlib.ExitStack() as worktrees:
        paths = []
        for commit in commits:
            path = Path(tmp) / commit
            subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(path), commit],
                           check=True, capture_output=True)
            worktrees.callback(subprocess.run, ["git", "-C", str(ROOT), "worktree", "remove", "--force", str(path)],
                               capture_output=True)
            paths.append(path / "src")
        yield paths


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--suite", default="libero_goal")
    parser.add_argument("--task", type=int, default=8)
    parser.add_argument("--reps", type=int, default=3)
    parser.add_argument("--steps", type=int, default=60, help="steps per env in every evaluation variant")
    parser.add_argument("--upstream-steps", type=int, default=20, help="upstream LIBERO renders ~2 steps/s here")
    parser.add_argument("--baseline", default=BASELINE, help="commit whose evaluation is the baseline")
    parser.add_argument("--json", type=Path, help="also write the results as JSON here")
    parser.add_argument("--child", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        spec = json.loads(args.child)
        print(json.dumps(MEASURES[spec.pop("measure")](**spec)))
        return
    load = " ".join(f"{x:.1f}" for x in os.getloadavg())
    src = ROOT / "src"
    steps = {"steps": args.steps}
    rates: dict[str, list[float]] = {}
    breakdowns: list[dict] = []
    with checkout(args.baseline, *INTERMEDIATE_COMMITS) as (baseline_src, *step_srcs):
        variants = {
            "upstream_loop": lambda: run_child("upstream_loop", args, src, steps=args.upstream_steps),
            "raw_loop": lambda: run_child("raw_loop", args, src, **steps),
            "eval_1_worker": lambda: run_child("evaluation", args, src, workers=1, **steps),
            "eval_2_workers": lambda: run_child("evaluation", args, src, workers=2, **steps),
            "eval_2_workers_baseline": lambda: run_child("evaluation", args, baseline_src, workers=2, **steps),
            **{f"eval_2_workers@{commit}": (lambda path=path: run_child("evaluation", args, path, workers=2, **steps))
               for commit, path in zip(INTERMEDIATE_COMMITS, step_srcs)},
            **{name: (lambda env=env: run_child("evaluation", args, src, env, workers=2, **steps))
               for name, (env, _) in LEVERS.items()},
        }
        for rep in range(args.reps):
            for name, measure in variants.items():
                rates.setdefault(name, []).append(measure()["steps_per_s"])
            breakdowns.append(run_child("evaluation", args, src, workers=1, profile=True, **steps))
            print(f"rep {rep + 1}/{args.reps}:", {k: round(v[-1], 2) for k, v in rates.items()}, flush=True)
    med = {k: statistics.median(v) for k, v in rates.items()}
    parts = sorted({p for b in breakdowns for p in b["breakdown_ms"]},
                   key=lambda p: -breakdowns[0]["breakdown_ms"].get(p, 0))
    breakdown = {p: statistics.median(b["breakdown_ms"].get(p, 0.0) for b in breakdowns) for p in parts}
    wall = statistics.median(b["ms_per_step"] for b in breakdowns)
    result = {f"{k}_steps_per_s": v for k, v in med.items()} | {
        "breakdown_ms": breakdown, "breakdown_wall_ms_per_step": wall, "baseline_commit": args.baseline,
        "eval_2_workers_vs_baseline": med["eval_2_workers"] / med["eval_2_workers_baseline"],
        "eval_2_workers_vs_upstream": med["eval_2_workers"] / med["upstream_loop"],
        "runs": rates, "suite": args.suite, "task": args.task, "reps": args.reps, "steps": args.steps,
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores", "load_at_start": load,
    }
    if args.json:
        args.json.write_text(json.dumps(result, indent=2) + "\n")
    write_markdown(result, args)


def write_markdown(r: dict, args: argparse.Namespace) -> None:
    up = r["upstream_loop_steps_per_s"]
    base = r["eval_2_workers_baseline_steps_per_s"]
    names = [k.removesuffix("_steps_per_s") for k in r if k.endswith("_steps_per_s")]
    lever_notes = {name: note for name, (_, note) in LEVERS.items()} | {
        f"eval_2_workers@{commit}": note for commit, note in INTERMEDIATE_COMMITS.items()}
    lines = [
        "# Rollout benchmark: where a step goes; evaluation against LIBERO and the baseline commit", "",
        f"Machine: {r['machine']}; load average at start {r['load_at_start']}. {args.suite} task {args.task}, "
        "two 128×128 cameras; t2s in the fast render profile.",
        f"Command: `.venv/bin/python benchmarks/rollout.py --suite {args.suite} --task {args.task} --reps {args.reps} "
        f"--steps {args.steps} --json benchmarks/results/rollout.json`; each variant in a fresh process, "
        f"alternated, medians of {args.reps}. Baseline: commit {r['baseline_commit']}, run in a worktree.", "",
        "| variant | env steps/s (all envs) | vs upstream LIBERO | vs baseline 2 workers |", "|---|---|---|---|",
        *[f"| {n}{' — ' + lever_notes[n] if n in lever_notes else ''} | {r[n + '_steps_per_s']:.2f} | "
          f"{r[n + '_steps_per_s'] / up:.1f}× | {r[n + '_steps_per_s'] / base:.2f}× |" for n in names], "",
        f"Where a closed-loop step goes (1 worker, `EnvSpec.profile`; the parts sum to "
        f"{sum(r['breakdown_ms'].values()):.1f} ms against {r['breakdown_wall_ms_per_step']:.1f} ms "
        "measured per step):", "",
        "| part | ms per env step | share |", "|---|---|---|",
        *[f"| {p} | {ms:.2f} | {100 * ms / r['breakdown_wall_ms_per_step']:.0f}% |"
          for p, ms in r["breakdown_ms"].items()],
    ]
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "rollout.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
