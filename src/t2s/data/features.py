"""The feature cache: frozen-encoder features of every frame of every demo, computed once.

Training never decodes an image: it reads what ``t2s features build`` wrote here. One
directory per demo file and encoder, named by a key that hashes the file's bytes, the
encoders' identities and the instruction embedded, so a regenerated dataset, a changed
encoder or a task's new wording can never be read stale (it simply has another key)::

    <cache>/<task name>-<key>/
        meta.json           format, key, source file + sha256 (of the file, and of its content
                            without provenance: ``DemoFile.content_sha256``), encoder identities, instruction,
                            suite/task id, render profile, demo lengths
        agentview.npy       (steps, *feature shape) float16, memory-mapped
        eye_in_hand.npy     same, the wrist camera
        proprio.npy         (steps, 9) float32: joint_states 7 + gripper_states 2
        ee_pos.npy          (steps, 3) float32: the end effector's position (caches from before
                            it lack it: ``policy.proprio=joints+ee_pos`` asks for a rebuild)
        actions.npy         (steps, 7) float32
        language.npy        (384,) float32: the instruction's embedding
        agentview_views.npy   (views, steps, *feature shape) float16: augmented views of each
        eye_in_hand_views.npy frame (``--views N``; absent when N is 0), see ``t2s.data.augment``

All demos of a file are concatenated; ``meta["lengths"]`` splits them. The cache of one
file is built under ``<name>.partial`` and renamed into place when complete, so a
directory without that suffix is always whole; a killed build resumes at the first demo
whose features were not yet flushed (``progress.json``).

The instruction that is embedded is the benchmark's wording of the task (``TaskSpec``), as
LIBERO's lifelong code conditions its policies, not the BDDL file's shorter phrasing that
demo files store; files of unknown tasks fall back to the file's own instruction.
"""

from __future__ import annotations

import functools
import json
import shutil
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from hashlib import sha256
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

import t2s
from t2s import T2SError
from t2s.data.augment import ViewAugmentation
from t2s.data.hdf5 import STEP_SHAPES, DemoFile, FileMeta, find_demo_files
from t2s.files import atomic_path, directory_lock, file_sha256, write_text

if TYPE_CHECKING:
    from t2s.models.encoders import LanguageEncoder, VisionEncoder

CACHE_FORMAT = "t2s-features/1"
#: What a frame's features are: the pooled 1280-d vector, or the 4×4 map of them (16×1280).
VisualForm = Literal["pooled", "map"]
CAMERAS = {"agentview": "agentview_rgb", "eye_in_hand": "eye_in_hand_rgb"}
PROPRIO_KEYS = ("joint_states", "gripper_states")
#: What each ``PolicyConfig.proprio`` feeds the policy, in order (demo file obs keys): LIBERO's
#: joints and gripper, or those and the end effector's position.
PROPRIO_SOURCES: dict[str, tuple[str, ...]] = {"joints": PROPRIO_KEYS, "joints+ee_pos": (*PROPRIO_KEYS, "ee_pos")}
ProprioKind = Literal["joints", "joints+ee_pos"]


def proprio_width(kind: ProprioKind) -> int:
    """Values per step of ``kind``'s proprioception (its sources' widths in a demo file)."""
    return sum(STEP_SHAPES[f"obs/{key}"][0] or 0 for key in PROPRIO_SOURCES[kind])

CACHE_DIR_NAME = "features"
PARTIAL_SUFFIX = ".partial"


