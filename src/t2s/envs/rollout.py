"""Parallel evaluation: W env processes, the policy in the main process.

Each worker process holds one environment of the task (built once, reset between
episodes without a rebuild) and answers ``reset``/``step`` messages with the observation
a policy needs, its cameras encoded (``EnvSpec.vision``). The main process acts on each
env as soon as its step returns (``EnvPool.evaluate``), so stepping and acting overlap and
an episode never depends on the other envs.

Episode i starts from the suite's evaluation init state i, reset with a seed derived from
(run seed, task, i) — LIBERO places its fixtures at reset, outside the state, so the seed
is part of the episode — followed by LIBERO's settling steps (``SETTLE_STEPS`` no-op
actions with the gripper open, as its evaluation does). An episode ends on success or
after ``max_steps``. A crashing environment (a MuJoCo error, a dead process) fails that
episode with the reason recorded; the worker is restarted and evaluation goes on.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import time
import traceback
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from multiprocessing.connection import Connection, wait
from typing import Any, Protocol

import numpy as np

from t2s import T2SError
from t2s.data.features import PROPRIO_SOURCES, VisualForm
from t2s.envs.libero_env import OBS_SOURCES
from t2s.envs.step_timing import StepTimer
from t2s.seeding import stream_seed
from t2s.threads import flush_denormals, torch_threads

SETTLE_STEPS = 5
SETTLE_ACTION = np.array([0, 0, 0, 0, 0, 0, -1.0])
CAMERAS = ("agentview_rgb", "eye_in_hand_rgb")  # in the order the policy takes them
#: What a worker sends back per step: the policy's inputs (any ``PolicyConfig.proprio``), nothing else.
POLICY_OBS = (*CAMERAS, *dict.fromkeys(key for keys in PROPRIO_SOURCES.values() for key in keys))


@dataclass(frozen=True)
class EnvSpec:
    """What a worker builds. ``vision``: the feature form (``VisionEncoder``) the worker
    encodes its two cameras into, next to the images; None sends images only.
    ``images=False`` (with ``vision``): the features travel without the images, which are
    12× their size, for an evaluation that records no video.

    Encoding in the workers runs it in parallel: in the main process it was the largest
    part of each step (4 images ≈ 30 ms against ≈ 6 ms for the policy on 2 envs).
    """

    suite: str
    task_id: int
    image_size: int = 128
    render_profile: str = "fast"
    vision: VisualForm | None = None
    #: time each part of every step (``t2s.envs.step_timing``; ``EnvPool.step_breakdown``)
    profile: bool = False
    images: bool = True

    def __post_init__(self) -> None:
        if not self.images and self.vision is None:
            raise T2SError("EnvSpec(images=False) needs vision=...: a step would send the policy nothing to see")


@dataclass
class EpisodeResult:
    episode: int  # evaluation init state index
    seed: int
    success: bool
    steps: int
    failure: str = ""  # "" on success, "timeout", or what crashed

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


class ActionSource(Protocol):
    """What evaluation needs of a policy: start an episode, then act on its steps
    (``EnvPool.evaluate`` passes one env at a time)."""

    def start(self, slot: int, seed: int) -> None:
        """A new episode in env ``slot``; ``seed`` is the episode's (for its own sampling stream)."""
        ...

    def act(self, slots: Sequence[int], obs: Sequence[dict[str, np.ndarray]]) -> np.ndarray: ...


def eval_seed(seed: int, task_id: int, episode: int) -> int:
    """The reset seed of evaluation episode ``episode`` (an init state index) of suite task ``task_id``."""
    return stream_seed(seed, "eval.episode", task_id, episode)


# -- worker side --------------------------------------------------------------------------
#: Mesa's llvmpipe renders in the calling thread: its default, a render thread per core,
#: only adds hand-offs when every core already runs an env (benchmarks/results/rollout.md).
WORKER_ENV = {"LP_NUM_THREADS": "0"}


