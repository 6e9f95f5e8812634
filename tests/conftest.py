"""Shared fixtures. Environments are expensive (seconds to build): share them per module."""

# First: importing t2s pins the simulator's numpy kernels before numpy loads, as the CLI does.
import t2s  # noqa: F401, I001

import hashlib
import os
import subprocess
import sys
from pathlib import Path

# Under pytest-xdist (-n 2 on 2 cores) each worker, and every process it starts, runs torch on
# one thread: two workers of two threads each stall every parallel op the other descheduled.
if os.environ.get("PYTEST_XDIST_WORKER"):
    os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np
import pytest
import torch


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


class Interrupted(Exception):
    """What the stand-in raises to cut a run short, as a crash or a kill would."""


class HashEvaluator:
    """Stands in for the simulator (``t2s.lifelong.evaluation.Evaluator``): episode i succeeds
    iff bit i of a hash of the actions the policy takes for the task on a fixed probe of
    observations is set, so an evaluation changes exactly when what the policy does changes. ``fail_at``:
    the n-th evaluation raises :class:`Interrupted` instead, as a crash there would."""

    may_copy = True

    def __init__(self, fail_at: int | None = None) -> None:
        self.calls, self.fail_at = 0, fail_at

    def evaluate(self, policy, job) -> tuple[list, float]:
        from t2s.envs.rollout import EpisodeResult

        self.calls += 1
        if self.calls == self.fail_at:
            raise Interrupted
        config, g = policy.config, torch.Generator().manual_seed(0)
        language = torch.as_tensor(job.language, dtype=torch.float32)
        histories = [policy.new_history(language, sampling_seed=i) for i in range(2)]
        actions = []
        with policy.acting(job.task):  # a few steps of two rollouts on a fixed probe, as the simulator would
            for _ in range(3):
                for h in histories:
                    h.push(torch.randn(config.proprio_dim, generator=g), torch.randn(config.view_shape(), generator=g),
                           torch.randn(config.view_shape(), generator=g))
                actions.append(policy.act_batch(histories, job.task).numpy())
        digest = hashlib.sha256(np.stack(actions).tobytes() + repr((job.seed, job.first_state)).encode()).digest()
        bits = np.unpackbits(np.frombuffer(digest, np.uint8))
        return [EpisodeResult(job.first_state + i, job.seed, bool(bits[i]), i + 1) for i in range(job.episodes)], 0.0

    def close(self) -> None:
        pass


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
