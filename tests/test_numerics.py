"""The simulator's numpy kernels (OpenBLAS's kernel set, numpy's own ufunc dispatch): pinned by
``import t2s`` where the processor runs them, a user's choice kept, and what ran recorded with
every result."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from t2s.numerics import _NEEDS, AVX512_TARGETS, PINNED_KERNELS, _cpu_flags
from t2s.provenance import versions

BLAS = "import t2s, numpy; from t2s.numerics import blas_kernels; print(blas_kernels())"
SIMD = "import t2s, numpy; from t2s.numerics import numpy_simd; print(numpy_simd())"
RECORDED = "import t2s; from t2s.provenance import versions; v = versions(); print(v['blas_kernels'], v['numpy_simd'])"
USERS_CHOICE = {"OPENBLAS_CORETYPE": "Prescott",
                "NPY_DISABLE_CPU_FEATURES": " ".join(("FMA3", "AVX2", *AVX512_TARGETS))}
needs_avx2 = pytest.mark.skipif(not _cpu_flags() >= _NEEDS, reason="the pinned kernels need AVX2 and FMA")


def _in_a_fresh_process(probe: str, **env: str) -> str:
    clean = {k: v for k, v in os.environ.items() if k not in USERS_CHOICE}
    done = subprocess.run([sys.executable, "-W", "error::ImportWarning", "-c", probe], env={**clean, **env},
                          capture_output=True, text=True, timeout=120, check=True)
    return done.stdout.strip()


@needs_avx2
def test_importing_t2s_first_pins_the_blas_kernels_and_a_users_choice_is_kept():
    assert _in_a_fresh_process(BLAS) == PINNED_KERNELS
    assert _in_a_fresh_process(BLAS, OPENBLAS_CORETYPE="Prescott") == "Prescott"


@needs_avx2
def test_importing_t2s_first_caps_numpys_dispatch_at_avx2_and_a_users_choice_is_kept():
    # AVX2 on every AVX2 processor, AVX-512 or not; numpy would warn (an error here) at a name it does not know
    assert _in_a_fresh_process(SIMD) == "AVX2"
    assert _in_a_fresh_process(SIMD, NPY_DISABLE_CPU_FEATURES=USERS_CHOICE["NPY_DISABLE_CPU_FEATURES"]) == "F16C"


@needs_avx2
def test_every_result_records_the_processor_and_the_kernels_it_ran():
    assert versions()["cpu"]
    assert _in_a_fresh_process(RECORDED, **USERS_CHOICE) == "Prescott F16C"  # what ran, not the pin


# libero_goal 7's DART demo 30 (dataset seed 0, attempt 30) as the project's demos hold it:
# made on two AVX2-only processors and, with the pin, on an AVX-512 one; with numpy's AVX-512
# dispatch its recorded rotation actions differ from these in the last bit (1e-15).
GOLDEN_ATTEMPT = ("libero_goal", 7, 30, "753c10c013f51dc0208f5d22cb6c0dfbde68d1962f678733efda7336cf4b27e3")


@needs_avx2
def test_an_expert_demo_is_bit_identical_to_the_one_every_earlier_processor_made():
    import hashlib

    import numpy as np

    from t2s.envs import make_env
    from t2s.envs.experts import rollout_expert
    from t2s.seeding import demo_attempt_seed

    suite, task, attempt, expected = GOLDEN_ATTEMPT
    with make_env(suite, task, cameras=False, render_profile="fast", robot_init_noise=0.02) as env:
        episode = rollout_expert(env, seed=demo_attempt_seed(0, task, attempt), action_noise=0.1)
    digest = hashlib.sha256()
    for array in (episode.states, episode.actions):
        digest.update(np.ascontiguousarray(array, dtype=np.float64).data)
    assert episode.success and len(episode.actions) == 73
    assert digest.hexdigest() == expected, "the simulator's arithmetic took another path on this processor"