class EnvServer:
    """One env of the spec and its encoder, answering ``reset``/``step`` requests: the whole
    job of an evaluation worker, whichever backend hosts it (a process, a Ray actor)."""

    def __init__(self, spec: EnvSpec) -> None:
        for name, value in WORKER_ENV.items():
            os.environ.setdefault(name, value)  # before the first GL context; a user's setting wins
        from t2s.envs.libero_env import make_env

        self.env = make_env(spec.suite, spec.task_id, cameras=True, image_size=spec.image_size,
                            render_profile=spec.render_profile)
        self.encoder = _worker_encoder(spec)
        self.images = spec.images
        self.timer = StepTimer(self.env) if spec.profile else None

    def handle(self, kind: str, payload: Any) -> tuple[str, Any]:
        """``("obs", (policy inputs, success, timings))``, or ``("error", reason)`` if the sim failed."""
        started = time.perf_counter()
        try:
            if kind == "reset":
                state, seed = payload
                self.env.reset_to(state, seed=seed)
                for _ in range(SETTLE_STEPS):
                    obs, *_ = self.env.step(SETTLE_ACTION)
            else:
                obs, *_ = self.env.step(payload)
            sent = {k: np.asarray(obs[OBS_SOURCES[k]]) for k in POLICY_OBS}
            if self.encoder is not None:
                sent["features"] = self.encoder(sent, self.timer)
                if not self.images:
                    for camera in CAMERAS:
                        del sent[camera]
            success = self.env.success()
            timings = None
            if self.timer is not None:
                timings = self.timer.take()
                timings["worker other"] = time.perf_counter() - started - sum(timings.values())
            return "obs", (sent, success, timings)
        except Exception as err:  # noqa: BLE001 - MuJoCo instabilities surface as exceptions
            return "error", f"{type(err).__name__}: {err}"

    def close(self) -> None:
        self.env.close()


def serve_env(spec: EnvSpec, conn: Connection) -> None:
    """Build the spec's ``EnvServer`` and answer ``conn``'s requests until ``close``: the loop of
    an evaluation worker at the far end of a pipe (a process) or of a socket (a Ray actor)."""
    try:
        server = EnvServer(spec)
    except Exception:  # noqa: BLE001 - reported to the main process, which decides
        conn.send(("error", traceback.format_exc(limit=3)))
        return
    conn.send(("ready", None))
    while True:
        kind, payload = conn.recv()
        if kind == "close":
            server.close()
            return
        conn.send(server.handle(kind, payload))


def _worker_encoder(spec: EnvSpec) -> Callable[[dict[str, np.ndarray], StepTimer | None], np.ndarray] | None:
    """``obs -> (2, *feature shape)`` for agentview and eye-in-hand, rounded through fp16
    as the feature cache stores them; one thread, as every process shares the cores.
    With a timer the cameras are encoded one call each, to time each."""
    if spec.vision is None:
        return None
    from t2s.models.encoders import VisionEncoder

    vision = VisionEncoder(form=spec.vision, image_size=spec.image_size, threads=1)

    def encode(obs: dict[str, np.ndarray], timer: StepTimer | None) -> np.ndarray:
        if timer is None:
            features = vision.encode(np.stack([obs[k] for k in CAMERAS]))
        else:
            parts = []
            for k in CAMERAS:
                with timer.phase(f"encode {k}"):
                    parts.append(vision.encode(obs[k][None]))
            features = np.concatenate(parts)
        return features.astype(np.float16).astype(np.float32)

    return encode


class Worker:
    """An ``EnvServer`` (``serve_env``) at the other end of ``self.conn``: a pipe to a process
    here, a socket to a Ray actor (``t2s.envs.ray_pool``). A backend says how the server is
    started (``_start``), stopped (``close``) and why it is gone when the connection breaks
    (``_death``); a dead worker's ``receive`` answers ``("error", reason)``."""

    conn: Connection

    def _start(self) -> None:
        raise NotImplementedError

    def _death(self) -> str:
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError

    def send(self, kind: str, payload: Any) -> None:
        """Hand the worker a request; a dead worker's answer is then ``receive``'s error."""
        try:
            self.conn.send((kind, payload))
        except OSError:
            pass  # the connection is closed: receive() reports the death

    def receive(self) -> tuple[str, Any]:
        try:
            return self.conn.recv()
        except (EOFError, OSError):
            return "error", self._death()

    def call(self, kind: str, payload: Any) -> tuple[str, Any]:
        self.send(kind, payload)
        return self.receive()

    def restart(self) -> None:
        self.close()
        self._start()


