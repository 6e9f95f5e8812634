"""LIBERO's own demo files through the whole pipeline: features, train, eval, a lifelong run.

The fixture is a real t2s demo file rewritten as LIBERO's create_dataset.py writes one:
flipped (``opengl``) images, none of t2s's attributes, LIBERO's file name. What such a file
lacks (which task it holds, how it was rendered) is read from LIBERO's conventions — its
name, LIBERO's own visuals — or asked for with a clear error, never made up.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import h5py
import pytest

from conftest import SMALL_SUITE, SMALL_TASK, run_cli
from t2s.data import DemoFile
from t2s.envs.suites import get_task

SMOKE = ["--profile", "smoke", "--set", "train.epochs=1", "--set", "eval.episodes=1", "--set", "eval.max_steps=3",
         "--set", "eval.workers=1"]


def as_official(source: Path, target: Path) -> Path:
    """``source`` rewritten in LIBERO's own way: flipped images, no t2s_ attributes."""
    shutil.copy(source, target)
    with h5py.File(target, "r+") as f:
        data = f["data"]
        for name in [k for k in data.attrs if k.startswith("t2s_")]:
            del data.attrs[name]
        data.attrs["macros_image_convention"] = "opengl"
        for demo in data.values():
            for name in [k for k in demo.attrs if k.startswith("t2s_")]:
                del demo.attrs[name]
            for camera in ("agentview_rgb", "eye_in_hand_rgb"):
                demo["obs"][camera][...] = demo["obs"][camera][()][:, ::-1]  # h5py slices take no negative step
    return target


@pytest.fixture(scope="module")
def official(small_demos: Path, tmp_path_factory) -> Path:
    directory = tmp_path_factory.mktemp("official")
    (source,) = small_demos.glob("*_demo.hdf5")
    as_official(source, directory / f"{get_task(SMALL_SUITE, SMALL_TASK).name}_demo.hdf5")
    return directory


def test_an_official_file_reads_as_the_file_it_was_made_from(small_demos: Path, official: Path):
    (source,), (made,) = small_demos.glob("*_demo.hdf5"), official.glob("*_demo.hdf5")
    with DemoFile(source) as ours, DemoFile(made) as theirs:
        assert theirs.meta.extras == {} and theirs.meta.render_profile == "upstream"  # LIBERO's own visuals
        assert (theirs.read(0).obs["agentview_rgb"] == ours.read(0).obs["agentview_rgb"]).all()  # upright again


@pytest.mark.slow
def test_official_files_go_through_features_train_eval_and_a_lifelong_run(official: Path, tmp_path: Path):
    built = run_cli("features", "build", "--data", str(official))
    assert built.returncode == 0, built.stderr
    trained = run_cli("train", "--suite", SMALL_SUITE, "--task", str(SMALL_TASK), "--data", str(official),
                      "--out", str(tmp_path / "single"), *SMOKE)
    assert trained.returncode == 0, trained.stderr
    evaluated = run_cli("eval", str(tmp_path / "single"), "--episodes", "1", "--workers", "1")
    assert evaluated.returncode == 0, evaluated.stderr
    report = json.loads((tmp_path / "single" / "eval.json").read_text())
    assert report["render_profile"] == "upstream" and len(report["results"]) == 1
    run = run_cli("run", "--suite", SMALL_SUITE, "--tasks", f"{SMALL_TASK},{SMALL_TASK}", "--algo", "sequential",
                  "--data", str(official), "--out", str(tmp_path / "run"), *SMOKE)
    assert run.returncode == 0, run.stderr
    results = json.loads((tmp_path / "run" / "results.json").read_text())
    assert results["finished_tasks"] == 2


def test_an_official_file_whose_task_cannot_be_told_is_a_clear_error(official: Path, tmp_path: Path):
    (made,) = official.glob("*_demo.hdf5")
    shutil.copy(made, tmp_path / "my_demos.hdf5")
    (tmp_path / "my_demos.hdf5").rename(tmp_path / "my_own_task_demo.hdf5")
    refused = run_cli("features", "build", "--data", str(tmp_path))
    assert refused.returncode == 2 and "cannot tell which LIBERO task" in refused.stderr
    assert "<task name>_demo.hdf5" in refused.stderr and "Traceback" not in refused.stderr
