"""Generate LIBERO-format demonstrations with the scripted experts, in two resumable stages.

Stage 1 rolls the expert without cameras (fast) and records states and actions; stage 2
renders the observations from the recorded states with W worker processes. Work lives in
``DIR/_partial/<task>/`` until a task is complete, one atomically written file per unit:

- ``attempt_<k>.npz``: stage 1, attempt ``k`` (seed derived from the dataset seed, task id
  and ``k``), successful or not; a rerun never redoes an attempt that has a file;
- ``demo_<k>.hdf5``: stage 2, attempt ``k`` rendered, a one-demo file in LIBERO's layout.

When all demos of a task are rendered they are merged into ``DIR/<task>_demo.hdf5``
(written under a temporary name, validated, renamed) and the task's partial folder goes.
A kill at any point therefore loses at most the units in flight, and the final files are
either absent or complete. Demo ``i`` of a task is always its ``i``-th successful attempt,
and attempt ``k``'s placement depends only on (seed, task, k), not on interruptions or
on how the attempts were spread over workers.
"""

from __future__ import annotations

import contextlib
import json
import multiprocessing
import shutil
import time
from collections import Counter
from collections.abc import Callable, Iterable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

import t2s
from t2s import T2SError
from t2s.data.hdf5 import FILE_SUFFIX, DemoFile, merge_demo_files, write_demo_file
from t2s.data.libero_schema import file_meta, render_demo
from t2s.envs.experts import REVISION as EXPERT_REVISION
from t2s.envs.render_profiles import check_render_profile
from t2s.envs.suites import TaskSpec, get_task
from t2s.files import atomic_path, directory_lock, save_npz, write_text
from t2s.seeding import demo_attempt_seed

MANIFEST = "t2s_demos.json"
PARTIAL_DIR = "_partial"


@dataclass(frozen=True)
class DatasetSpec:
    """What makes two runs' demos interchangeable: a directory holds one spec only."""

    render_profile: str = "fast"
    image_size: int = 128
    seed: int = 0
    robot_init_noise: float = 0.02  # EnvConfig.robot_init_noise: the arm's pose varies per demo
    # Std (action units) of the noise added to the arm's executed actions, the expert's own
    # action being recorded (DART; see t2s.envs.experts.rollout_expert). 0: plain demos.
    action_noise: float = 0.0
    # The scripts that made the demos (t2s.envs.experts.REVISION): not a choice, the
    # installed t2s makes its own revision's demos only.
    expert_revision: int = field(default=EXPERT_REVISION, init=False)


#: Spec fields added after datasets were made: the value every older dataset has.
LEGACY_SPEC = {"action_noise": 0.0, "expert_revision": 1}