class ProcessWorker(Worker):
    """One env process on this machine."""

    def __init__(self, spec: EnvSpec) -> None:
        self.spec = spec
        self._start()

    def _start(self) -> None:
        ctx = mp.get_context("spawn")  # a fresh interpreter: no inherited GL or torch state
        self.conn, child = ctx.Pipe()
        self.process = ctx.Process(target=serve_env, args=(self.spec, child), daemon=True)
        self.process.start()
        child.close()
        kind, payload = self.receive()
        if kind != "ready":
            raise T2SError(f"the evaluation env for {self.spec} did not start (run `t2s envs check`):\n{payload}")

    def _death(self) -> str:
        self.process.join(timeout=1)
        return f"worker process died (exit code {self.process.exitcode})"

    def close(self) -> None:
        if self.process.is_alive():
            try:
                self.conn.send(("close", None))
                self.process.join(timeout=10)
            except OSError:
                pass
        if self.process.is_alive():
            self.process.kill()
            self.process.join()
        self.conn.close()


BACKENDS = ("process", "ray")


def _worker_class(backend: str) -> type:
    if backend == "process":
        return ProcessWorker
    if backend == "ray":
        from t2s.envs.ray_pool import RayWorker

        return RayWorker
    raise T2SError(f"unknown evaluation backend {backend!r}: choose one of {', '.join(BACKENDS)}")


class EnvPool:
    """W worker envs of one task, kept across evaluations of that task.

    ``backend``: ``process`` (W processes on this machine) or ``ray`` (W Ray actors, one env
    each, wherever the cluster has room: ``t2s.envs.ray_pool``). Both serve the same
    ``EnvServer``, so episodes are the same either way.
    """

    def __init__(self, spec: EnvSpec, workers: int, backend: str = "process") -> None:
        self.spec = spec
        self.workers: list[Worker] = []
        self._seconds: dict[str, float] = {}  # EnvSpec.profile: time per part, summed over steps
        self._timed_steps = 0
        worker = _worker_class(backend)
        try:
            for _ in range(max(1, workers)):
                self.workers.append(worker(spec))
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        for worker in self.workers:
            worker.close()
        self.workers = []

    def __enter__(self) -> EnvPool:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def step_breakdown(self) -> dict[str, float]:
        """Milliseconds per env step in each part, over the steps evaluated since the last
        call (``EnvSpec.profile``): the worker's parts (``StepTimer``), the policy,
        ``ipc + waiting`` (a step's round trip minus the worker's own time) and ``episode
        resets`` (LIBERO's settling steps included), spread over the steps. With one worker
        the parts sum to the wall time."""
        steps, seconds = max(self._timed_steps, 1), self._seconds
        self._seconds, self._timed_steps = {}, 0
        return {part: 1000 * total / steps for part, total in seconds.items()}

    def _charge(self, part: str, seconds: float) -> None:
        self._seconds[part] = self._seconds.get(part, 0.0) + seconds

    def evaluate(
        self,
        policy: ActionSource,
        init_states: np.ndarray,
        episodes: Sequence[int],
        max_steps: int,
        seed: int,
        on_episode: Callable[[EpisodeResult], None] | None = None,
        on_frame: Callable[[int, dict[str, np.ndarray]], None] | None = None,
    ) -> list[EpisodeResult]:
        """Run ``episodes`` (init state indices), one live episode per worker, until all end.

        Each env is served as soon as its step comes back: the policy acts on that env alone
        and sends its action while the other envs are still stepping, so no env waits for the
        slowest one and acting overlaps stepping. Acting on one env at a time also makes
        every episode's actions independent of the others and of timing: the same episodes
        give the same results with any number of workers (sampling policies draw from a
        stream per episode, ``ActionSource.start``'s seed).

        ``on_frame(episode, obs)`` sees every observation the policy acts on (for videos).
        """
        queue = list(episodes)[::-1]
        live: dict[int, dict[str, Any]] = {}  # worker slot -> episode, seed, steps, obs, sent
        results: list[EpisodeResult] = []

        def finish(slot: int, success: bool, failure: str) -> None:
            ep = live.pop(slot)
            result = EpisodeResult(ep["episode"], ep["seed"], success, ep["steps"], failure)
            results.append(result)
            if on_episode:
                on_episode(result)

        def observe(slot: int, obs: dict[str, np.ndarray]) -> None:
            if on_frame:
                on_frame(live[slot]["episode"], obs)

        def act(slot: int, obs: dict[str, np.ndarray]) -> None:
            acting = time.perf_counter()
            action = policy.act([slot], [obs])[0]
            live[slot]["sent"] = time.perf_counter()
            live[slot]["acting"] = live[slot]["sent"] - acting
            self.workers[slot].send("step", action)

        def start(slot: int) -> None:
            while queue:
                episode = queue.pop()
                s = eval_seed(seed, self.spec.task_id, episode)
                live[slot] = {"episode": episode, "seed": s, "steps": 0}
                resetting = time.perf_counter()
                kind, payload = self.workers[slot].call("reset", (init_states[episode], s))
                if self.spec.profile:
                    self._charge("episode resets", time.perf_counter() - resetting)
                if kind == "obs":
                    observe(slot, payload[0])
                    policy.start(slot, s)
                    act(slot, payload[0])
                    return
                finish(slot, False, f"reset failed: {payload}")
                self.workers[slot].restart()

        for slot in range(len(self.workers)):
            start(slot)
        while live:
            ready = wait([self.workers[slot].conn for slot in live])
            for slot in [s for s in sorted(live) if self.workers[s].conn in ready]:
                kind, payload = self.workers[slot].receive()
                live[slot]["steps"] += 1
                if kind == "error":
                    finish(slot, False, payload)
                    self.workers[slot].restart()
                    start(slot)
                    continue
                obs, success, timings = payload
                observe(slot, obs)
                if timings is not None:
                    self._account(timings, live[slot]["acting"], time.perf_counter() - live[slot]["sent"])
                if success or live[slot]["steps"] >= max_steps:
                    finish(slot, success, "" if success else "timeout")
                    start(slot)
                else:
                    act(slot, obs)
        return sorted(results, key=lambda r: r.episode)

    def _account(self, worker: dict[str, float], policy: float, round_trip: float) -> None:
        for part, seconds in worker.items():
            self._charge(part, seconds)
        self._charge("policy", policy)
        self._charge("ipc + waiting", round_trip - sum(worker.values()))
        self._timed_steps += 1