@dataclass(frozen=True)
class TaskFeatures:
    """One demo file's cached features; the camera arrays are memory-mapped float16."""

    path: Path
    meta: dict[str, Any]
    agentview: np.ndarray
    eye_in_hand: np.ndarray
    proprio: np.ndarray
    actions: np.ndarray
    language: np.ndarray
    views: dict[str, np.ndarray] = field(default_factory=dict)  # camera -> (views, steps, ...)
    ee_pos: np.ndarray | None = None  # None in caches built before it was cached

    def with_proprio(self, kind: ProprioKind) -> TaskFeatures:
        """These features with ``proprio`` as the policy of ``PolicyConfig.proprio`` = ``kind``
        takes it (``PROPRIO_SOURCES``), so training and its statistics read one array."""
        if kind == "joints":
            return self
        if self.ee_pos is None:
            raise T2SError(f"{self.path}: this feature cache was built before it held the end effector's position "
                           f"(policy.proprio={kind}); delete the directory and run `t2s features build` again")
        return replace(self, proprio=np.concatenate([self.proprio, self.ee_pos], axis=1))

    @property
    def num_views(self) -> int:
        """Augmented views per frame (0: the clean frame only)."""
        return self.meta.get("views", 0)

    @property
    def instruction(self) -> str:
        return self.meta["instruction"]

    @property
    def lengths(self) -> list[int]:
        return self.meta["lengths"]

    @property
    def episode_starts(self) -> np.ndarray:
        return np.concatenate([[0], np.cumsum(self.lengths)[:-1]]).astype(np.int64)

    @property
    def render_profile(self) -> str:
        return self.meta["render_profile"]

    @property
    def suite(self) -> str | None:
        return self.meta["suite"]

    @property
    def task_id(self) -> int | None:
        return self.meta["task_id"]

    @property
    def disk_bytes(self) -> int:
        return sum(p.stat().st_size for p in self.path.iterdir())


@dataclass(frozen=True)
class Encoders:
    """The frozen encoders a cache is built with (built lazily: loading them takes seconds)."""

    vision_form: VisualForm = "pooled"
    batch_size: int = 64
    views: int = 0  # augmented views of every frame, besides the clean one (``ViewAugmentation``)

    def vision(self, image_size: int):
        from t2s.models.encoders import VisionEncoder

        return VisionEncoder(form=self.vision_form, image_size=image_size)

    @staticmethod
    def language():
        from t2s.models.encoders import LanguageEncoder

        return LanguageEncoder()


def default_cache_dir(data: Path) -> Path:
    """``<data dir>/features``: the cache sits next to the demos it was computed from."""
    data = Path(data)
    return (data if data.is_dir() else data.parent) / CACHE_DIR_NAME


def cache_key(file_hash: str, vision_identity: str, language_identity: str, instruction: str,
              views_identity: str = "") -> str:
    parts = [CACHE_FORMAT, file_hash, vision_identity, language_identity, instruction]
    text = "\n".join(parts + ([views_identity] if views_identity else []))  # caches without views keep their key
    return sha256(text.encode()).hexdigest()[:16]


def views_identity(views: int) -> str:
    """The augmented views' part of a cache key ('' for none)."""
    if views < 0:
        raise T2SError(f"the number of augmented views must be 0 or more (got {views})")
    return f"{views}views|{ViewAugmentation().identity}" if views else ""


def task_instruction(meta: FileMeta, path: Path) -> tuple[str, str, int]:
    """(instruction to embed, suite, task id) for a demo file: the benchmark's wording if known."""
    from t2s.envs.suites import PAPER_SUITES, get_task, list_tasks

    suite, task_id = meta.extras.get("t2s_suite"), meta.extras.get("t2s_task_id")
    if suite is not None and task_id is not None:
        return get_task(suite, int(task_id)).language, str(suite), int(task_id)
    name = path.name.removesuffix("_demo.hdf5")
    for candidate in PAPER_SUITES:  # official files: find the task by its file name
        for task in list_tasks(candidate):
            if task.name == name:
                return task.language, candidate, task.task_id
    raise T2SError(f"{path}: cannot tell which LIBERO task this file holds: it has no t2s_suite/t2s_task_id "
                   f"attributes and its name matches no task of {', '.join(PAPER_SUITES)}; give it LIBERO's "
                   "file name, <task name>_demo.hdf5 (`t2s tasks` lists the names)")


# -- building ---------------------------------------------------------------------------
def build_features(
    data: Path,
    cache_dir: Path | None = None,
    encoders: Encoders = Encoders(),
    progress: Callable[[str, int], Any] | None = None,
) -> list[tuple[Path, bool]]:
    """Build (or finish) the cache of every demo file under ``data``.

    Returns ``(cache path, built now)`` per file; already complete caches are kept as they
    are. ``progress(file name, demos)`` is called with each file's demo count before it
    starts and returns a callable advanced by one per demo (e.g. a tqdm bar's update).
    """
    cache_dir = Path(cache_dir) if cache_dir else default_cache_dir(data)
    files = find_demo_files(data)
    vision: VisionEncoder | None = None
    language: LanguageEncoder | None = None
    done = []
    with directory_lock(cache_dir, "t2s features build", wait=True):
        for file in files:
            with DemoFile(file) as demos:
                if vision is None or vision.image_size != demos.image_size[0]:
                    vision, language = encoders.vision(demos.image_size[0]), language or encoders.language()
                assert language is not None  # set with the first vision encoder
                target = cache_path(cache_dir, demos, vision.identity, language.identity, encoders.views)
                if target.is_dir():
                    done.append((target, False))
                    continue
                tick = progress(file.name, len(demos)) if progress else (lambda n=1: None)
                _build_one(demos, target, vision, language, encoders, tick)
                done.append((target, True))
    return done


