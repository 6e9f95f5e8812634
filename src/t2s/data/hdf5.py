"""LIBERO's demonstration layout: one HDF5 file per task, written and read by t2s.

Names and meanings follow LIBERO's ``scripts/create_dataset.py`` (the script that made
the official datasets), so code written for official LIBERO data reads ours and this
loader reads theirs::

    data                        attrs: env_name, problem_info (JSON: language_instruction,
                                problem_name, domain_name), bddl_file_name,
                                bddl_file_content, env_args (JSON), macros_image_convention,
                                num_demos, total
    data/demo_<i>               attrs: num_samples, init_state (= states[0])
        actions (T,7)  states (T,S)  robot_states (T,9: gripper qpos, eef pos, eef quat)
        rewards (T,) dones (T,)  uint8, 1 only at the last step
        obs/agentview_rgb, obs/eye_in_hand_rgb (T,H,W,3) uint8
        obs/joint_states (T,7)  obs/gripper_states (T,2)  obs/ee_pos (T,3)
        obs/ee_ori (T,3: axis-angle)  obs/ee_states (T,6: ee_pos then ee_ori)

t2s adds attributes prefixed ``t2s_`` (render profile, image size, versions, seeds) and
renames nothing. Official images are stored flipped (``macros_image_convention`` =
"opengl"), t2s's upright ("opencv"); :class:`DemoFile` always returns them upright.
One deliberate difference from the official files: there ``obs[t]`` was observed *after*
``actions[t]``; in t2s files ``obs[t]`` is rendered from ``states[t]``, the state in which
``actions[t]`` was chosen (what a policy sees).
"""

from __future__ import annotations

import hashlib
import json
import re
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from t2s import T2SError

FILE_SUFFIX = "_demo.hdf5"
IMAGE_KEYS = ("agentview_rgb", "eye_in_hand_rgb")
#: Per-step shape of every dataset of a demo; None = any size, the same in all demos.
STEP_SHAPES: dict[str, tuple[int | None, ...]] = {
    "actions": (7,),
    "states": (None,),
    "robot_states": (9,),
    "rewards": (),
    "dones": (),
    "obs/joint_states": (7,),
    "obs/gripper_states": (2,),
    "obs/ee_pos": (3,),
    "obs/ee_ori": (3,),
    "obs/ee_states": (6,),
    "obs/agentview_rgb": (None, None, 3),
    "obs/eye_in_hand_rgb": (None, None, 3),
}
DEMO_KEYS = tuple(k for k in STEP_SHAPES if not k.startswith("obs/"))
OBS_KEYS = tuple(k.removeprefix("obs/") for k in STEP_SHAPES if k.startswith("obs/"))
DATA_ATTRS = (
    "env_name", "problem_info", "bddl_file_name", "bddl_file_content", "env_args",
    "macros_image_convention", "num_demos", "total",
)
#: The data attributes that describe the task (``content_sha256``); the others are paths or counts.
CONTENT_ATTRS = ("env_name", "problem_info", "bddl_file_content", "macros_image_convention")
#: robosuite's names: "opengl" images are upside down, "opencv" ones upright.
IMAGE_CONVENTIONS = ("opencv", "opengl")
T2S_PREFIX = "t2s_"
_DEMO_NAME = re.compile(r"demo_(\d+)$")
_FIX = (
    "the file is damaged or not in LIBERO's layout; if t2s made it, delete it and run "
    "`t2s demos generate` again (demos of other tasks are kept)"
)


@dataclass
class Demo:
    """One demonstration, arrays as in the file (images upright after loading)."""

    actions: np.ndarray
    states: np.ndarray
    robot_states: np.ndarray
    rewards: np.ndarray
    dones: np.ndarray
    init_state: np.ndarray
    obs: dict[str, np.ndarray]
    attrs: dict[str, Any] = field(default_factory=dict)  # t2s_* extras (seed, attempt)

    @property
    def num_samples(self) -> int:
        return int(self.actions.shape[0])


