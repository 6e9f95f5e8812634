"""The feature cache: what it stores, that it is keyed by content, resumable and never stale."""

from __future__ import annotations

import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

from conftest import SMALL_DEMOS, SMALL_SIZE, SMALL_SUITE, SMALL_TASK
from t2s import T2SError
from t2s.data import DemoFile
from t2s.data.augment import ViewAugmentation
from t2s.data.dataset import WindowDataset
from t2s.data.features import PARTIAL_SUFFIX, Encoders, build_features, load_features, open_features
from t2s.envs.suites import get_task
from t2s.models.encoders import LanguageEncoder, VisionEncoder


@pytest.fixture(scope="module")
def built(small_demos: Path, tmp_path_factory) -> tuple[Path, Path]:
    cache = tmp_path_factory.mktemp("cache")
    [(path, now)] = build_features(small_demos, cache)
    assert now
    return small_demos, cache


def test_cache_holds_every_frame_encoded_and_the_benchmark_instruction(built):
    data, cache = built
    [features] = load_features(data, cache)
    [file] = data.glob("*_demo.hdf5")
    with DemoFile(file) as f:
        demos = list(f)
    vision = VisionEncoder(form="pooled", image_size=SMALL_SIZE)
    steps = sum(d.num_samples for d in demos)
    assert features.lengths == [d.num_samples for d in demos] and len(features.lengths) == SMALL_DEMOS
    assert features.agentview.shape == (steps, 1280) and features.agentview.dtype == np.float16
    for cam, key in (("agentview", "agentview_rgb"), ("eye_in_hand", "eye_in_hand_rgb")):
        expected = np.concatenate([vision.encode(d.obs[key]) for d in demos])
        np.testing.assert_allclose(getattr(features, cam), expected, rtol=2e-3, atol=2e-3)
    proprio = np.concatenate([np.concatenate([d.obs["joint_states"], d.obs["gripper_states"]], 1) for d in demos])
    np.testing.assert_allclose(features.proprio, proprio, rtol=1e-6)
    ee_pos = np.concatenate([d.obs["ee_pos"] for d in demos])
    np.testing.assert_allclose(features.ee_pos, ee_pos, rtol=1e-6)
    assert features.with_proprio("joints") is features
    np.testing.assert_allclose(features.with_proprio("joints+ee_pos").proprio, np.concatenate([proprio, ee_pos], 1),
                               rtol=1e-6)
    np.testing.assert_allclose(features.actions, np.concatenate([d.actions for d in demos]), rtol=1e-6)
    task = get_task(SMALL_SUITE, SMALL_TASK)
    assert features.instruction == task.language  # the benchmark's wording (LIBERO conditions on it)
    np.testing.assert_allclose(features.language, LanguageEncoder().encode([task.language])[0], atol=1e-6)
    assert (features.suite, features.task_id, features.render_profile) == (SMALL_SUITE, SMALL_TASK, "fast")


def test_libero_augmentation_shifts_by_at_most_two_pixels_and_is_fixed_by_its_generator():
    images = np.random.default_rng(0).integers(0, 256, (4, 32, 32, 3), dtype=np.uint8)
    shift_only = ViewAugmentation(brightness=0, contrast=0, saturation=0, hue=0)
    shifted = shift_only(images, np.random.default_rng(1))
    for image, out in zip(images, shifted):  # LIBERO's TranslationAug: replicate-pad 2 px, crop back
        padded = np.pad(image, ((2, 2), (2, 2), (0, 0)), mode="edge")
        assert any(np.array_equal(out, padded[t : t + 32, x : x + 32]) for t in range(5) for x in range(5))
    assert not np.array_equal(shifted, images)
    nothing = ViewAugmentation(translation=0, brightness=0, contrast=0, saturation=0, hue=0)
    np.testing.assert_array_equal(nothing(images, np.random.default_rng(1)), images)
    full = ViewAugmentation()
    first = full(images, np.random.default_rng(1))
    assert first.dtype == np.uint8 and first.shape == images.shape
    np.testing.assert_array_equal(first, full(images, np.random.default_rng(1)))
    assert not np.array_equal(first, full(images, np.random.default_rng(2)))
    assert np.abs(first.astype(int) - shifted).mean() > 5  # the colours moved, not only the pixels


