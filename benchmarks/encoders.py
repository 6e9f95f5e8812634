"""Encoder benchmark: EfficientNet-Lite0 torch eager vs onnxruntime, and MiniLM per instruction.

Vision, ms per 128×128 image at batch 1, 16 and 64 (the 4×4×1280 map; pooling is a
negligible mean), for
- `torch raw`: the eager module with torch's default float mode — the baseline;
- `torch`: `VisionEncoder(backend="torch")`, which flushes denormals while it runs;
- `onnxruntime`: `VisionEncoder(backend="onnxruntime")`, the default.
Language: ms per instruction for `LanguageEncoder.encode` on LIBERO-style instructions.

The machine is shared and noisy, so every number is the median of --reps runs, the
variants interleaved within each rep so that load hits them alike, and the load average is
recorded. Writes benchmarks/results/encoders.{json,md} (encoders-threadsN.* with --threads N).

Run:  .venv/bin/python benchmarks/encoders.py [--reps 5] [--threads N] [--cache-dir DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import onnxruntime
import torch

from t2s.models.encoders import LanguageEncoder, VisionEncoder
from t2s.models.encoders.vision import _FeatureMap
from t2s.threads import torch_threads

RESULTS = Path(__file__).resolve().parent / "results"
BATCHES = (1, 16, 64)
SIZE = 128
INSTRUCTIONS = [
    "put the bowl on the plate",
    "open the middle drawer of the cabinet",
    "put the wine bottle on top of the cabinet",
    "turn on the stove",
    "pick up the alphabet soup and place it in the basket",
    "pick up the black bowl between the plate and the ramekin and place it on the plate",
    "push the plate to the front of the stove",
    "put the cream cheese in the bowl",
]


def write_atomic(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp")
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.replace(tmp, path)


def seconds(fn: Callable[[], object]) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def rendered_like(n: int) -> np.ndarray:
    """Smooth shaded blobs plus sensor-like noise: closer to renders than white noise."""
    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:SIZE, 0:SIZE] / SIZE
    out = np.empty((n, SIZE, SIZE, 3), dtype=np.uint8)
    for i in range(n):
        cx, cy, r = rng.uniform(0.2, 0.8, 3)
        blob = np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (0.1 * r))
        img = 60 + 150 * blob[..., None] * rng.uniform(0.3, 1.0, 3) + rng.normal(0, 6, (SIZE, SIZE, 3))
        out[i] = np.clip(img, 0, 255)
    return out


def vision_variants(cache_dir: Path | None, threads: int | None) -> dict[str, Callable[[np.ndarray], object]]:
    raw = _FeatureMap(SIZE)

    @torch.inference_mode()
    def torch_raw(images: np.ndarray) -> object:
        x = (images.transpose(0, 3, 1, 2).astype(np.float32) - 127.0) / 128.0
        with torch_threads(threads):
            return raw(torch.from_numpy(np.ascontiguousarray(x)))

    return {
        "torch raw": torch_raw,
        "torch": VisionEncoder(backend="torch", threads=threads).encode,
        "onnxruntime": VisionEncoder(backend="onnxruntime", cache_dir=cache_dir, threads=threads).encode,
    }


def bench_vision(reps: int, cache_dir: Path | None, threads: int | None) -> dict[str, dict[int, float]]:
    variants = vision_variants(cache_dir, threads)
    images = rendered_like(max(BATCHES))
    times: dict[str, dict[int, list[float]]] = {v: {b: [] for b in BATCHES} for v in variants}
    for fn in variants.values():  # warm-up: first calls allocate and pick kernels
        fn(images[:16])
    for _ in range(reps):
        for batch in BATCHES:
            for name, fn in variants.items():
                times[name][batch].append(seconds(lambda fn=fn, batch=batch: fn(images[:batch])) * 1000 / batch)
    return {v: {b: statistics.median(t) for b, t in per.items()} for v, per in times.items()}


def bench_language(reps: int, threads: int | None) -> dict[str, float]:
    start = time.perf_counter()
    encoder = LanguageEncoder() if threads is None else LanguageEncoder(threads=threads)
    load_s = time.perf_counter() - start
    encoder.encode(INSTRUCTIONS[:2])
    runs = [seconds(lambda: encoder.encode(INSTRUCTIONS)) * 1000 / len(INSTRUCTIONS) for _ in range(reps)]
    return {"load_s": load_s, "ms_per_instruction": statistics.median(runs), "threads": encoder.threads}


def machine(threads: int | None) -> dict:
    with open("/proc/cpuinfo", encoding="utf-8") as f:
        names = [line.split(":", 1)[1].strip() for line in f if line.startswith("model name")]
    return {
        "cpu": names[0] if names else platform.machine(),
        "cores": os.cpu_count(),
        "torch": torch.__version__,
        "threads": threads or f"default ({torch.get_num_threads()})",
        "onnxruntime": onnxruntime.__version__,
        "loadavg": " ".join(f"{x:.1f}" for x in os.getloadavg()),
    }


def markdown(report: dict) -> str:
    m, vision, lang = report["machine"], report["vision"], report["language"]
    base = vision["torch raw"]
    lines = [
        "# Encoder benchmark",
        "",
        f"Machine: {m['cpu']} ({m['cores']} cores, shared), torch {m['torch']}, "
        f"onnxruntime {m['onnxruntime']}, intra-op threads {m['threads']}; load average at start {m['loadavg']}, "
        f"at end {report['loadavg_end']}.",
        "",
        f"Command: `{report['command']}` — median of {report['reps']} interleaved runs.",
        "",
        f"EfficientNet-Lite0 4×4×1280 map, {SIZE}×{SIZE} uint8 images, ms per image "
        "(ratio: speed-up over `torch raw` in the same run):",
        "",
        "| backend | " + " | ".join(f"batch {b}" for b in BATCHES) + " |",
        "|---|" + "---|" * len(BATCHES),
    ]
    for name, per in vision.items():
        cells = [f"{per[b]:.1f} ({base[b] / per[b]:.1f}×)" for b in BATCHES]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    lines += [
        "",
        f"all-MiniLM-L6-v2: {lang['ms_per_instruction']:.1f} ms per instruction "
        f"({len(INSTRUCTIONS)} LIBERO instructions, one at a time, {lang['threads']} thread(s)); "
        f"load {lang['load_s']:.1f} s.",
        "",
    ]
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--reps", type=int, default=5)
    parser.add_argument("--cache-dir", type=Path, default=None, help="ONNX export cache (default $T2S_CACHE_DIR)")
    parser.add_argument("--threads", type=int, default=None, help="intra-op threads (default: the backends')")
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args()
    command = f"python benchmarks/encoders.py --reps {args.reps}" + (
        f" --threads {args.threads}" if args.threads else "")
    report = {"machine": machine(args.threads), "reps": args.reps, "command": command}
    report["vision"] = bench_vision(args.reps, args.cache_dir, args.threads)
    report["language"] = bench_language(args.reps, args.threads)
    report["loadavg_end"] = " ".join(f"{x:.1f}" for x in os.getloadavg())
    stem = "encoders" + (f"-threads{args.threads}" if args.threads else "")
    write_atomic(args.out / f"{stem}.json", json.dumps(report, indent=2).encode())
    write_atomic(args.out / f"{stem}.md", markdown(report).encode())
    print(markdown(report))


if __name__ == "__main__":
    main()