def cache_path(cache_dir: Path, demos: DemoFile, vision_identity: str, language_identity: str,
               views: int = 0) -> Path:
    """Where the cache of the demo file's current bytes, its task's instruction, these
    encoders and this many augmented views lives (built or not)."""
    instruction = task_instruction(demos.meta, demos.path)[0]
    key = cache_key(file_sha256(demos.path), vision_identity, language_identity, instruction, views_identity(views))
    return cache_dir / f"{demos.path.stem.removesuffix('_demo')}-{key}"


def _build_one(demos: DemoFile, target: Path, vision, language, encoders: Encoders, tick: Callable) -> None:
    partial = target.with_name(target.name + PARTIAL_SUFFIX)
    meta = _meta(demos, target, vision, language, encoders.views)
    start = _resume_point(partial, meta)
    total = sum(meta["lengths"])
    mode = "r+" if start else "w+"

    def open_array(name: str, *lead: int) -> np.memmap:
        shape = (*lead, total, *vision.output_shape)
        return np.lib.format.open_memmap(partial / f"{name}.npy", mode=mode, dtype=np.float16, shape=shape)

    arrays = {cam: open_array(cam) for cam in CAMERAS}
    views = {cam: open_array(f"{cam}_views", encoders.views) for cam in CAMERAS} if encoders.views else {}
    offsets = np.concatenate([[0], np.cumsum(meta["lengths"])])
    augment = ViewAugmentation()
    for _ in range(start):
        tick(1)
    for i in range(start, len(demos)):
        demo = demos.read(i, keys=list(CAMERAS.values()))
        steps = slice(offsets[i], offsets[i + 1])
        for c, (cam, key) in enumerate(CAMERAS.items()):
            arrays[cam][steps] = vision.encode(demo.obs[key], batch_size=encoders.batch_size)
            arrays[cam].flush()
            for v in range(encoders.views):  # a view is a fixed function of (demo, camera, view): resumable
                augmented = augment(demo.obs[key], np.random.default_rng([i, c, v]))
                views[cam][v, steps] = vision.encode(augmented, batch_size=encoders.batch_size)
            if cam in views:
                views[cam].flush()
        write_text(partial / "progress.json", json.dumps({"key": meta["key"], "done": i + 1}))
        tick(1)
    del arrays, views
    _write_small_arrays(demos, partial, language.encode([meta["instruction"]])[0])
    write_text(partial / "meta.json", json.dumps(meta, indent=2) + "\n")
    (partial / "progress.json").unlink()
    partial.rename(target)


def _meta(demos: DemoFile, target: Path, vision, language, views: int) -> dict[str, Any]:
    instruction, suite, task_id = task_instruction(demos.meta, demos.path)
    return {
        "format": CACHE_FORMAT,
        "key": target.name.rsplit("-", 1)[1],
        "source": str(demos.path.resolve()),
        "source_sha256": file_sha256(demos.path),
        "source_content_sha256": demos.content_sha256(),
        "vision": vision.identity,
        "language": language.identity,
        "vision_form": vision.form,
        "views": views,
        "augmentation": views_identity(views) or None,
        "instruction": instruction,
        "file_instruction": demos.meta.language,
        "suite": suite,
        "task_id": task_id,
        "render_profile": demos.meta.render_profile,
        "image_size": list(demos.image_size),
        "lengths": list(map(int, demos.lengths)),
        "t2s_version": t2s.__version__,
    }


def _resume_point(partial: Path, meta: dict[str, Any]) -> int:
    """Demos already flushed into ``partial`` for this very key (else start over)."""
    progress = partial / "progress.json"
    if progress.is_file():
        state = json.loads(progress.read_text())
        if state.get("key") == meta["key"] and all((partial / f"{c}.npy").is_file() for c in CAMERAS):
            return int(state["done"])
    shutil.rmtree(partial, ignore_errors=True)
    partial.mkdir(parents=True)
    return 0


