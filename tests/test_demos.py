"""Demonstration datasets: LIBERO's layout, the loader, generation, resume, validation."""

from __future__ import annotations

import json
import os
import pickle
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from t2s import T2SError
from t2s.data import DemoFile
from t2s.data.generate import MANIFEST, PARTIAL_DIR, DatasetSpec, GenerateRequest, demo_file_path, generate
from t2s.envs.libero_env import OBS_SOURCES
from t2s.envs.render_profiles import check_same_render_profile
from t2s.envs.suites import get_task

SUITE, TASK = "libero_object", 0
SIZE = 64  # small images keep rendering fast; the layout is the same at 128


# -- a tiny file in the official layout (as LIBERO's create_dataset.py writes it) ---------
def write_official_fixture(path: Path, lengths=(5, 4), size=(6, 8), state_dim=12) -> list[np.ndarray]:
    """Two demos with flipped ("opengl") images; returns the upright agentview frames."""
    rng = np.random.default_rng(0)
    upright = []
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        for i, t in enumerate(lengths):
            g = data.create_group(f"demo_{i}")
            img = rng.integers(0, 255, (t, *size, 3), dtype=np.uint8)
            upright.append(img)
            states = rng.normal(size=(t, state_dim))
            g.create_dataset("actions", data=rng.uniform(-1, 1, (t, 7)))
            g.create_dataset("states", data=states)
            g.create_dataset("robot_states", data=rng.normal(size=(t, 9)))
            done = np.zeros(t, np.uint8)
            done[-1] = 1
            g.create_dataset("rewards", data=done)
            g.create_dataset("dones", data=done)
            obs = g.create_group("obs")
            obs.create_dataset("agentview_rgb", data=img[:, ::-1], chunks=(1, *size, 3), compression="gzip")
            obs.create_dataset("eye_in_hand_rgb", data=img[:, ::-1])
            for key, width in (("joint_states", 7), ("gripper_states", 2), ("ee_pos", 3), ("ee_ori", 3),
                               ("ee_states", 6)):
                obs.create_dataset(key, data=rng.normal(size=(t, width)))
            g.attrs["num_samples"] = t
            g.attrs["init_state"] = states[0]
            g.attrs["model_file"] = "<mujoco/>"
        data.attrs["env_name"] = "Libero_Floor_Manipulation"
        data.attrs["problem_info"] = json.dumps(
            {"problem_name": "libero_floor_manipulation", "domain_name": "robosuite",
             "language_instruction": "pick the soup"}
        )
        data.attrs["bddl_file_name"] = "libero/libero/bddl_files/libero_object/pick.bddl"
        data.attrs["bddl_file_content"] = "(define (problem LIBERO_Floor_Manipulation))"
        data.attrs["env_args"] = json.dumps({"type": 1, "env_name": "Libero_Floor_Manipulation", "env_kwargs": {}})
        data.attrs["macros_image_convention"] = "opengl"
        data.attrs["num_demos"] = len(lengths)
        data.attrs["total"] = sum(lengths)
    return upright


@pytest.fixture
def official(tmp_path: Path) -> tuple[Path, list[np.ndarray]]:
    path = tmp_path / "pick_the_soup_demo.hdf5"
    return path, write_official_fixture(path)


def test_official_layout_reads_upright(official):
    path, upright = official
    with DemoFile(path) as f:
        assert len(f) == 2 and f.lengths == [5, 4]
        assert f.meta.language == "pick the soup"
        assert not f.meta.made_by_t2s and f.meta.render_profile == "upstream"
        assert f.image_size == (6, 8)
        demo = f.read(1)
    np.testing.assert_array_equal(demo.obs["agentview_rgb"], upright[1])
    np.testing.assert_array_equal(demo.obs["eye_in_hand_rgb"], upright[1])
    assert demo.num_samples == 4 and demo.dones.tolist() == [0, 0, 0, 1]
    np.testing.assert_array_equal(demo.init_state, demo.states[0])
    with DemoFile(path) as f, pickle.loads(pickle.dumps(f)) as copy:  # e.g. to DataLoader workers
        np.testing.assert_array_equal(copy.read(0).actions, f.read(0).actions)


