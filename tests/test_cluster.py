"""Ray: a real two-node cluster on this machine (`ray start --head`, a second node joining
it); evaluation envs as Ray actors and a sweep's cells as Ray tasks give what they give
without Ray, and a node lost mid-sweep loses nothing."""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import SMALL_SIZE, SMALL_SUITE, SMALL_TASK
from t2s import T2SError
from t2s.envs.rollout import EnvPool, EnvSpec
from t2s.envs.suites import evaluation_init_states
from t2s.lifelong.results import RunResults
from t2s.lifelong.sweep import SweepSpec, run_cell
from test_rollout import Recorder

ray = pytest.importorskip("ray", reason="the cluster extra: pip install -e '.[cluster]'")
RAY = str(Path(sys.executable).parent / "ray")
SMOKE = ["--profile", "smoke", "--tasks", f"{SMALL_TASK},{SMALL_TASK}", "--set", "train.epochs=1",
         "--set", "eval.episodes=1", "--set", "eval.max_steps=3", "--set", "eval.workers=1",
         "--image-size", str(SMALL_SIZE), "--demos-per-task", "2", "--action-noise", "0"]
CELLS = ("sequential/seed0", "t2s/seed0")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


#: A cluster of this machine's loopback, for tests: no token authentication (Ray turns it on
#: for every cluster started after any local Ray wrote ~/.ray/auth_token, and then a node
#: started with `ray start --address` is refused), no usage report.
CLUSTER_ENV = {"RAY_AUTH_MODE": "disabled", "RAY_USAGE_STATS_ENABLED": "0"}


def _ray(*args: str) -> None:
    done = subprocess.run([RAY, *args], capture_output=True, text=True, timeout=180, env={**os.environ, **CLUSTER_ENV})
    assert done.returncode == 0, f"ray {' '.join(args)} failed:\n{done.stderr[-2000:]}"


@pytest.fixture(scope="module")
def cluster():
    """A head node and a second node (resource ``second``), one CPU each, stopped afterwards."""
    port, second_port = _free_port(), _free_port()
    address = f"127.0.0.1:{port}"
    saved = {name: os.environ.get(name) for name in CLUSTER_ENV}
    os.environ.update(CLUSTER_ENV)  # this process and the sweeps it starts join the cluster alike
    _ray("start", "--head", "--node-ip-address", "127.0.0.1", "--port", str(port), "--num-cpus", "1",
         "--include-dashboard=false", "--disable-usage-stats")
    try:
        _ray("start", "--address", address, "--node-ip-address", "127.0.0.1", "--num-cpus", "1",
             "--node-manager-port", str(second_port), "--resources", json.dumps({"second": 1}))
        os.environ["RAY_ADDRESS"] = address
        ray.init(address=address, logging_level="ERROR", log_to_driver=False)
        deadline = time.monotonic() + 60
        while len([n for n in ray.nodes() if n["Alive"]]) < 2 and time.monotonic() < deadline:
            time.sleep(0.5)
        yield {"address": address, "second_port": second_port,
               "second_id": next(n["NodeID"] for n in ray.nodes() if "second" in n["Resources"])}
    finally:
        ray.shutdown()
        os.environ.pop("RAY_ADDRESS", None)
        subprocess.run([RAY, "stop", "--force"], capture_output=True, timeout=180)
        for name, value in saved.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value