class PolicyActor:
    """A trained policy as an ``ActionSource``: one history per env slot, acting on the
    features the workers encoded (``EnvSpec.vision``). Use it as a context manager around
    the evaluation: inside, the policy acts in ``Policy.acting`` (the task's tokens gathered
    once) with ``threads`` intra-op threads and denormals flushed, set once, not per step.

    ``binary_gripper``: send the gripper command's sign, as the demonstrations do; an
    ensembled or regressed command near 0 would leave the gripper half shut.
    ``threads``: torch's intra-op threads while acting (``EvalConfig.threads``).
    ``seed``: with the episode's seed, the seed of each episode's sampling stream.
    """

    def __init__(self, policy, task: int, language: np.ndarray, greedy: bool = False,
                 binary_gripper: bool = True, threads: int | None = 1, seed: int = 0) -> None:
        self.policy, self.task, self.language, self.greedy = policy, task, language, greedy
        self.binary_gripper, self.threads, self.seed = binary_gripper, threads, seed
        self.histories: dict[int, Any] = {}
        self._session: contextlib.ExitStack | None = None
        self.proprio_keys = PROPRIO_SOURCES[policy.config.proprio]  # as its training features had it

    def __enter__(self) -> PolicyActor:
        with contextlib.ExitStack() as stack:
            stack.enter_context(torch_threads(self.threads))
            stack.enter_context(flush_denormals())
            stack.enter_context(self.policy.acting(self.task))
            self._session = stack.pop_all()
        return self

    def __exit__(self, *exc) -> None:
        session, self._session = self._session, None
        if session is not None:
            session.close()

    def start(self, slot: int, seed: int) -> None:
        sampling_seed = stream_seed(self.seed, "eval.episode_sampling", seed)
        self.histories[slot] = self.policy.new_history(self.language, sampling_seed=sampling_seed)

    def act(self, slots: Sequence[int], obs: Sequence[dict[str, np.ndarray]]) -> np.ndarray:
        if self._session is None:
            raise T2SError("PolicyActor acts inside its context: "
                           "`with PolicyActor(...) as actor: pool.evaluate(actor, ...)`")
        if "features" not in obs[0]:
            raise T2SError("PolicyActor acts on encoded features: build the EnvPool with EnvSpec(vision=...)")
        histories = [self.histories[s] for s in slots]
        for history, o in zip(histories, obs):
            f = o["features"]
            proprio = np.concatenate([o[key] for key in self.proprio_keys]).astype(np.float32)
            history.push(proprio, f[0], f[1])
        actions = self.policy.act_batch(histories, self.task, greedy=self.greedy).numpy()
        if self.binary_gripper:  # demos command the gripper fully open or closed; averaging blurs it
            actions[:, -1] = np.where(actions[:, -1] >= 0, 1.0, -1.0)
        return actions
