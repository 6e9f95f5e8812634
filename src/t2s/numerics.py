"""One floating-point path for the simulator on every x86 processor with AVX2.

robosuite's arm controller does its arithmetic in numpy at every step, and a last-bit
difference there carries a rollout into another trajectory within a few hundred steps. Two
parts of numpy pick their code by the processor they run on:

- its OpenBLAS picks a kernel set (Zen, SkylakeX, Haswell, ...) for the controller's linear
  algebra: forcing other kernels on one machine moves a rollout from its first step;
- its own ufuncs (sin, exp, power, ...) dispatch to AVX-512 code where the processor has it,
  which rounds differently from their AVX2 code: on an AVX-512 AMD EPYC (Zen 5) machine the
  libero_goal DART demos came out different from those two earlier AVX2-only machines had
  made, and identical, content hash for content hash, once that dispatch was turned off.

So ``import t2s`` asks for OpenBLAS's Haswell kernels (its own choice on AMD Zen, and runnable
on every AVX2 processor) and for numpy's dispatch up to AVX2, unless the user has chosen
(``OPENBLAS_CORETYPE``, ``NPY_DISABLE_CPU_FEATURES``). Both are read once, when numpy is
first imported, so a session that imported numpy before t2s keeps its own paths; provenance
records what ran (docs/protocol.md, "Across processors").
"""

from __future__ import annotations

import os
import platform
from functools import cache, lru_cache
from pathlib import Path

PINNED_KERNELS = "Haswell"
_NEEDS = {"avx2", "fma"}
# numpy 1.26's AVX-512 dispatch targets (numpy warns about a name its build does not dispatch,
# so the list follows the pinned numpy; disabling one the processor lacks is a no-op)
AVX512_TARGETS = ("AVX512F", "AVX512CD", "AVX512_KNL", "AVX512_KNM", "AVX512_SKX", "AVX512_CLX",
                  "AVX512_CNL", "AVX512_ICL")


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


def pin_kernels() -> None:
    """Pin OpenBLAS's kernels and numpy's ufunc dispatch where the processor runs the pinned
    path and the user has not chosen another; ``import t2s`` calls it, so everything t2s
    starts (its workers inherit the environment) takes the same path."""
    if platform.machine() in ("x86_64", "AMD64") and _cpu_flags() >= _NEEDS:
        os.environ.setdefault("OPENBLAS_CORETYPE", PINNED_KERNELS)
        os.environ.setdefault("NPY_DISABLE_CPU_FEATURES", " ".join(AVX512_TARGETS))


@lru_cache(maxsize=1)
def blas_kernels() -> str | None:
    """The kernel set numpy's OpenBLAS runs (e.g. "Haswell"), None if it cannot be read; fixed
    once numpy has loaded it, hence read once."""
    import numpy  # noqa: F401  (loads the BLAS library threadpoolctl inspects)
    from threadpoolctl import threadpool_info

    return next((lib.get("architecture") for lib in threadpool_info() if lib.get("internal_api") == "openblas"),
                None)


@lru_cache(maxsize=1)
def numpy_simd() -> str | None:
    """The highest target numpy's ufuncs dispatch to here (e.g. "AVX2"), None if it cannot be
    read; fixed when numpy loads."""
    try:
        from numpy.core._multiarray_umath import __cpu_dispatch__, __cpu_features__
    except ImportError:
        return None
    enabled = [target for target in __cpu_dispatch__ if __cpu_features__.get(target)]
    return enabled[-1] if enabled else "baseline"
