"""Render benchmark: LIBERO's `upstream` visuals vs t2s's `fast` profile, on this machine.

For task 0 of libero_goal, libero_object and libero_spatial it measures, interleaving the
two profiles (the machine is shared and noisy, so every number is a median of --reps):

- frame time per camera (agentview, eye-in-hand) at 128x128;
- env steps/s with both cameras on (a fixed, seeded action sequence from the same state);
- image similarity on the same states: mean absolute pixel difference (0-255) between
  upstream and fast frames over the first --states evaluation init states;

and writes benchmarks/results/render.{json,md} and render_side_by_side.png.

Run:  .venv/bin/python benchmarks/render.py [--reps 5] [--steps 20] [--states 5]
"""

from __future__ import annotations

import argparse
import io
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from t2s.envs.gl import configure_gl, renderer_string
from t2s.envs.libero_env import make_env
from t2s.envs.render_profiles import RENDER_PROFILES, visual_face_count
from t2s.envs.suites import evaluation_init_states

SUITES = ("libero_goal", "libero_object", "libero_spatial")
CAMERAS = {"agentview": "agentview", "eye_in_hand": "robot0_eye_in_hand"}
SIZE = 128
RESULTS = Path(__file__).resolve().parent / "results"


def write_atomic(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp")
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.chmod(tmp, 0o644)  # mkstemp makes it private
    os.replace(tmp, path)


def frame_ms(env, camera: str, frames: int) -> float:
    """Mean time of one offscreen frame (render + read-back) of `camera`."""
    env.make_gl_current()
    start = time.perf_counter()
    for _ in range(frames):
        env.sim.render(camera_name=camera, width=SIZE, height=SIZE)
    return (time.perf_counter() - start) / frames * 1000


def steps_per_s(env, state: np.ndarray, actions: np.ndarray) -> float:
    """Control steps per second with the env's cameras, from `state`."""
    env.make_gl_current()
    env.reset_to(state)
    start = time.perf_counter()
    for action in actions:
        env.step(action)
    return len(actions) / (time.perf_counter() - start)


def images(env, state: np.ndarray) -> dict[str, np.ndarray]:
    env.make_gl_current()
    obs = env.reset_to(state)
    return {key: obs[f"{cam}_image"] for key, cam in CAMERAS.items()}


def bench_suite(suite: str, args: argparse.Namespace) -> tuple[dict, dict[str, dict[str, np.ndarray]]]:
    """All measurements for task 0 of `suite`, and both profiles' frames of init state 0."""
    states = evaluation_init_states(suite, 0)
    envs, build_s = {}, {}
    for profile in RENDER_PROFILES:
        start = time.perf_counter()
        envs[profile] = make_env(suite, 0, cameras=True, image_size=SIZE, render_profile=profile)
        build_s[profile] = time.perf_counter() - start
    actions = np.random.default_rng(0).uniform(-0.5, 0.5, size=(args.steps, 7))
    frames = {p: {c: [] for c in CAMERAS} for p in RENDER_PROFILES}
    rates = {p: [] for p in RENDER_PROFILES}
    for rep in range(args.reps):
        order = RENDER_PROFILES if rep % 2 == 0 else RENDER_PROFILES[::-1]
        for profile in order:
            for key, cam in CAMERAS.items():
                frames[profile][key].append(frame_ms(envs[profile], cam, args.frames))
            rates[profile].append(steps_per_s(envs[profile], states[0], actions))
    diffs = {c: [] for c in CAMERAS}
    shown = {}
    for i in range(args.states):
        pair = {p: images(envs[p], states[i]) for p in RENDER_PROFILES}
        for key in CAMERAS:
            a, b = (pair[p][key].astype(np.float64) for p in RENDER_PROFILES)
            diffs[key].append(float(np.abs(a - b).mean()))
        shown = shown or pair
    result = {
        "suite": suite,
        "task_id": 0,
        "build_s": build_s,
        "visual_faces": {p: visual_face_count(envs[p].sim.model._model) for p in RENDER_PROFILES},
        "frame_ms": {p: {c: statistics.median(v) for c, v in frames[p].items()} for p in RENDER_PROFILES},
        "steps_per_s": {p: statistics.median(v) for p, v in rates.items()},
        "mean_abs_diff": {c: {"mean": float(np.mean(v)), "max": float(np.max(v))} for c, v in diffs.items()},
        "runs": {"frame_ms": frames, "steps_per_s": rates},
    }
    for env in envs.values():
        env.close()
    return result, shown


def _fast_variant(env, samples: int, reflection: bool) -> None:
    """Put back one of the things the fast profile turns off (for the ablation)."""
    import mujoco

    ctx = env.sim._render_context_offscreen
    env.make_gl_current()
    if ctx.con.offSamples != samples:
        env.sim.model._model.vis.quality.offsamples = samples
        ctx.con.free()
        ctx._set_mujoco_context_and_buffers()
    ctx.scn.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = int(reflection)


ABLATION = {
    "fast (decimated, no MSAA, no reflections)": (0, False),
    "fast + reflections": (0, True),
    "fast + 4x MSAA": (4, False),
    "fast + 4x MSAA + reflections": (4, True),
}


def ablation(suite: str, args: argparse.Namespace) -> dict:
    """Frame times of the fast profile with each switched-off feature put back."""
    env = make_env(suite, 0, cameras=True, image_size=SIZE, render_profile="fast")
    env.reset_to(evaluation_init_states(suite, 0)[0])
    runs = {name: {c: [] for c in CAMERAS} for name in ABLATION}
    for _ in range(args.reps):
        for name, (samples, reflection) in ABLATION.items():
            _fast_variant(env, samples, reflection)
            for key, cam in CAMERAS.items():
                runs[name][key].append(frame_ms(env, cam, args.frames))
    env.close()
    return {name: {c: statistics.median(v) for c, v in r.items()} for name, r in runs.items()}


def side_by_side(shown: dict[str, dict[str, dict[str, np.ndarray]]]) -> bytes:
    """Rows: suites; columns: agentview upstream | fast, eye-in-hand upstream | fast."""
    from PIL import Image, ImageDraw

    scale, label_h = 2, 14
    columns = [(c, p) for c in CAMERAS for p in RENDER_PROFILES]
    cell = SIZE * scale
    canvas = Image.new("RGB", (cell * len(columns), label_h + cell * len(shown)), "white")
    draw = ImageDraw.Draw(canvas)
    for j, (cam, profile) in enumerate(columns):
        draw.text((j * cell + 4, 1), f"{cam} / {profile}", fill="black")
    for i, (suite, pair) in enumerate(shown.items()):
        for j, (cam, profile) in enumerate(columns):
            tile = Image.fromarray(pair[profile][cam]).resize((cell, cell), Image.NEAREST)
            canvas.paste(tile, (j * cell, label_h + i * cell))
        draw.text((4, label_h + i * cell + 2), suite, fill="yellow")
    out = io.BytesIO()
    canvas.save(out, format="PNG")
    return out.getvalue()


def markdown(report: dict) -> str:
    m = report["machine"]
    lines = [
        "# Render benchmark: upstream vs fast",
        "",
        f"Machine: {m['cpu']} ({m['cores']} cores), GL `{m['gl']}` / {m['renderer']}, "
        f"MuJoCo {m['mujoco']}; load average at start {m['loadavg']}.",
        f"Command: `{report['command']}` ({report['reps']} interleaved runs, medians; "
        f"{SIZE}x{SIZE}, task 0). Image difference: mean |upstream - fast| (0-255) over "
        f"{report['states']} evaluation init states (mean / max).",
        "",
        "| suite | visual faces up → fast | agentview ms up / fast | eye-in-hand ms up / fast "
        "| steps/s 2 cams up / fast | speed-up | diff agentview | diff eye-in-hand |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in report["suites"]:
        f, s, d, n = r["frame_ms"], r["steps_per_s"], r["mean_abs_diff"], r["visual_faces"]
        lines.append(
            f"| {r['suite']} | {n['upstream']:,} → {n['fast']:,} "
            f"| {f['upstream']['agentview']:.1f} / {f['fast']['agentview']:.1f} "
            f"| {f['upstream']['eye_in_hand']:.1f} / {f['fast']['eye_in_hand']:.1f} "
            f"| {s['upstream']:.2f} / {s['fast']:.2f} | {s['fast'] / s['upstream']:.1f}× "
            f"| {d['agentview']['mean']:.2f} / {d['agentview']['max']:.2f} "
            f"| {d['eye_in_hand']['mean']:.2f} / {d['eye_in_hand']['max']:.2f} |"
        )
    lines += [
        "",
        "Side by side (init state 0): `render_side_by_side.png`. By construction the fast frames "
        "differ in: aliased edges (no MSAA), no mirrored re-render on reflective boxes (LIBERO's "
        "stove top turns from a bright reflection to its grey material), and simplified "
        "silhouettes of large meshes; textures keep their seams.",
        "",
    ]
    if report.get("ablation"):
        lines += [
            f"What the fast frame time is made of ({report['ablation_suite']} task 0, which has "
            "LIBERO's reflective stove; each row puts back something the profile turns off):",
            "",
            "| variant | agentview ms | eye-in-hand ms |",
            "|---|---|---|",
        ]
        for name, ms in report["ablation"].items():
            lines.append(f"| {name} | {ms['agentview']:.1f} | {ms['eye_in_hand']:.1f} |")
        lines.append("")
    return "\n".join(lines)


def machine() -> dict:
    import mujoco

    cpu = platform.processor() or platform.machine()
    with open("/proc/cpuinfo", encoding="utf-8") as f:
        names = [line.split(":", 1)[1].strip() for line in f if line.startswith("model name")]
    return {
        "cpu": names[0] if names else cpu,
        "cores": os.cpu_count(),
        "gl": configure_gl(),
        "renderer": renderer_string(),
        "mujoco": mujoco.__version__,
        "loadavg": " ".join(f"{x:.1f}" for x in os.getloadavg()),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--reps", type=int, default=5, help="interleaved runs per measurement")
    parser.add_argument("--steps", type=int, default=20, help="env steps per steps/s run")
    parser.add_argument("--frames", type=int, default=5, help="frames per frame-time run")
    parser.add_argument("--states", type=int, default=5, help="init states for image similarity")
    parser.add_argument("--suites", default=",".join(SUITES))
    parser.add_argument("--ablation-suite", default="libero_spatial", help="'' to skip")
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args()
    user_gl = [f"MUJOCO_GL={os.environ['MUJOCO_GL']}"] if "MUJOCO_GL" in os.environ else []
    report = {
        "command": " ".join([*user_gl, ".venv/bin/python", "benchmarks/render.py", *sys.argv[1:]]),
        "machine": machine(),
        "reps": args.reps,
        "states": args.states,
        "suites": [],
    }
    shown = {}
    for suite in args.suites.split(","):
        result, shown[suite] = bench_suite(suite, args)
        report["suites"].append(result)
        print(json.dumps({k: result[k] for k in ("suite", "frame_ms", "steps_per_s", "mean_abs_diff")}), flush=True)
    if args.ablation_suite:
        report["ablation_suite"] = args.ablation_suite
        report["ablation"] = ablation(args.ablation_suite, args)
    write_atomic(args.out / "render.json", json.dumps(report, indent=2).encode())
    write_atomic(args.out / "render.md", markdown(report).encode())
    write_atomic(args.out / "render_side_by_side.png", side_by_side(shown))
    print(markdown(report))


if __name__ == "__main__":
    main()