def test_directory_made_with_other_settings_is_refused(tmp_path: Path):
    out = tmp_path / "demos"
    out.mkdir()
    (out / MANIFEST).write_text(json.dumps({"render_profile": "upstream", "image_size": SIZE, "seed": 0}))
    with pytest.raises(T2SError, match="render profile upstream.*never overwritten"):
        generate(_request(out, 1))


def _edit(path: Path, fn) -> None:
    with h5py.File(path, "r+") as f:
        fn(f)


def _replace(f: h5py.File, key: str, data: np.ndarray) -> None:
    del f[key]
    f[key] = data


def test_content_hash_ignores_provenance_and_paths_but_not_the_data(official, tmp_path: Path):
    from t2s.files import file_sha256

    path, _ = official
    again = tmp_path / "made_again" / path.name
    again.parent.mkdir()
    write_official_fixture(again)
    _edit(again, lambda f: f["data"].attrs.update({"t2s_git_commit": "another", "bddl_file_name": "/elsewhere.bddl"}))
    with DemoFile(path) as a, DemoFile(again) as b:
        assert a.content_sha256() == b.content_sha256()
    assert file_sha256(path) != file_sha256(again)

    def one_pixel(f: h5py.File) -> None:
        image = f["data/demo_1/obs/agentview_rgb"]
        image[0, 0, 0, 0] = (int(image[0, 0, 0, 0]) + 1) % 256

    for edit in (one_pixel,
                 lambda f: f["data"].attrs.__setitem__("bddl_file_content", "(define (problem other))")):
        write_official_fixture(again)
        _edit(again, edit)
        with DemoFile(path) as a, DemoFile(again) as b:
            assert a.content_sha256() != b.content_sha256()


@pytest.mark.parametrize(
    ("edit", "names"),
    [
        (lambda f: f["data/demo_1/obs"].__delitem__("ee_pos"), ["demo_1/obs/ee_pos", "missing"]),
        (lambda f: _replace(f, "data/demo_0/actions", np.zeros((5, 6))), ["demo_0/actions", "(5, 6)"]),
        (lambda f: _replace(f, "data/demo_0/obs/joint_states", np.zeros((3, 7))),
         ["demo_0/obs/joint_states", "num_samples = 5"]),
        (lambda f: _replace(f, "data/demo_1/states", np.zeros((4, 13))), ["demo_1/states", "other demos"]),
        (lambda f: f["data"].attrs.__delitem__("macros_image_convention"), ["macros_image_convention"]),
        (lambda f: f["data"].attrs.__setitem__("total", 3), ["total"]),
        (lambda f: _replace(f, "data/demo_0/dones", np.zeros(5, np.uint8)), ["demo_0/dones", "last step"]),
    ],
    ids=["missing-key", "wrong-shape", "inconsistent-length", "state-width", "missing-attr", "total", "dones"],
)
def test_bad_files_name_file_demo_and_key(official, edit, names):
    path, _ = official
    _edit(path, edit)
    with pytest.raises(T2SError) as err:
        DemoFile(path)
    for name in [str(path), *names, "t2s demos generate"]:
        assert name in str(err.value)


def test_truncated_file_is_a_clear_error_and_info_exits_nonzero(official):
    path, _ = official
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(T2SError, match="truncated or corrupted"):
        DemoFile(path)
    out = subprocess.run([sys.executable, "-m", "t2s.cli.main", "demos", "info", str(path)],
                         capture_output=True, text=True)
    assert out.returncode == 2
    assert "truncated" in out.stderr and "Traceback" not in out.stderr + out.stdout


