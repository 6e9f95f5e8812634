"""Rollout videos: what the policy saw, episode by episode (`t2s eval --video DIR`).

A success rate says how often; the video says how a policy fails (a missed grasp, a
drop, a freeze), which is what one needs to fix it. Each episode becomes one MP4,
agentview and eye-in-hand side by side at the control rate, named by its evaluation init
state and outcome: ``DIR/ep003-fail.mp4``.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from t2s.envs.rollout import CAMERAS, EpisodeResult
from t2s.files import TMP_MARK

FPS = 20  # LIBERO's control frequency: the video plays in real time


class VideoRecorder:
    """Collects each live episode's frames; writes the episode's file when it ends."""

    def __init__(self, out: Path) -> None:
        self.out = Path(out)
        self.out.mkdir(parents=True, exist_ok=True)
        self.frames: dict[int, list[np.ndarray]] = {}

    def frame(self, episode: int, obs: dict[str, np.ndarray]) -> None:
        self.frames.setdefault(episode, []).append(np.concatenate([obs[k] for k in CAMERAS], axis=1))

    def finish(self, result: EpisodeResult) -> Path | None:
        """Write the episode's MP4 (atomically: a temporary name, then a rename)."""
        frames = self.frames.pop(result.episode, [])
        if not frames:
            return None
        import cv2

        path = self.out / f"ep{result.episode:03d}-{'success' if result.success else 'fail'}.mp4"
        tmp = path.with_name(f".{path.stem}{TMP_MARK}{os.getpid()}.mp4")  # cv2 picks the format by suffix
        height, width = frames[0].shape[:2]
        writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter.fourcc(*"mp4v"), FPS, (width, height))
        for image in frames:
            writer.write(cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
        writer.release()
        os.replace(tmp, path)
        return path
