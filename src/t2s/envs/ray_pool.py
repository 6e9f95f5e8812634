"""Evaluation envs as Ray actors (``eval.backend=ray``): one run's rollouts spread over a cluster.

Each actor hosts one ``EnvServer``, exactly what a worker process hosts, so the episodes
are the same as with the process pool: the policy still acts in the calling process, one env
at a time, from each episode's own sampling stream. An actor that dies (its node lost, a
MuJoCo crash that takes the process down) fails its episode with the reason, and a new
actor takes its place, as a dead worker process is replaced.

An actor reserves ``CPUS_PER_ENV`` CPU of the cluster; an env that finds no room within
``START_TIMEOUT_S`` is a clear error, not a hang.
"""

from __future__ import annotations

import functools
from typing import Any

from t2s import T2SError
from t2s.cluster import connect
from t2s.envs.rollout import EnvServer, EnvSpec, Worker

CPUS_PER_ENV = 1
START_TIMEOUT_S = 600  # building an env on a busy node takes a minute; a full cluster never answers


class _EnvActor:
    def __init__(self, spec: EnvSpec) -> None:
        self.server = EnvServer(spec)

    def ready(self) -> tuple[str, Any]:
        return "ready", None

    def handle(self, kind: str, payload: Any) -> tuple[str, Any]:
        return self.server.handle(kind, payload)


@functools.cache
def _actor_class():
    """``_EnvActor`` as a Ray actor class, made once per process."""
    import ray

    return ray.remote(num_cpus=CPUS_PER_ENV, max_restarts=0)(_EnvActor)


class RayWorker(Worker):
    """One env actor, a ``t2s.envs.rollout.Worker`` as the env processes are."""

    def __init__(self, spec: EnvSpec) -> None:
        self.spec = spec
        self._ray = connect()
        self._start()

    def _start(self) -> None:
        self.actor = _actor_class().remote(self.spec)
        self._pending = self.actor.ready.remote()
        try:
            kind, payload = self._ray.get(self._pending, timeout=START_TIMEOUT_S)
        except self._ray.exceptions.GetTimeoutError:
            self._ray.kill(self.actor)
            raise T2SError(f"no Ray node took an evaluation env within {START_TIMEOUT_S} s: each needs "
                           f"{CPUS_PER_ENV} free CPU (`ray status` shows what is free); use fewer "
                           "eval.workers or more nodes") from None
        except self._ray.exceptions.RayError as err:
            raise T2SError(f"the evaluation env for {self.spec} did not start on Ray (run `t2s envs check` on "
                           f"that node):\n{err}") from None
        self._pending = None

    @property
    def handle(self) -> Any:
        return self._pending

    @staticmethod
    def wait(handles: list[Any]) -> list[Any]:
        import ray

        ready, _ = ray.wait(handles, num_returns=1)
        return ready

    def send(self, kind: str, payload: Any) -> None:
        self._pending = self.actor.handle.remote(kind, payload)

    def receive(self) -> tuple[str, Any]:
        pending, self._pending = self._pending, None
        try:
            return self._ray.get(pending)
        except self._ray.exceptions.RayError as err:
            reason = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
            return "error", f"worker died (Ray actor: {reason})"

    def close(self) -> None:
        self._ray.kill(self.actor)