def test_corrupted_image_chunk_found_by_deep_validation(official):
    path, _ = official
    with h5py.File(path, "r") as f:
        chunk = f["data/demo_0/obs/agentview_rgb"].id.get_chunk_info(2)
    with open(path, "r+b") as raw:
        raw.seek(chunk.byte_offset)
        raw.write(b"\xff" * chunk.size)
    DemoFile(path).close()  # the structure is intact: shallow validation passes
    with pytest.raises(T2SError, match=r"demo_0/obs/agentview_rgb: cannot be read"):
        DemoFile(path, deep=True)


def test_mixing_render_profiles_is_refused():
    check_same_render_profile("fast", "fast")
    with pytest.raises(T2SError, match="--render-profile fast"):
        check_same_render_profile("fast", "upstream")


# -- the real simulator -----------------------------------------------------------------
@pytest.mark.slow
def test_replaying_states_reproduces_rollout_proprioception():
    from t2s.envs.experts import rollout_expert
    from t2s.envs.libero_env import make_env

    with make_env(SUITE, TASK, cameras=False) as env:
        ep = rollout_expert(env, seed=7)
    assert ep.success
    with make_env(SUITE, TASK, cameras=False) as replay:
        replay.reset(seed=123)  # another placement: set_state alone must restore everything
        seen = {k: [] for k in ("joint_states", "gripper_states", "ee_pos")}
        for state in ep.states:
            obs = replay.set_state(state)
            for key, src in (("joint_states", "robot0_joint_pos"), ("gripper_states", "robot0_gripper_qpos"),
                             ("ee_pos", "robot0_eef_pos")):
                seen[key].append(obs[src])
    # Joint and gripper positions are read from the state itself: exact. robosuite's
    # step() returns the end-effector pose computed before the last physics substep
    # (no forward() after it), so the rollout's ee_pos lags its state by one 2 ms substep;
    # a replay computes it from the state, so allow that lag (< 1 mm) and nothing more.
    for key, values in seen.items():
        atol = 1e-3 if key == "ee_pos" else 1e-9
        np.testing.assert_allclose(np.array(values), ep.proprio[key], rtol=0, atol=atol, err_msg=key)


@pytest.mark.slow
def test_a_file_rebuilds_the_env_that_rendered_it_from_its_stored_env_args(small_demos: Path):
    """LIBERO's own scripts rebuild an env from a file as ``TASK_MAPPING[problem](**env_kwargs)``."""
    from libero.libero.envs import TASK_MAPPING

    from t2s.envs.libero_env import make_env

    (path,) = small_demos.glob("*_demo.hdf5")
    with DemoFile(path) as f:
        args, demo = f.meta.env_args, f.read(0)
    with make_env("libero_goal", 8, cameras=True, image_size=demo.obs["agentview_rgb"].shape[1]) as env:
        assert json.loads(json.dumps(env.serialize())) == args  # exactly what the env says it was built with
    kwargs = args["env_kwargs"]
    assert kwargs["initialization_noise"] == {"magnitude": 0.02, "type": "gaussian"}
    rebuilt = TASK_MAPPING[args["problem_name"]](**{**kwargs, "has_offscreen_renderer": False,
                                                    "use_camera_obs": False})
    try:
        rebuilt.reset()
        for t in (0, len(demo.states) // 2, len(demo.states) - 1):
            rebuilt.sim.set_state_from_flattened(demo.states[t])
            rebuilt.sim.forward()
            obs = rebuilt._get_observations(force_update=True)
            for key in ("joint_states", "gripper_states", "ee_pos"):
                np.testing.assert_allclose(obs[OBS_SOURCES[key]], demo.obs[key][t], rtol=0, atol=1e-9, err_msg=key)
    finally:
        rebuilt.close()


def _request(out: Path, n: int, **spec) -> GenerateRequest:
    return GenerateRequest(SUITE, [TASK], n, out, DatasetSpec(image_size=SIZE, **spec), workers=1)


def _generate_cli(out: Path, n: int) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "t2s.cli.main", "demos", "generate", "--suite", SUITE, "--tasks", str(TASK),
           "--demos-per-task", str(n), "--out", str(out), "--image-size", str(SIZE)]
    return subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def _wait_for(pattern: str, folder: Path, proc: subprocess.Popen, timeout: float = 600) -> None:
    deadline = time.monotonic() + timeout
    while not list(folder.glob(pattern)):
        assert proc.poll() is None, f"generation ended early: {proc.stderr.read()}"
        assert time.monotonic() < deadline, f"no {pattern} after {timeout} s"
        time.sleep(0.1)


