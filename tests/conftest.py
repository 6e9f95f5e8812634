"""Shared fixtures. Environments are expensive (seconds to build): share them per module."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest


def video_frames(path: Path) -> int:
    """How many frames an MP4 holds, as a player decodes them."""
    import cv2

    capture, frames = cv2.VideoCapture(str(path)), 0
    while capture.read()[0]:
        frames += 1
    return frames


def run_cli(*args: str, timeout: float = 600) -> subprocess.CompletedProcess:
    """Run the real `t2s` command line in a fresh process."""
    return subprocess.run(
        [sys.executable, "-m", "t2s.cli.main", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        env={**os.environ, "COLUMNS": "200"},
    )


@pytest.fixture(scope="session")
def cli():
    return run_cli


#: The small real dataset the feature, training and evaluation tests share.
SMALL_SUITE, SMALL_TASK, SMALL_SIZE, SMALL_DEMOS = "libero_goal", 8, 64, 2


@pytest.fixture(scope="session")
def small_demos(tmp_path_factory) -> Path:
    """Two real demos of libero_goal task 8 ("put the bowl on the plate"), 64×64 images."""
    from t2s.data.generate import DatasetSpec, GenerateRequest, generate

    out = tmp_path_factory.mktemp("small_demos")
    generate(GenerateRequest(SMALL_SUITE, [SMALL_TASK], SMALL_DEMOS, out, DatasetSpec(image_size=SMALL_SIZE)))
    return out