@dataclass
class FileMeta:
    """The ``data`` group's attributes: what task the demos are of and how they were made."""

    env_name: str
    problem_info: dict[str, Any]
    bddl_file_name: str
    bddl_file_content: str
    env_args: dict[str, Any]
    image_convention: str
    extras: dict[str, Any] = field(default_factory=dict)  # t2s_* attributes

    @property
    def language(self) -> str:
        return str(self.problem_info.get("language_instruction", ""))

    @property
    def made_by_t2s(self) -> bool:
        return "t2s_version" in self.extras

    @property
    def render_profile(self) -> str:
        """Official LIBERO data were rendered with LIBERO's shipped visuals: "upstream"."""
        return str(self.extras.get("t2s_render_profile", "upstream"))


# -- writing ----------------------------------------------------------------------------
def write_demo_file(path: Path, meta: FileMeta, demos: Sequence[Demo]) -> None:
    """Write a complete file (callers make it atomic, see ``t2s.files``)."""
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        for i, demo in enumerate(demos):
            _write_demo(data.create_group(f"demo_{i}"), demo)
        _write_data_attrs(data, meta, [d.num_samples for d in demos])


def merge_demo_files(path: Path, meta: FileMeta, sources: Sequence[tuple[Path, str]]) -> None:
    """Write ``path`` with the demos ``(file, demo name)`` in order, renumbered from 0.

    Groups are copied as stored (compressed chunks are not decoded), so merging is cheap.
    """
    lengths = []
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        for i, (src_path, name) in enumerate(sources):
            with h5py.File(src_path, "r") as src:
                src.copy(src[f"data/{name}"], data, name=f"demo_{i}")
                lengths.append(int(src[f"data/{name}"].attrs["num_samples"]))
        _write_data_attrs(data, meta, lengths)


def _write_data_attrs(data: h5py.Group, meta: FileMeta, lengths: list[int]) -> None:
    data.attrs["env_name"] = meta.env_name
    data.attrs["problem_info"] = json.dumps(meta.problem_info)
    data.attrs["bddl_file_name"] = meta.bddl_file_name
    data.attrs["bddl_file_content"] = meta.bddl_file_content
    data.attrs["env_args"] = json.dumps(meta.env_args)
    data.attrs["macros_image_convention"] = meta.image_convention
    data.attrs["num_demos"] = len(lengths)
    data.attrs["total"] = int(sum(lengths))
    for key, value in meta.extras.items():
        data.attrs[key] = value


def _write_demo(group: h5py.Group, demo: Demo) -> None:
    for key in DEMO_KEYS:
        group.create_dataset(key, data=getattr(demo, key))
    obs = group.create_group("obs")
    for key, value in demo.obs.items():
        if key in IMAGE_KEYS:
            # One chunk per frame: training reads random frames. gzip (readable by any HDF5) at
            # level 1: 4x smaller than raw; higher levels cost more time for ~5% less space.
            obs.create_dataset(key, data=value, chunks=(1, *value.shape[1:]), compression="gzip", compression_opts=1)
        else:
            obs.create_dataset(key, data=value)
    group.attrs["num_samples"] = demo.num_samples
    group.attrs["init_state"] = demo.init_state
    for key, value in demo.attrs.items():
        group.attrs[key] = value