@pytest.mark.slow
def test_generate_killed_resumes_then_extends_and_reads_back(tmp_path: Path):
    out = tmp_path / "demos"
    partial = out / PARTIAL_DIR / get_task(SUITE, TASK).name
    proc = _generate_cli(out, 2)
    _wait_for("demo_*.hdf5", partial, proc)  # stage 1 is done and the first demo is rendered
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    final = demo_file_path(out, get_task(SUITE, TASK))
    rendered_before = len(list(partial.glob("demo_*.hdf5")))
    assert not final.exists() and len(list(partial.glob("attempt_*.npz"))) >= 2

    report = generate(_request(out, 2))
    assert report.rollouts == 0, "stage 1 was redone"
    assert report.rendered == 2 - rendered_before, "a finished demo was rendered again"
    assert not (out / PARTIAL_DIR).exists()
    with DemoFile(final) as f:
        assert len(f) == 2 and f.meta.made_by_t2s and f.meta.render_profile == "fast"
        assert f.image_size == (SIZE, SIZE)
        assert f.meta.language == "pick the alphabet soup and place it in the basket"  # the BDDL's words
        assert f.meta.extras["t2s_action_noise"] == 0.0
        first = [f.read(i) for i in range(2)]
    for demo in first:
        assert demo.obs["agentview_rgb"].shape == (demo.num_samples, SIZE, SIZE, 3)
        np.testing.assert_array_equal(demo.init_state, demo.states[0])
        assert demo.dones[-1] == 1 and demo.dones.sum() == 1
    assert first[0].attrs["t2s_seed"] != first[1].attrs["t2s_seed"]

    _as_made_before_action_noise(out, final)  # such a directory extends as plain demos
    report = generate(_request(out, 3))  # asking for more keeps the first two as they are
    assert (report.rendered, report.rollouts - report.failed_rollouts) == (1, 1)
    with DemoFile(final) as f:
        assert len(f) == 3
        for i, old in enumerate(first):
            new = f.read(i)
            np.testing.assert_array_equal(new.states, old.states)
            np.testing.assert_array_equal(new.obs["agentview_rgb"], old.obs["agentview_rgb"])

    for spec in ({"render_profile": "upstream"}, {"seed": 1}, {"action_noise": 0.1}):
        with pytest.raises(T2SError, match="never overwritten"):
            generate(_request(out, 3, **spec))

    manifest = json.loads((out / MANIFEST).read_text())
    manifest["expert_revision"] = 2  # as the scripts of commit 9af1487 wrote it
    (out / MANIFEST).write_text(json.dumps(manifest))
    with pytest.raises(T2SError, match="expert revision 2 but you asked for .*expert revision 1"):
        generate(_request(out, 4))  # other scripts' demos are not extended with today's


def _as_made_before_action_noise(out: Path, final: Path) -> None:
    """Drop the action-noise entries, as t2s wrote the manifest and files before they existed."""
    manifest = json.loads((out / MANIFEST).read_text())
    del manifest["action_noise"]
    (out / MANIFEST).write_text(json.dumps(manifest))
    _edit(final, lambda f: f["data"].attrs.__delitem__("t2s_action_noise"))
