"""A contact sheet of evaluation videos (``t2s eval RUN --video DIR``): one row per video.

Six frames from the first 300 steps of each episode, both cameras side by side as the
videos hold them, written as one JPEG, to show a failure next to a success in a results file:

    python benchmarks/episode_sheet.py OUT.jpg DIR/ep002-success.mp4 DIR/ep000-fail.mp4
"""

from __future__ import annotations

import argparse

import cv2
import numpy as np


def frames_of(path: str) -> list[np.ndarray]:
    capture, frames = cv2.VideoCapture(path), []
    while (frame := capture.read())[0]:
        frames.append(frame[1])
    if not frames:
        raise SystemExit(f"{path}: no frames (not a video?)")
    return frames


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out")
    parser.add_argument("videos", nargs="+")
    parser.add_argument("--frames", type=int, default=6)
    parser.add_argument("--until", type=int, default=300, help="last step shown")
    args = parser.parse_args()
    rows = []
    for path in args.videos:
        frames = frames_of(path)
        picks = np.linspace(0, min(len(frames) - 1, args.until), args.frames).astype(int)
        rows.append(np.concatenate([frames[i] for i in picks], axis=1))
    cv2.imwrite(args.out, np.concatenate(rows, axis=0), [cv2.IMWRITE_JPEG_QUALITY, 85])


if __name__ == "__main__":
    main()