# -- reading ----------------------------------------------------------------------------
class DemoFile:
    """One LIBERO demo file (ours or official), validated when opened.

    Opening checks every attribute, key, shape and length (cheap: small arrays only);
    ``deep=True`` also decodes every image chunk, which finds corruption inside the data.
    Demos are read on demand with :meth:`read`; images always come back upright.
    """

    def __init__(self, path: str | Path, deep: bool = False):
        self.path = Path(path)
        self._file = _open_hdf5(self.path)
        try:
            self.meta = self._read_meta()
            self.demo_names = self._demo_names()
            self.lengths = [self._validate_demo(name, deep) for name in self.demo_names]
            self._check_totals()
        except (OSError, RuntimeError, KeyError) as err:  # damaged metadata inside the file
            self._file.close()
            raise T2SError(f"{self.path}: cannot be read ({err}); {_FIX}") from None
        except BaseException:
            self._file.close()
            raise

    def __getstate__(self) -> dict[str, Any]:
        """Pickle as the path: h5py handles cannot cross processes (e.g. DataLoader workers)."""
        return {"path": self.path}

    def __setstate__(self, state: dict[str, Any]) -> None:
        DemoFile.__init__(self, state["path"])

    # -- public -----------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.demo_names)

    def __iter__(self) -> Iterator[Demo]:
        return (self.read(i) for i in range(len(self)))

    def content_sha256(self) -> str:
        """SHA-256 of what a policy learns from: every demo's arrays and initial state, and the
        task's description (instruction, BDDL, env name), without paths or t2s's provenance.

        A file's own SHA-256 changes when the same recipe is generated again at another commit
        (its ``t2s_*`` attributes record the commit and timings); this one does not, so runs
        learned from regenerated, identical demos are recognised as learned from the same data.
        """
        digest = hashlib.sha256()
        attrs = self._file["data"].attrs
        for key in CONTENT_ATTRS:
            digest.update(repr((key, _as_str(attrs[key]))).encode())
        for name in self.demo_names:
            group = self._file[f"data/{name}"]
            for key, value in [("init_state", np.asarray(group.attrs["init_state"])),
                               *((key, self._load(group, key)) for key in STEP_SHAPES)]:
                value = np.ascontiguousarray(value)
                digest.update(repr((name, key, value.dtype.str, value.shape)).encode())
                digest.update(value.data)
        return digest.hexdigest()

    @property
    def image_size(self) -> tuple[int, int]:
        return tuple(self._file[f"data/{self.demo_names[0]}/obs/agentview_rgb"].shape[1:3])

    def read(self, index: int, keys: Sequence[str] | None = None) -> Demo:
        """Demo ``index`` (0-based, in demo-number order); ``keys`` limits the obs read."""
        name = self.demo_names[index]
        group = self._file[f"data/{name}"]
        obs = {k: self._load(group, f"obs/{k}") for k in (keys if keys is not None else OBS_KEYS)}
        if self.meta.image_convention == "opengl":
            obs = {k: (v[:, ::-1].copy() if k in IMAGE_KEYS else v) for k, v in obs.items()}
        return Demo(
            **{k: self._load(group, k) for k in DEMO_KEYS},
            init_state=np.asarray(group.attrs["init_state"]),
            obs=obs,
            attrs={k: v for k, v in group.attrs.items() if k.startswith(T2S_PREFIX)},
        )

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> DemoFile:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- validation -------------------------------------------------------------------
    def _error(self, where: str, what: str, fix: str = _FIX) -> T2SError:
        return T2SError(f"{self.path}: {where}: {what}; {fix}")

    def _load(self, group: h5py.Group, key: str) -> np.ndarray:
        if key not in group:
            raise self._error(f"{group.name[1:]}/{key}", "missing")
        try:
            return group[key][()]
        except (OSError, RuntimeError, ValueError) as err:
            raise self._error(f"{group.name[1:]}/{key}", f"cannot be read ({err})") from None

    def _read_meta(self) -> FileMeta:
        if "data" not in self._file:
            raise self._error("data", "group missing")
        attrs = self._file["data"].attrs
        missing = [k for k in DATA_ATTRS if k not in attrs]
        if missing:
            raise self._error("data", f"attributes missing: {', '.join(missing)}")
        convention = _as_str(attrs["macros_image_convention"])
        if convention not in IMAGE_CONVENTIONS:
            raise self._error(
                "data.attrs['macros_image_convention']",
                f"is {convention!r}, not one of {IMAGE_CONVENTIONS}",
            )
        return FileMeta(
            env_name=_as_str(attrs["env_name"]),
            problem_info=self._json_attr(attrs, "problem_info"),
            bddl_file_name=_as_str(attrs["bddl_file_name"]),
            bddl_file_content=_as_str(attrs["bddl_file_content"]),
            env_args=self._json_attr(attrs, "env_args"),
            image_convention=convention,
            extras={k: _plain(v) for k, v in attrs.items() if k.startswith(T2S_PREFIX)},
        )

    def _json_attr(self, attrs: h5py.AttributeManager, key: str) -> dict[str, Any]:
        try:
            value = json.loads(_as_str(attrs[key]))
        except json.JSONDecodeError as err:
            raise self._error(f"data.attrs[{key!r}]", f"is not valid JSON ({err})") from None
        if not isinstance(value, dict):
            raise self._error(f"data.attrs[{key!r}]", "is not a JSON object")
        return value

    def _demo_names(self) -> list[str]:
        data = self._file["data"]
        names = [k for k in data if _DEMO_NAME.match(k)]
        if not names:
            raise self._error("data", "holds no demo_<i> groups")
        return sorted(names, key=lambda n: int(n.removeprefix("demo_")))

    def _validate_demo(self, name: str, deep: bool) -> int:
        group = self._file[f"data/{name}"]
        if "num_samples" not in group.attrs or "init_state" not in group.attrs:
            raise self._error(f"data/{name}", "attributes num_samples and init_state are required")
        length = int(group.attrs["num_samples"])
        for key, step_shape in STEP_SHAPES.items():
            self._check_dataset(group, key, length, step_shape)
        dones = self._load(group, "dones")
        if length == 0 or dones[-1] != 1:
            raise self._error(f"data/{name}/dones", "must be 1 at the last step (the demo is incomplete)")
        init_state = np.asarray(group.attrs["init_state"])
        if init_state.shape != group["states"].shape[1:]:
            raise self._error(
                f"data/{name}.attrs['init_state']",
                f"has shape {init_state.shape}, states have {group['states'].shape[1:]}",
            )
        if deep:
            for key in STEP_SHAPES:
                self._load(group, key)
        return length

    def _check_dataset(self, group: h5py.Group, key: str, length: int, step: tuple[int | None, ...]) -> None:
        where = f"{group.name[1:]}/{key}"
        if key not in group or not isinstance(group[key], h5py.Dataset):
            raise self._error(where, "missing")
        shape = group[key].shape
        if shape[:1] != (length,) or len(shape) != 1 + len(step):
            raise self._error(where, f"has shape {shape}, expected ({length}, {_fmt(step)}) (num_samples = {length})")
        reference = self._reference_shape(key, shape)
        if any(s is not None and s != d for s, d in zip(step, shape[1:])) or shape[1:] != reference:
            raise self._error(where, f"has shape {shape}, expected ({length}, {_fmt(step)}) "
                              f"as in the other demos {reference}")
        if key.split("/")[-1] in IMAGE_KEYS and group[key].dtype != np.uint8:
            raise self._error(where, f"has dtype {group[key].dtype}, images must be uint8")

    def _reference_shape(self, key: str, shape: tuple[int, ...]) -> tuple[int, ...]:
        """Per-step shape of ``key`` in the first demo: all demos must agree."""
        first = self._file[f"data/{self.demo_names[0]}"]
        return tuple(first[key].shape[1:]) if key in first else tuple(shape[1:])

    def _check_totals(self) -> None:
        attrs = self._file["data"].attrs
        if int(attrs["num_demos"]) != len(self.demo_names):
            raise self._error("data.attrs['num_demos']",
                              f"is {int(attrs['num_demos'])} but the file holds {len(self.demo_names)} demos")
        if int(attrs["total"]) != sum(self.lengths):
            raise self._error("data.attrs['total']",
                              f"is {int(attrs['total'])} but the demos have {sum(self.lengths)} steps")