@pytest.fixture(scope="module")
def data_root(small_demos: Path, tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("cluster_data")
    shutil.copytree(small_demos, root / SMALL_SUITE)
    return root


def _sweep_args(data_root: Path, out: Path, *extra: str) -> list[str]:
    return ["sweep", "--suites", SMALL_SUITE, "--algos", "sequential,t2s", "--data-root", str(data_root),
            "--out", str(out), *SMOKE, *extra]


def _matrices(out: Path) -> dict[str, tuple]:
    """Per cell: its success matrix and every evaluation's episodes (success, steps, failure)."""
    runs = {c: RunResults.load(out / SMALL_SUITE / c) for c in CELLS}
    return {c: (r.finished_tasks, r.matrix(), [[(x["success"], x["steps"], x["failure"]) for x in e.episode_results]
                                              for e in r.evaluations]) for c, r in runs.items()}


@pytest.fixture(scope="module")
def local_sweep(cli, data_root: Path, tmp_path_factory) -> dict[str, list]:
    out = tmp_path_factory.mktemp("local") / "sweep"
    done = cli(*_sweep_args(data_root, out, "--max-parallel", "2"), timeout=900)
    assert done.returncode == 0, done.stderr
    return _matrices(out)


@pytest.mark.slow
def test_ray_env_actors_give_the_episodes_of_env_processes(cluster):
    spec = EnvSpec(SMALL_SUITE, SMALL_TASK, image_size=SMALL_SIZE, vision="pooled")
    states = evaluation_init_states(SMALL_SUITE, SMALL_TASK)
    seen = {}
    for backend in ("process", "ray"):
        recorder = Recorder()
        with EnvPool(spec, 2, backend) as pool:
            seen[backend] = pool.evaluate(recorder, states, [0, 1, 2], max_steps=4, seed=5), recorder.first
    (process, first_process), (on_ray, first_ray) = seen["process"], seen["ray"]
    assert on_ray == process and len(first_ray) == 3
    for k in first_process:
        assert np.array_equal(first_ray[k]["features"], first_process[k]["features"])
        assert np.array_equal(first_ray[k]["agentview_rgb"], first_process[k]["agentview_rgb"])


@pytest.mark.slow
def test_a_dead_env_actor_fails_its_episode_and_evaluation_goes_on(cluster):
    spec = EnvSpec(SMALL_SUITE, SMALL_TASK, image_size=SMALL_SIZE)
    states = evaluation_init_states(SMALL_SUITE, SMALL_TASK)
    with EnvPool(spec, 1, "ray") as pool:
        first_actor = pool.workers[0].actor

        def kill_actor(call: int) -> None:
            if call == 2:
                ray.kill(first_actor)

        results = pool.evaluate(Recorder(on_step=kill_actor), states, [0, 1], max_steps=4, seed=0)
        assert pool.workers[0].actor is not first_actor, "the dead actor was not replaced"
    assert "died" in results[0].failure and not results[0].success
    assert results[1].failure == "timeout" and results[1].steps == 4


@pytest.mark.slow
def test_a_sweep_on_ray_gives_the_local_results_even_when_a_node_dies_mid_sweep(
        cluster, data_root: Path, local_sweep, tmp_path: Path):
    """Each cell a Ray task; the second node's raylet is killed while it runs one: Ray runs
    that cell again on the head, which continues it, and the sweep finishes with the same
    success matrices and episodes as the sweep run without Ray."""
    out = tmp_path / "sweep"
    sweep = subprocess.Popen([sys.executable, "-m", "t2s.cli.main", *_sweep_args(data_root, out, "--ray",
                                                                               cluster["address"])],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                             env={**os.environ, "COLUMNS": "200"})
    logs = [out / SMALL_SUITE / c / "log.txt" for c in CELLS]
    deadline = time.monotonic() + 600
    while time.monotonic() < deadline and not any(
            log.exists() and cluster["second_id"] in log.read_text() for log in logs):
        time.sleep(0.5)
    raylet = subprocess.run(["pgrep", "-f", f"raylet.*--node_manager_port={cluster['second_port']}"],
                            capture_output=True, text=True).stdout.split()
    assert raylet, "the second node's raylet was not found"
    os.kill(int(raylet[0]), signal.SIGKILL)
    stdout, stderr = sweep.communicate(timeout=900)
    assert sweep.returncode == 0, stderr
    assert _matrices(out) == local_sweep
    assert list((out / SMALL_SUITE).glob("*/seed0/failed.json")) == []
    logs = {c: (out / SMALL_SUITE / c / "log.txt").read_text() for c in CELLS}
    assert all("on Ray node" in log for log in logs.values()), "each cell's log names the node it ran on"
    assert any(log.count("on Ray node") == 2 for log in logs.values()), "the lost node's cell ran again"


def test_a_cluster_nobody_runs_is_a_clear_error_not_a_hang(cli, data_root: Path, tmp_path: Path):
    with socket.socket() as s:  # a port nothing listens at
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    refused = cli(*_sweep_args(data_root, tmp_path / "sweep", "--ray", f"127.0.0.1:{port}"), timeout=300)
    assert refused.returncode == 2 and "no Ray cluster answers" in refused.stderr
    assert "Traceback" not in refused.stderr


def test_a_node_that_cannot_see_the_sweep_directory_says_so(tmp_path: Path):
    spec = SweepSpec(suites=[SMALL_SUITE], algos=["sequential"], seeds=[0], profile="smoke")
    with pytest.raises(T2SError, match="cannot see the sweep directory .* shared|mounts at the same path"):
        run_cell(spec, spec.cells()[0], tmp_path / "elsewhere")