@pytest.fixture(scope="module")
def built_views(small_demos: Path, tmp_path_factory) -> tuple[Path, Path]:
    cache = tmp_path_factory.mktemp("cache_views")
    build_features(small_demos, cache, Encoders(views=2))
    return small_demos, cache


def test_augmented_views_are_cached_beside_the_clean_frames_under_their_own_key(built, built_views):
    data, cache = built_views
    [clean] = load_features(*built)
    [features] = load_features(data, cache, views=2)
    assert features.path.name != clean.path.name and features.num_views == 2 and clean.num_views == 0
    np.testing.assert_array_equal(features.agentview, clean.agentview)
    [file] = data.glob("*_demo.hdf5")
    with DemoFile(file) as f:
        first = f.read(0)
    vision, n = VisionEncoder(form="pooled", image_size=SMALL_SIZE), first.num_samples
    for c, (cam, key) in enumerate((("agentview", "agentview_rgb"), ("eye_in_hand", "eye_in_hand_rgb"))):
        views = features.views[cam]
        assert views.shape == (2, len(clean.agentview), 1280) and views.dtype == np.float16
        for v in range(2):  # view v of demo i is the encoding of augmentation rng([i, camera, v])
            augmented = ViewAugmentation()(first.obs[key], np.random.default_rng([0, c, v]))
            np.testing.assert_allclose(views[v, :n], vision.encode(augmented), rtol=2e-3, atol=2e-3)
        assert np.abs(views[0] - getattr(clean, cam)).mean() > 0.01
        assert np.abs(views[0] - views[1]).mean() > 0.01
    with pytest.raises(T2SError, match="2 augmented views.*t2s features build --data .* --views 2"):
        load_features(data, built[1], views=2)


def test_training_windows_draw_each_sample_from_one_view_or_the_clean_frames(built, built_views):
    [features] = load_features(built_views[0], built_views[1], views=2)
    data = WindowDataset({0: features}, 2, 1, views=2)
    rows = np.arange(3)
    batch = data.gather(rows, views=np.array([0, 1, 2]))
    steps = data.index[rows, 1]
    np.testing.assert_array_equal(batch["agentview"][0, 0].numpy(), features.agentview[steps[0]].astype(np.float32))
    for i, v in ((1, 0), (2, 1)):
        np.testing.assert_array_equal(batch["eye_in_hand"][i, 1].numpy(),
                                      features.views["eye_in_hand"][v, steps[i] + 1].astype(np.float32))
    drawn = [b["agentview"][:, 0] for b in data.batches(8, np.random.default_rng(0))]
    clean_rows = {tuple(r) for r in np.asarray(features.agentview, np.float32)[:, :4]}
    picked = [tuple(r) in clean_rows for r in torch.cat(drawn)[:, :4].numpy()]
    assert 0 < sum(picked) < len(picked), "views were never drawn, or always"
    # without views no draw is made, so the batch order is what it was before views existed
    [plain] = load_features(*built)
    order = np.random.default_rng(0).permutation(len(data))[:8]
    first = next(WindowDataset({0: plain}, 2, 1).batches(8, np.random.default_rng(0)))
    np.testing.assert_array_equal(first["step"].numpy(), data.index[order, 1])
    with pytest.raises(T2SError, match="3 augmented views.*has 2.*--views 3"):
        WindowDataset({0: features}, 2, 1, views=3)


def test_complete_cache_is_kept_and_a_changed_file_is_never_read_stale(built, tmp_path: Path):
    data, cache = built
    [(_, now)] = build_features(data, cache)
    assert not now, "a complete cache was rebuilt"
    changed = tmp_path / "demos"
    shutil.copytree(data, changed, ignore=shutil.ignore_patterns("features"))
    [file] = changed.glob("*_demo.hdf5")
    with h5py.File(file, "r+") as f:
        f["data/demo_0/actions"][0] += 0.5  # the same name and size, other contents
    with pytest.raises(T2SError, match="t2s features build --data"):
        load_features(changed, cache)


