"""Safe to run twice, safe to run out of disk: one writer per directory, nothing good lost."""

from __future__ import annotations

import contextlib
import errno
import json
import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from conftest import SMALL_SUITE, SMALL_TASK, HashEvaluator
from t2s import T2SError
from t2s.data.features import build_features, default_cache_dir
from t2s.files import LOCK_FILE, directory_lock
from t2s.lifelong.config import profile
from t2s.lifelong.results import RESULTS_FILE
from t2s.lifelong.runner import LifelongRun, RunRequest

HOLDER = """
import sys, time
from t2s.files import directory_lock
with directory_lock(sys.argv[1], "a test job"):
    print("locked", flush=True)
    time.sleep(600)
"""


@contextlib.contextmanager
def held(directory: Path) -> Iterator[subprocess.Popen]:
    """Another process holding ``directory`` until the block ends (then killed, as by kill -9)."""
    holder = subprocess.Popen([sys.executable, "-c", HOLDER, str(directory)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        yield holder
    finally:
        holder.kill()
        holder.wait()


@pytest.fixture(scope="module")
def data(small_demos: Path) -> Path:
    build_features(small_demos)
    return small_demos


def _request(data: Path, out: Path) -> RunRequest:
    config = profile("smoke").with_overrides(train={"epochs": 1}, eval={"episodes": 4}, policy={"head": "mse"})
    return RunRequest(SMALL_SUITE, "sequential", [SMALL_TASK, SMALL_TASK], data, out, config)


def test_a_held_directory_is_refused_naming_its_holder_and_a_killed_holders_lock_is_taken_over(tmp_path: Path):
    with held(tmp_path) as holder, pytest.raises(T2SError, match=rf"in use by pid {holder.pid} on .*a test job"):
        with directory_lock(tmp_path, "a second job"):
            pass
    # The holder was killed without unlocking: its file is still there, its lock is not.
    assert f"pid {holder.pid}" in (tmp_path / LOCK_FILE).read_text()
    with directory_lock(tmp_path, "the next job"):
        assert f"pid {os.getpid()}" in (tmp_path / LOCK_FILE).read_text()


def test_a_run_refuses_a_directory_another_process_writes(data: Path, tmp_path: Path):
    out = tmp_path / "run"
    run = LifelongRun.start(_request(data, out), evaluator=HashEvaluator())
    with held(out) as holder:
        with pytest.raises(T2SError, match=f"in use by pid {holder.pid}"):
            run.run()
        assert not (out / RESULTS_FILE).exists()  # refused before writing anything
    assert run.run().finished_tasks == 2  # the holder is gone


def test_data_making_waits_for_a_held_directory_then_goes_on(data: Path):
    """Two sweeps started together on one data directory: the second waits, then finds it made."""
    cache = default_cache_dir(data)
    with held(cache) as holder:
        waiting = subprocess.Popen([sys.executable, "-m", "t2s.cli.main", "features", "build", "--data", str(data)],
                                   stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True)
        line = waiting.stderr.readline()
        assert f"waiting for {cache}, in use by pid {holder.pid}" in line
        assert waiting.poll() is None  # still waiting while the holder lives
    assert waiting.wait(timeout=300) == 0, waiting.stderr.read()
    assert f"pid {waiting.pid}" in (cache / LOCK_FILE).read_text()


def _fill(disk: Path) -> None:
    """Write to ``disk`` until it has no byte left."""
    with open(disk / "filler", "wb", buffering=0) as f:
        for size in (1 << 20, 1 << 12, 1):
            try:
                while True:
                    f.write(b"\0" * size)
            except OSError as err:
                assert err.errno == errno.ENOSPC


class FillsTheDisk(HashEvaluator):
    """Fills the disk right after its ``at``-th evaluation, keeping results.json's bytes then."""

    def __init__(self, disk: Path, results: Path, at: int) -> None:
        super().__init__()
        self.disk, self.results, self.at, self.before = disk, results, at, b""

    def evaluate(self, policy, job):
        episodes = super().evaluate(policy, job)
        if self.calls == self.at:
            self.before = self.results.read_bytes()
            _fill(self.disk)
        return episodes


@pytest.fixture
def small_disk(tmp_path: Path) -> Iterator[Path]:
    """A real 64 MiB tmpfs: the run writes to it until it is full."""
    disk = tmp_path / "disk"
    disk.mkdir()
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64m", "tmpfs", str(disk)], capture_output=True,
                             text=True)
    if mounted.returncode != 0:
        pytest.skip(f"a full disk needs a tmpfs mount, which this user may not make: {mounted.stderr.strip()}")
    try:
        yield disk
    finally:
        subprocess.run(["umount", str(disk)], check=True)


def test_a_full_disk_stops_a_run_with_a_clear_error_and_the_last_good_results_resume(
        data: Path, tmp_path: Path, small_disk: Path):
    whole = LifelongRun.start(_request(data, tmp_path / "whole"), evaluator=HashEvaluator()).run()
    out = small_disk / "run"
    fills = FillsTheDisk(small_disk, out / RESULTS_FILE, at=2)  # while task 1 trains
    with pytest.raises(T2SError, match=r"cannot write .*results.json \(its last complete version is kept\): "
                                       r"the disk is full"):
        LifelongRun.start(_request(data, out), evaluator=fills).run()
    assert (out / RESULTS_FILE).read_bytes() == fills.before
    assert json.loads(fills.before)["finished_tasks"] == 1  # task 0 done, task 1 to train again
    assert not [p for p in out.rglob("*") if ".tmp-" in p.name]  # no half-written file left behind
    (small_disk / "filler").unlink()
    resumed = LifelongRun.open(out, evaluator=HashEvaluator()).run()
    assert resumed.matrix() == whole.matrix()
    assert [e.episode_results for e in resumed.evaluations] == [e.episode_results for e in whole.evaluations]
