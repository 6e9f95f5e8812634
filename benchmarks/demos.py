"""Demo-generation benchmark: seconds per demo for each stage, and a whole-suite projection.

Part A (one process, medians over every demo): stage 1 = one expert rollout without
cameras; stage 2 = rendering the recorded states at 128x128 and writing the demo, for the
`upstream` and `fast` render profiles. Env construction is timed separately (once per
task and worker, it is amortised over 50 demos in a real run).

Part B (the real `generate` with --workers processes, per profile): wall time per demo of
each stage, including env construction, failed attempts, compression and merging.

The whole-suite time (10 tasks x 50 demos) is EXTRAPOLATED from Part B:
500 x (stage-1 + stage-2 seconds per demo); it is pessimistic, since Part B builds every
env for only --demos demos per task. A true whole-suite run is hours long on this machine.

Run:  nice -n 10 .venv/bin/python benchmarks/demos.py [--suite libero_object]
          [--tasks 0,5] [--demos 2] [--workers 2]
Writes benchmarks/results/demos.{json,md}.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

from t2s.data.generate import DatasetSpec, GenerateRequest, generate
from t2s.data.hdf5 import write_demo_file
from t2s.data.libero_schema import file_meta, render_demo
from t2s.envs.experts import rollout_expert
from t2s.envs.gl import renderer_string
from t2s.envs.libero_env import make_env
from t2s.envs.render_profiles import RENDER_PROFILES
from t2s.envs.suites import parse_task_ids
from t2s.files import atomic_path, write_text
from t2s.provenance import cpu_model, provenance
from t2s.seeding import demo_attempt_seed

SIZE = 128
SUITE_DEMOS = 10 * 50
RESULTS = Path(__file__).resolve().parent / "results"


def timed(fn, *args, **kwargs):
    start = time.perf_counter()
    out = fn(*args, **kwargs)
    return out, time.perf_counter() - start


def part_a(suite: str, task_ids: list[int], demos: int, tmp: Path) -> dict:
    """One process: per-demo seconds of each stage, env builds apart."""
    stage1, replays, steps, builds = [], [], [], {"no_cameras": []}
    stage2 = {p: [] for p in RENDER_PROFILES}
    episodes = {}
    for task_id in task_ids:
        env, build = timed(make_env, suite, task_id, cameras=False)
        builds["no_cameras"].append(build)
        episodes[task_id] = []
        for k in range(demos):
            ep, seconds = timed(rollout_expert, env, demo_attempt_seed(0, task_id, k))
            stage1.append(seconds)
            replays.append(replay_seconds(env, ep))
            if ep.success:
                episodes[task_id].append(ep)
                steps.append(ep.num_steps)
        env.close()
    for profile in RENDER_PROFILES:
        spec = DatasetSpec(render_profile=profile, image_size=SIZE)
        builds[profile] = []
        for task_id, eps in episodes.items():
            env, build = timed(make_env, suite, task_id, image_size=SIZE, render_profile=profile)
            env.reset()
            builds[profile].append(build)
            for ep in eps:
                start = time.perf_counter()
                demo = render_demo(env, ep.states, ep.actions, ep.proprio)
                with atomic_path(tmp / f"{profile}_{task_id}.hdf5") as path:
                    write_demo_file(path, file_meta(env, spec), [demo])
                stage2[profile].append(time.perf_counter() - start)
            env.close()
    return {
        "attempts": len(stage1),
        "successes": len(steps),
        "steps_per_demo_median": statistics.median(steps),
        "stage1_s_per_attempt_median": statistics.median(stage1),
        "env_replay_s_per_attempt_median": statistics.median(replays),
        "attempt_over_env_replay_median": statistics.median(a / r for a, r in zip(stage1, replays)),
        "stage2_s_per_demo_median": {p: statistics.median(v) for p, v in stage2.items()},
        "stage2_ms_per_step_median": {p: 1000 * statistics.median(v) / statistics.median(steps)
                                      for p, v in stage2.items()},
        "env_build_s_median": {k: statistics.median(v) for k, v in builds.items()},
    }


def replay_seconds(env, ep) -> float:
    """The env alone stepping the attempt's executed actions from its settled start: what
    an attempt would cost if the expert (planning, state reads) and the placement took no time."""
    env.reset_to(ep.init_state, seed=ep.seed)
    actions = ep.executed if ep.executed is not None else ep.actions
    start = time.perf_counter()
    for action in actions:
        env.step(action)
    return time.perf_counter() - start


def part_b(suite: str, task_ids: list[int], demos: int, workers: int, tmp: Path) -> dict:
    """The real generator with `workers` processes, per profile; suite time extrapolated."""
    out = {}
    for profile in RENDER_PROFILES:
        req = GenerateRequest(suite, task_ids, demos, tmp / profile,
                              DatasetSpec(render_profile=profile, image_size=SIZE), workers)
        report = generate(req)
        n = demos * len(task_ids)
        s1, s2 = report.stage1_s / n, report.stage2_s / n
        out[profile] = {
            "demos": n,
            "rollouts": report.rollouts,
            "failed_rollouts": report.failed_rollouts,
            "stage1_s_per_demo": s1,
            "stage2_s_per_demo": s2,
            "suite_hours_extrapolated": SUITE_DEMOS * (s1 + s2) / 3600,
        }
    return out


def machine() -> dict:
    return {"cpu": cpu_model(), "cores": os.cpu_count(), "gl_renderer": renderer_string(),
            "python": platform.python_version(), "load_average_at_start": os.getloadavg()}


def _loads(values) -> str:
    return "/".join(f"{x:.1f}" for x in values)


def markdown(res: dict) -> str:
    a, b = res["part_a"], res["part_b"]
    lines = [
        "# Demo generation: seconds per demo, and a whole-suite projection",
        "",
        f"Machine: {res['machine']['cpu']}, {res['machine']['cores']} cores, GL `{res['machine']['gl_renderer']}`; "
        f"load average (1/5/15 min) {_loads(res['machine']['load_average_at_start'])} at start, "
        f"{_loads(res['machine']['load_average_at_end'])} at the end: the machine is shared with other "
        "jobs, so these times are upper bounds for an idle machine.",
        "",
        f"Command: `{res['command']}`  ",
        f"{res['suite']} tasks {res['tasks']}, {res['demos']} demos per task, images {SIZE}x{SIZE}, "
        f"median episode {a['steps_per_demo_median']:.0f} steps ({a['successes']}/{a['attempts']} attempts succeeded).",
        "",
        "## Part A: one process, medians per demo (env construction excluded)",
        "",
        "| stage | upstream | fast |",
        "|---|---|---|",
        f"| 1: expert rollout, no cameras (s/attempt) | {a['stage1_s_per_attempt_median']:.2f} | "
        "(same: no rendering) |",
        f"| 1: the env alone stepping the same actions (s/attempt) | {a['env_replay_s_per_attempt_median']:.2f} | "
        f"(attempt / env: {a['attempt_over_env_replay_median']:.2f}×) |",
        f"| 2: render {SIZE}px + write (s/demo) | {a['stage2_s_per_demo_median']['upstream']:.2f} | "
        f"{a['stage2_s_per_demo_median']['fast']:.2f} |",
        f"| 2: per step, both cameras (ms) | {a['stage2_ms_per_step_median']['upstream']:.0f} | "
        f"{a['stage2_ms_per_step_median']['fast']:.0f} |",
        f"| env construction (s) | {a['env_build_s_median']['upstream']:.1f} | {a['env_build_s_median']['fast']:.1f} |",
        "",
        f"Env construction without cameras: {a['env_build_s_median']['no_cameras']:.1f} s.",
        "",
        f"## Part B: `generate` with {res['workers']} workers, wall seconds per demo (everything included)",
        "",
        "| profile | demos | stage 1 (s/demo) | stage 2 (s/demo) | "
        "whole suite, 10 tasks x 50 demos (h, EXTRAPOLATED) |",
        "|---|---|---|---|---|",
    ]
    for profile, row in b.items():
        lines.append(
            f"| {profile} | {row['demos']} | {row['stage1_s_per_demo']:.1f} | {row['stage2_s_per_demo']:.1f} | "
            f"{row['suite_hours_extrapolated']:.1f} |"
        )
    lines += [
        "",
        "The suite time is not measured: it is 500 x (stage 1 + stage 2 seconds per demo) from "
        f"Part B, where every env is built for only {res['demos']} demos per task, so it is an "
        "upper estimate. A run of that length does not fit in today's budget.",
        "",
    ]
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--suite", default="libero_object")
    parser.add_argument("--tasks", default="0,5")
    parser.add_argument("--demos", type=int, default=2, help="demos per task")
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    task_ids = parse_task_ids(args.suite, args.tasks)
    res = {"suite": args.suite, "tasks": task_ids, "demos": args.demos, "workers": args.workers,
           "command": "nice -n 10 .venv/bin/python benchmarks/demos.py " + " ".join(sys.argv[1:]), "machine": machine(),
           "provenance": provenance()}
    with tempfile.TemporaryDirectory(prefix="t2s-demos-bench-") as tmp:
        res["part_a"] = part_a(args.suite, task_ids, args.demos, Path(tmp))
        res["part_b"] = part_b(args.suite, task_ids, args.demos, args.workers, Path(tmp))
    res["machine"]["load_average_at_end"] = os.getloadavg()
    RESULTS.mkdir(parents=True, exist_ok=True)
    write_text(RESULTS / "demos.json", json.dumps(res, indent=2) + "\n")
    write_text(RESULTS / "demos.md", markdown(res))
    print(markdown(res))


if __name__ == "__main__":
    main()