def test_a_task_worded_anew_is_never_read_with_its_old_embedding(built, monkeypatch):
    """The instruction embedded comes from t2s's task table, not the file: a new wording of
    the task is another key, so its cache must be built again."""
    from dataclasses import replace

    import t2s.envs.suites as suites

    data, cache = built
    task = get_task(SMALL_SUITE, SMALL_TASK)
    monkeypatch.setattr(suites, "get_task", lambda suite, task_id: replace(task, language=task.language + " now"))
    with pytest.raises(T2SError, match="task's wording.*t2s features build --data"):
        load_features(data, cache)


def test_interrupted_build_resumes_at_the_first_unfinished_demo(small_demos: Path, tmp_path: Path):
    cache = tmp_path / "cache"

    def stop_after_first(name: str, demos: int):
        def tick(n: int = 1) -> None:
            raise KeyboardInterrupt  # as a Ctrl-C right after demo 0 was flushed
        return tick

    with pytest.raises(KeyboardInterrupt):
        build_features(small_demos, cache, progress=stop_after_first)
    [partial] = cache.glob(f"*{PARTIAL_SUFFIX}")
    with pytest.raises(T2SError, match="no feature cache"):
        load_features(small_demos, cache)  # a partial cache is never read
    marked = np.lib.format.open_memmap(partial / "agentview.npy", mode="r+")
    marked[0] = 7.0  # a value the encoder never gives: survives only if demo 0 is not redone
    marked.flush()
    del marked
    [(path, now)] = build_features(small_demos, cache)
    features = open_features(path)
    assert now and not partial.exists()
    assert np.all(features.agentview[0] == 7.0), "demo 0 was encoded again"
    second = features.episode_starts[1]
    assert (np.all(np.isfinite(features.agentview[second:]))
            and np.abs(features.agentview[second:].astype(np.float32)).sum() > 0)


def test_a_cache_from_before_the_end_effector_was_cached_asks_for_a_rebuild_only_when_it_is_wanted(built, tmp_path):
    data, cache = built
    [features] = load_features(data, cache)
    old = tmp_path / features.path.name
    shutil.copytree(features.path, old)
    (old / "ee_pos.npy").unlink()
    older = open_features(old)
    assert older.ee_pos is None and older.with_proprio("joints") is older  # LIBERO's inputs: still read
    with pytest.raises(T2SError, match="end effector.*t2s features build"):
        older.with_proprio("joints+ee_pos")


def test_damaged_cache_is_a_clear_error(built, tmp_path: Path):
    _, cache = built
    [path] = [p for p in cache.iterdir() if p.is_dir()]
    copy = tmp_path / path.name
    shutil.copytree(path, copy)
    with open(copy / "eye_in_hand.npy", "r+b") as f:
        f.truncate(1000)
    with pytest.raises(T2SError, match="damaged.*t2s features build"):
        open_features(copy)


def test_cli_build_prints_sizes_and_info_names_missing_files(cli, small_demos: Path, tmp_path: Path):
    demos = tmp_path / "demos"  # a dataset of its own: the cache goes beside it, where training reads it
    shutil.copytree(small_demos, demos, ignore=shutil.ignore_patterns("features"))
    missing = cli("features", "info", "--data", str(demos))
    assert missing.returncode == 2 and "t2s features build" in missing.stderr and "Traceback" not in missing.stderr
    done = cli("features", "build", "--data", str(demos))
    assert done.returncode == 0, done.stderr
    assert "put_the_bowl_on_the_plate" in done.stdout and "1 built" in done.stdout
    assert (demos / "features").is_dir()
    again = cli("features", "info", "--data", str(demos))
    assert again.returncode == 0 and "1280" in again.stdout