def _write_small_arrays(demos: DemoFile, partial: Path, embedding: np.ndarray) -> None:
    read = [demos.read(i, keys=[*PROPRIO_KEYS, "ee_pos"]) for i in range(len(demos))]
    arrays = {
        "proprio": np.concatenate([np.concatenate([d.obs[k] for k in PROPRIO_KEYS], axis=1) for d in read]),
        "ee_pos": np.concatenate([d.obs["ee_pos"] for d in read]),
        "actions": np.concatenate([d.actions for d in read]),
        "language": embedding,
    }
    for name, value in arrays.items():
        with atomic_path(partial / f"{name}.npy") as tmp, open(tmp, "wb") as f:
            np.save(f, np.asarray(value, dtype=np.float32))


# -- reading ----------------------------------------------------------------------------
def load_features(data: Path, cache_dir: Path | None = None, vision_form: VisualForm = "pooled",
                  views: int = 0) -> list[TaskFeatures]:
    """The cached features of every demo file under ``data``, checked against the files.

    A file without a complete cache for its current bytes, these encoders and ``views``
    augmented views is an error that says which command builds it.
    """
    cache_dir = Path(cache_dir) if cache_dir else default_cache_dir(data)
    out = []
    for file in find_demo_files(data):
        with DemoFile(file) as demos:
            target = cache_path(cache_dir, demos, *_identities(vision_form, demos.image_size[0]), views)
        if not (target / "meta.json").is_file():
            options = (f" --vision {vision_form}" if vision_form != "pooled" else "")
            options += f" --views {views}" if views else ""
            raise T2SError(
                f"{file}: no feature cache for this file's current contents, its task's wording, the "
                f"{vision_form} encoder and {views} augmented views in {cache_dir}; build it with "
                f"`t2s features build --data {data}{options}`"
            )
        out.append(open_features(target))
    return out


def open_features(path: Path) -> TaskFeatures:
    """One complete cache directory, validated (shapes agree with the recorded lengths)."""
    path = Path(path)
    try:
        meta = json.loads((path / "meta.json").read_text())
        arrays = {name: np.load(path / f"{name}.npy", mmap_mode="r" if name in CAMERAS else None)
                  for name in (*CAMERAS, "proprio", "actions", "language")}
        views = {cam: np.load(path / f"{cam}_views.npy", mmap_mode="r") for cam in CAMERAS} if meta.get("views") else {}
        if (path / "ee_pos.npy").is_file():
            arrays["ee_pos"] = np.load(path / "ee_pos.npy")
    except (OSError, ValueError) as err:
        raise T2SError(f"{path}: the feature cache is damaged ({err}); delete this directory and "
                       "run `t2s features build` again") from None
    if meta.get("format") != CACHE_FORMAT:
        raise T2SError(f"{path}: not a {CACHE_FORMAT} feature cache; rebuild it with `t2s features build`")
    total = sum(meta["lengths"])
    bad = [f"{k} has {len(v)} rows" for k, v in arrays.items() if k != "language" and len(v) != total]
    bad += [f"{cam}_views has shape {v.shape[:2]}" for cam, v in views.items() if v.shape[:2] != (meta["views"], total)]
    if bad:
        raise T2SError(f"{path}: the demos have {total} steps but {', '.join(bad)}; delete it and rebuild")
    return TaskFeatures(path=path, meta=meta, **arrays, views=views)


@functools.lru_cache(maxsize=8)
def _identities(vision_form: VisualForm, image_size: int) -> tuple[str, str]:
    """The encoders' identities (building them loads weights: once per process)."""
    encoders = Encoders(vision_form=vision_form)
    return encoders.vision(image_size).identity, encoders.language().identity


def describe(features: Sequence[TaskFeatures]) -> list[dict[str, Any]]:
    """One summary row per cached task (for ``t2s features info``)."""
    return [
        {"task": f.path.name.rsplit("-", 1)[0], "demos": len(f.lengths), "steps": sum(f.lengths),
         "feature": "x".join(map(str, f.agentview.shape[1:])), "views": f.num_views, "MB": f.disk_bytes / 1e6,
         "path": str(f.path)}
        for f in features
    ]
