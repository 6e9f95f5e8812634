"""Ray, for the work one machine is too small for: joining a cluster, with clear errors.

Two things use it: ``t2s sweep --ray`` (each cell a Ray task, ``t2s.lifelong.sweep``) and
``eval.backend=ray`` (a run's evaluation envs as Ray actors, ``t2s.envs.ray_pool``). Ray is
an optional dependency (``pip install -e '.[cluster]'``); nothing else imports it.

Every node must run the same t2s and see the same paths: a sweep directory and the demos
live on a shared filesystem (NFS, a cloud volume) mounted at the same place everywhere.
Ray workers start in the node's environment, not the caller's, so the settings that change
what t2s renders or where it caches (``FORWARDED_ENV``) travel with the job.
"""

from __future__ import annotations

import os
import socket
from typing import Any

from t2s import T2SError

RAY_REQUIREMENT = "ray==2.60.0"
#: The caller's settings every Ray worker of the job gets (GL back-end, caches, t2s's path).
FORWARDED_ENV = ("MUJOCO_GL", "PYOPENGL_PLATFORM", "T2S_CACHE_DIR", "PYTHONPATH", "LP_NUM_THREADS")


def ray_module() -> Any:
    try:
        import ray
    except ImportError:
        raise T2SError(f"this needs Ray: pip install '{RAY_REQUIREMENT}' (or pip install -e '.[cluster]')") from None
    return ray


def connect(address: str = "auto") -> Any:
    """The ``ray`` module, joined to the cluster at ``address`` (``auto``: ``$RAY_ADDRESS``, else
    the one started on this machine with ``ray start --head``)."""
    ray = ray_module()
    if ray.is_initialized():
        return ray
    if address != "auto":
        _check_reachable(address)
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    env = {name: os.environ[name] for name in FORWARDED_ENV if name in os.environ}
    try:
        ray.init(address=address, runtime_env={"env_vars": env} if env else None, log_to_driver=False,
                 logging_level="ERROR")
    except (ConnectionError, ValueError, RuntimeError, ray.exceptions.RayError) as err:
        raise T2SError(f"cannot join a Ray cluster at {address!r} ({str(err).splitlines()[0]}); start one with "
                       "`ray start --head` (then other machines: `ray start --address HEAD:6379`) "
                       "or give its address, e.g. --ray 10.0.0.1:6379") from None
    return ray


def _check_reachable(address: str, timeout_s: float = 10.0) -> None:
    """Refuse an address nothing listens at now: Ray itself would retry it for minutes."""
    host, _, port = address.removeprefix("ray://").rpartition(":")
    try:
        with socket.create_connection((host, int(port)), timeout=timeout_s):
            pass
    except ValueError:
        raise T2SError(f"--ray {address!r}: give the head node's HOST:PORT (e.g. 10.0.0.1:6379) or auto") from None
    except OSError as err:
        raise T2SError(f"no Ray cluster answers at {address} ({err.strerror or err}); start one there with "
                       "`ray start --head --port PORT`, or check the address `ray start` printed") from None


def cluster_address() -> str:
    """The address a process started from here passes to ``connect`` to join the same cluster."""
    return ray_module().get_runtime_context().gcs_address


def node_id() -> str:
    """The Ray node this code runs on (as ``ray status`` and ``ray list nodes`` name it)."""
    return ray_module().get_runtime_context().get_node_id()
