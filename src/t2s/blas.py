"""One BLAS kernel set for the simulator on every x86 processor with AVX2.

numpy's OpenBLAS picks its kernels by the processor it runs on (Zen, SkylakeX, Haswell, ...),
and robosuite's arm controller solves with them at every step, so the same command and seed
rolled out other demos on another processor model: the libero_goal demos regenerated on an
AMD EPYC machine differ in every file from those generated with the same code and seed on an
earlier machine, and forcing other kernels on one machine moves a rollout from its first step
(docs/protocol.md, "Across processors"). The Haswell kernels are OpenBLAS's own choice on AMD
Zen and run on every AVX2 processor, so pinning them changes nothing where Zen or Haswell was
picked and makes the BLAS path one path everywhere else.
"""

from __future__ import annotations

import os
import platform
from functools import cache, lru_cache
from pathlib import Path

PINNED_KERNELS = "Haswell"
_NEEDS = {"avx2", "fma"}


@cache
def cpuinfo(field: str) -> str | None:
    """The first processor's ``field`` in /proc/cpuinfo ("flags", "model name"); None off Linux."""
    try:
        for line in Path("/proc/cpuinfo").read_text(encoding="utf-8").splitlines():
            key, _, value = line.partition(":")
            if key.strip() == field:
                return value.strip()
    except OSError:
        pass
    return None


def _cpu_flags() -> set[str]:
    return set((cpuinfo("flags") or "").split())


def pin_blas_kernels() -> None:
    """Ask OpenBLAS for the Haswell kernels, where the processor runs them and the user has not
    chosen others (``OPENBLAS_CORETYPE``). OpenBLAS reads the variable once, when numpy is first
    imported: ``import t2s`` pins it for everything t2s starts (its workers inherit it), while a
    session that imported numpy before t2s keeps its own kernels, which the provenance records."""
    if platform.machine() in ("x86_64", "AMD64") and _cpu_flags() >= _NEEDS:
        os.environ.setdefault("OPENBLAS_CORETYPE", PINNED_KERNELS)


@lru_cache(maxsize=1)
def blas_kernels() -> str | None:
    """The kernel set numpy's OpenBLAS runs (e.g. "Haswell"), None if it cannot be read; fixed
    once numpy has loaded it, hence read once."""
    import numpy  # noqa: F401  (loads the BLAS library threadpoolctl inspects)
    from threadpoolctl import threadpool_info

    return next((lib.get("architecture") for lib in threadpool_info() if lib.get("internal_api") == "openblas"),
                None)