def _open_hdf5(path: Path) -> h5py.File:
    if not path.is_file():
        raise T2SError(f"{path}: no such file; give a *{FILE_SUFFIX} file or a directory of them")
    try:
        return h5py.File(path, "r")
    except OSError as err:
        raise T2SError(f"{path}: cannot be opened as HDF5, it is truncated or corrupted ({err}); {_FIX}") from None


def find_demo_files(path: str | Path) -> list[Path]:
    """``path`` itself if it is a file, else the ``*_demo.hdf5`` files directly in it."""
    path = Path(path)
    if path.is_dir():
        files = sorted(p for p in path.glob(f"*{FILE_SUFFIX}") if p.is_file())
        if not files:
            raise T2SError(f"{path}: no *{FILE_SUFFIX} files here; generate some with `t2s demos generate`")
        return files
    if not path.exists():
        raise T2SError(f"{path}: no such file or directory")
    return [path]


def _as_str(value: Any) -> str:
    return value.decode("utf-8") if isinstance(value, bytes) else str(value)


def _plain(value: Any) -> Any:
    """h5py attribute values as plain Python values (for printing and comparing)."""
    if isinstance(value, bytes):
        return value.decode("utf-8")
    if isinstance(value, np.generic):
        return value.item()
    return value


def _fmt(step: tuple[int | None, ...]) -> str:
    return ", ".join("*" if s is None else str(s) for s in step)
