"""Evaluation envs as Ray actors (``eval.backend=ray``): one run's rollouts spread over a cluster.

Each actor hosts one ``EnvServer``, exactly what a worker process hosts, so the episodes
are the same as with the process pool: the policy still acts in the calling process, one env
at a time, from each episode's own sampling stream.

Ray places, starts, watches and kills the actors; the steps themselves do not go through
Ray. An actor call costs 2.4 ms of latency and as much CPU, once per env step, which made
evaluation 27 % slower than the process pool on 2 cores (benchmarks/results/ray_pool.md).
So each actor listens on a TCP port of its node, the caller connects to it (an
authenticated ``multiprocessing.connection``, a fresh key per actor), and every reset and
step is one message each way over that socket, as over a worker process's pipe. The caller
must reach the actors' nodes on any TCP port, as Ray's own workers do.

An actor that dies (its node lost, a MuJoCo crash that takes the process down) fails its
episode with the reason, and a new actor takes its place, as a dead worker process is
replaced: a dead process closes its socket; a lost node is noticed by TCP keep-alive
within ``KEEPALIVE_S``. An actor reserves ``CPUS_PER_ENV`` CPU of the cluster; an env that
finds no room within ``START_TIMEOUT_S`` is a clear error, not a hang.

Ray starts its workers at nice 15 unless a node is started with ``RAY_worker_niceness=0``:
on a node shared with other work at nice 0, the env actors then get a small share of the
cores (the README says how to start nodes).
"""

from __future__ import annotations

import functools
import os
import socket
from multiprocessing import AuthenticationError
from multiprocessing.connection import Client, Connection, Listener

from t2s import T2SError
from t2s.cluster import connect
from t2s.envs.rollout import EnvSpec, Worker, serve_env

CPUS_PER_ENV = 1
START_TIMEOUT_S = 600  # building an env on a busy node takes a minute; a full cluster never answers
KEEPALIVE_S = (10, 5, 3)  # idle seconds before probing, seconds between probes, probes: a lost node in 25 s


class _EnvActor:
    """Listens on its node from construction; ``serve`` takes the caller's connection and runs
    the worker loop on it until the caller closes it."""

    def __init__(self, authkey: bytes) -> None:
        import ray

        self.listener = Listener((ray.util.get_node_ip_address(), 0), authkey=authkey)

    def address(self) -> tuple[str, int]:
        return self.listener.address

    def serve(self, spec: EnvSpec) -> None:
        conn = _tuned(self.listener.accept())
        self.listener.close()
        serve_env(spec, conn)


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
        authkey = os.urandom(32)
        self.actor = _actor_class().remote(authkey)
        try:
            address = self._ray.get(self.actor.address.remote(), timeout=START_TIMEOUT_S)
        except self._ray.exceptions.GetTimeoutError:
            self._ray.kill(self.actor)
            raise T2SError(f"no Ray node took an evaluation env within {START_TIMEOUT_S} s: each needs "
                           f"{CPUS_PER_ENV} free CPU (`ray status` shows what is free); use fewer "
                           "eval.workers or more nodes") from None
        except self._ray.exceptions.RayError as err:
            raise T2SError(f"the evaluation env for {self.spec} did not start on Ray:\n{err}") from None
        self.serving = self.actor.serve.remote(self.spec)
        try:
            self.conn = _tuned(Client(address, authkey=authkey))
        except (OSError, EOFError, AuthenticationError) as err:
            self._ray.kill(self.actor)
            raise T2SError(f"cannot reach the evaluation env's Ray actor at {address[0]}:{address[1]} ({err}): "
                           "this machine must reach every Ray node on any TCP port") from None
        kind, payload = self.receive()
        if kind != "ready":
            self.close()
            raise T2SError(f"the evaluation env for {self.spec} did not start on Ray (run `t2s envs check` on "
                           f"that node):\n{payload}")

    def _death(self) -> str:
        """Ray's word on why the actor is gone, if it has one within a few seconds."""
        try:
            self._ray.get(self.serving, timeout=5)
        except self._ray.exceptions.GetTimeoutError:
            pass
        except self._ray.exceptions.RayError as err:
            lines = str(err).strip().splitlines()
            return f"worker died (Ray actor: {lines[0] if lines else type(err).__name__})"
        return "worker died (its Ray actor's connection broke)"

    def close(self) -> None:
        """As a worker process is closed: ask the env to close, give it 10 s, then kill."""
        try:
            self.conn.send(("close", None))
            self._ray.wait([self.serving], timeout=10)
        except OSError:
            pass
        self.conn.close()
        self._ray.kill(self.actor)


def _tuned(conn: Connection) -> Connection:
    """Both ends: no Nagle delay on a step's reply (large ones go out in two writes), and
    keep-alive probes, so a connection to a lost node breaks instead of waiting forever."""
    with socket.socket(fileno=os.dup(conn.fileno())) as sock:  # the same socket, to set its options
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_KEEPALIVE, 1)
        idle, interval, count = KEEPALIVE_S
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_KEEPIDLE, idle)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_KEEPINTVL, interval)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_KEEPCNT, count)
    return conn