def _stored_spec(stored: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """The spec as a manifest (no prefix) or a file's attributes (``t2s_``) record it."""
    return {f"{prefix}{k}": stored.get(f"{prefix}{k}", LEGACY_SPEC.get(k)) for k in asdict(DatasetSpec())}


@dataclass(frozen=True)
class GenerateRequest:
    suite: str
    task_ids: list[int]
    demos_per_task: int
    out_dir: Path
    spec: DatasetSpec = DatasetSpec()
    workers: int = 1

    @property
    def max_attempts(self) -> int:
        """Seeds tried per task before giving up (the experts succeed ≥ 95% of the time)."""
        return 2 * self.demos_per_task + 10


@dataclass
class GenerateReport:
    rollouts: int = 0
    failed_rollouts: int = 0
    rendered: int = 0
    files: list[Path] = field(default_factory=list)
    stage1_s: float = 0.0  # wall time of the rollouts
    stage2_s: float = 0.0  # wall time of rendering and writing the final files


def demo_file_path(out_dir: Path, task: TaskSpec) -> Path:
    return Path(out_dir) / f"{task.name}{FILE_SUFFIX}"


# -- one task's progress ----------------------------------------------------------------
@dataclass
class _TaskWork:
    """What is already done for one task: the final file, then the partial units."""

    task: TaskSpec
    final: Path
    partial: Path
    done: int = 0  # demos already in the final file
    tried: int = 0  # attempts < tried are accounted for by the final file
    successes: list[int] = field(default_factory=list)  # attempts >= tried that succeeded
    failures: list[str] = field(default_factory=list)
    next_attempt: int = 0

    def attempt_path(self, k: int) -> Path:
        return self.partial / f"attempt_{k:05d}.npz"

    def part_path(self, k: int) -> Path:
        return self.partial / f"demo_{k:05d}.hdf5"

    def selected(self, n: int) -> list[int]:
        """The attempts that become the new demos: the first successes, in order."""
        return self.successes[: max(0, n - self.done)]

    def missing(self, n: int) -> int:
        return max(0, n - self.done - len(self.successes))


def _scan_task(task: TaskSpec, req: GenerateRequest) -> _TaskWork:
    work = _TaskWork(task, demo_file_path(req.out_dir, task), req.out_dir / PARTIAL_DIR / task.name)
    if work.final.exists():
        with DemoFile(work.final) as f:
            _check_final(f, req)
            work.done, work.tried = len(f), int(f.meta.extras.get("t2s_attempts", len(f)))
    work.next_attempt = work.tried
    for path in sorted(work.partial.glob("attempt_*.npz")):
        k = int(path.stem.removeprefix("attempt_"))
        if k < work.tried:
            continue
        with np.load(path) as rec:
            if bool(rec["success"]):
                work.successes.append(k)
            else:
                work.failures.append(str(rec["failure_reason"]))
        work.next_attempt = max(work.next_attempt, k + 1)
    work.successes.sort()
    return work


def _check_final(f: DemoFile, req: GenerateRequest) -> None:
    if not f.meta.made_by_t2s:
        raise T2SError(f"{f.path} was not made by t2s; refusing to add to it: choose another --out")
    want = {f"t2s_{k}": v for k, v in asdict(req.spec).items()}
    have = _stored_spec(f.meta.extras, "t2s_")
    if have != want:
        raise T2SError(
            f"{f.path} holds demos made with {_fmt_spec(have)} but you asked for {_fmt_spec(want)}; "
            "demos are never overwritten: use another --out directory, or delete this file"
        )


def _fmt_spec(values: dict[str, Any]) -> str:
    return ", ".join(f"{k.removeprefix('t2s_').replace('_', ' ')} {v}" for k, v in values.items())


def dataset_spec(out_dir: Path) -> dict[str, Any]:
    """The spec a t2s demo directory was made with; {} for one without a manifest (LIBERO's files)."""
    path = Path(out_dir) / MANIFEST
    if not path.exists():
        return {}
    try:
        return _stored_spec(json.loads(path.read_text(encoding="utf-8")))
    except (json.JSONDecodeError, AttributeError) as err:
        raise T2SError(f"{path}, the demo directory's manifest, is not valid JSON ({err}): delete it "
                       "(generating into the directory writes it again) or use another directory") from None


def _check_manifest(req: GenerateRequest) -> None:
    """Refuse a directory made with another spec; write the spec for the next run."""
    want, have = asdict(req.spec), dataset_spec(req.out_dir)
    if have:
        if have != want:
            raise T2SError(
                f"{req.out_dir} holds demos made with {_fmt_spec(have)} but you asked for "
                f"{_fmt_spec(want)}; demos are never overwritten: use another --out "
                f"directory, or ask for the same settings to resume or extend it"
            )
        return
    req.out_dir.mkdir(parents=True, exist_ok=True)
    write_text(req.out_dir / MANIFEST, json.dumps({**want, "t2s_version": t2s.__version__}, indent=2) + "\n")


# -- worker side: one env per process, kept while the task stays the same -----------------
_ENV: tuple[tuple, Any] | None = None


def _env_for(suite: str, task_id: int, cameras: bool, spec: DatasetSpec):
    global _ENV
    from t2s.envs.libero_env import make_env

    key = (suite, task_id, cameras, spec.image_size, spec.render_profile)
    if _ENV is None or _ENV[0] != key:
        _close_env()
        env = make_env(suite, task_id, cameras=cameras, image_size=spec.image_size, render_profile=spec.render_profile,
                       robot_init_noise=spec.robot_init_noise)
        _ENV = (key, env)
    return _ENV[1]


def _close_env() -> None:
    global _ENV
    if _ENV is not None:
        _ENV[1].close()
        _ENV = None


def _rollout_unit(unit: tuple) -> tuple[int, int, bool, str]:
    """Stage 1: one expert attempt without cameras, saved whether it succeeded or not."""
    from t2s.envs.experts import rollout_expert

    suite, task_id, attempt, spec, path = unit
    env = _env_for(suite, task_id, cameras=False, spec=spec)
    ep = rollout_expert(env, seed=demo_attempt_seed(spec.seed, task_id, attempt), action_noise=spec.action_noise)
    arrays = {f"proprio_{k}": v for k, v in ep.proprio.items()} if ep.success else {}
    if ep.success:
        arrays.update(states=ep.states, actions=ep.actions)
    save_npz(
        path, success=np.array(ep.success), seed=np.array(ep.seed), failure_reason=np.array(ep.failure_reason),
        layout=env.fixture_layout(), **arrays,
    )
    return task_id, attempt, ep.success, ep.failure_reason


def _render_unit(unit: tuple) -> tuple[int, int]:
    """Stage 2: render one recorded rollout with cameras into a one-demo LIBERO file."""
    suite, task_id, attempt, spec, rollout_path, part_path = unit
    env = _env_for(suite, task_id, cameras=True, spec=spec)
    with np.load(rollout_path) as rec:
        _restore_layout(env, int(rec["seed"]), rec["layout"], rollout_path)
        demo = render_demo(env, rec["states"], rec["actions"],
                           {k[8:]: rec[k] for k in rec.files if k.startswith("proprio_")})
        demo.attrs.update(t2s_seed=int(rec["seed"]), t2s_attempt=attempt)
    with atomic_path(part_path) as tmp:
        write_demo_file(tmp, file_meta(env, spec), [demo])
    return task_id, attempt


def _restore_layout(env, seed: int, layout: np.ndarray, source: Path) -> None:
    """Place the fixtures as in the rollout (they are not in the MuJoCo state)."""
    env.reset(seed=seed)
    if not np.array_equal(env.fixture_layout(), layout):
        raise T2SError(
            f"{source}: resetting with the rollout's seed {seed} does not reproduce its fixture "
            "layout (was the simulator stack changed since stage 1?); delete the _partial "
            "directory of this task to roll it out again"
        )




# -- driver -----------------------------------------------------------------------------
@contextlib.contextmanager
def _executor(workers: int) -> Iterator[Callable[[Callable, Iterable], Iterator]]:
    """``map`` in this process for one worker, else over a pool of fresh (spawned) processes.

    Spawned, not forked: OpenGL contexts and MuJoCo renderers do not survive a fork.
    """
    if workers == 1:
        try:
            yield map
        finally:
            _close_env()
        return
    from t2s.envs.gl import configure_gl

    configure_gl()  # probe once here; the workers inherit the choice through the environment
    with multiprocessing.get_context("spawn").Pool(workers) as pool:
        yield lambda fn, units: pool.imap_unordered(fn, units)


def generate(req: GenerateRequest) -> GenerateReport:
    """Make (or resume, or extend) ``demos_per_task`` demos for every requested task."""
    _validate(req)
    with directory_lock(req.out_dir, "t2s demos generate", wait=True):
        _check_manifest(req)
        works = [_scan_task(get_task(req.suite, t), req) for t in req.task_ids]
        report = GenerateReport()
        start = time.perf_counter()
        with _executor(req.workers) as run:
            _stage1(req, works, run, report)
            report.stage1_s = time.perf_counter() - start
            short = [w for w in works if w.missing(req.demos_per_task)]
            _stage2(req, [w for w in works if w not in short], run, report)
        report.files = [_assemble(w, req) for w in works if w not in short]
        report.stage2_s = time.perf_counter() - start - report.stage1_s
    if short:
        raise T2SError(_shortfall_message(short, req))
    return report


def _validate(req: GenerateRequest) -> None:
    check_render_profile(req.spec.render_profile)
    if req.demos_per_task < 1:
        raise T2SError(f"--demos-per-task must be at least 1, not {req.demos_per_task}")
    if req.workers < 1:
        raise T2SError(f"--workers must be at least 1, not {req.workers}")
    if req.spec.image_size < 8:
        raise T2SError(f"--image-size {req.spec.image_size} is too small; use at least 8 (LIBERO uses 128)")
    if req.out_dir.exists() and not req.out_dir.is_dir():
        raise T2SError(f"--out {req.out_dir} is a file; give a directory")


def _stage1(req: GenerateRequest, works: list[_TaskWork], run, report: GenerateReport) -> None:
    """Roll attempts until every task has enough successes or has used its attempts."""
    n = req.demos_per_task
    total = sum(w.missing(n) for w in works)
    by_id = {w.task.task_id: w for w in works}
    with tqdm(total=total, desc="stage 1: expert rollouts (no cameras)", unit="demo", disable=total == 0) as bar:
        while units := _next_rollouts(req, works):
            for task_id, attempt, success, reason in run(_rollout_unit, units):
                w = by_id[task_id]
                report.rollouts += 1
                if success:
                    w.successes.append(attempt)
                    bar.update(1)
                else:
                    w.failures.append(reason)
                    report.failed_rollouts += 1
                    bar.set_postfix(failed=report.failed_rollouts)
    for w in works:
        w.successes.sort()


def _next_rollouts(req: GenerateRequest, works: list[_TaskWork]) -> list[tuple]:
    units = []
    for w in works:
        count = min(w.missing(req.demos_per_task), req.max_attempts - w.next_attempt)
        for k in range(w.next_attempt, w.next_attempt + max(0, count)):
            units.append((req.suite, w.task.task_id, k, req.spec, w.attempt_path(k)))
        w.next_attempt += max(0, count)
    return units


def _stage2(req: GenerateRequest, works: list[_TaskWork], run, report: GenerateReport) -> None:
    units = [
        (req.suite, w.task.task_id, k, req.spec, w.attempt_path(k), w.part_path(k))
        for w in works for k in w.selected(req.demos_per_task) if not w.part_path(k).exists()
    ]
    with tqdm(total=len(units), desc=f"stage 2: rendering {req.spec.image_size}px ({req.spec.render_profile})",
              unit="demo", disable=not units) as bar:
        for _ in run(_render_unit, units):
            report.rendered += 1
            bar.update(1)


def _assemble(w: _TaskWork, req: GenerateRequest) -> Path:
    """Merge the final file's demos and the new parts into a new final file, atomically."""
    new = w.selected(req.demos_per_task)
    if not new:
        return w.final
    sources = [(w.final, name) for name in _demo_names(w.final)] + [(w.part_path(k), "demo_0") for k in new]
    with DemoFile(w.part_path(new[-1])) as part:
        meta = part.meta
    meta.extras["t2s_attempts"] = new[-1] + 1
    with atomic_path(w.final) as tmp:
        merge_demo_files(tmp, meta, sources)
        DemoFile(tmp).close()  # validate before it replaces anything
    shutil.rmtree(w.partial)
    with contextlib.suppress(OSError):
        w.partial.parent.rmdir()  # only if no other task is unfinished
    return w.final


def _demo_names(path: Path) -> list[str]:
    if not path.exists():
        return []
    with DemoFile(path) as f:
        return list(f.demo_names)


def _shortfall_message(short: list[_TaskWork], req: GenerateRequest) -> str:
    lines = []
    for w in short:
        have = w.done + len(w.successes)
        reasons = "; ".join(f"{r} ({c}x)" for r, c in Counter(w.failures).most_common(3))
        lines.append(f"{req.suite} task {w.task.task_id} ({w.task.name}): {have} successes in {w.next_attempt} "
                     f"attempts — {reasons}")
    return (
        f"the expert did not reach {req.demos_per_task} successful demos within {req.max_attempts} attempts for:\n  "
        + "\n  ".join(lines)
        + f"\nIts successful rollouts are kept in {req.out_dir / PARTIAL_DIR}; ask for fewer demos "
        "(--demos-per-task) or fix the expert, then rerun the same command to resume."
    )
