"""The simulator's BLAS kernels: pinned by ``import t2s`` where the processor runs them, a user's
choice kept, and what ran recorded with every result."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from t2s.blas import _NEEDS, PINNED_KERNELS, _cpu_flags
from t2s.provenance import versions

PROBE = "import t2s, numpy; from t2s.blas import blas_kernels; print(blas_kernels())"
RECORDED = "import t2s; from t2s.provenance import versions; print(versions()['blas_kernels'])"


def _kernels_in_a_fresh_process(probe: str = PROBE, **env: str) -> str:
    clean = {k: v for k, v in os.environ.items() if k != "OPENBLAS_CORETYPE"}
    done = subprocess.run([sys.executable, "-c", probe], env={**clean, **env}, capture_output=True, text=True,
                          timeout=120, check=True)
    return done.stdout.strip()


@pytest.mark.skipif(not _cpu_flags() >= _NEEDS, reason="the pinned kernels need AVX2 and FMA")
def test_importing_t2s_first_pins_the_kernels_and_a_users_choice_is_kept():
    assert _kernels_in_a_fresh_process() == PINNED_KERNELS
    assert _kernels_in_a_fresh_process(OPENBLAS_CORETYPE="Prescott") == "Prescott"


def test_every_result_records_the_processor_and_the_kernels_it_ran():
    assert versions()["cpu"]
    assert _kernels_in_a_fresh_process(RECORDED, OPENBLAS_CORETYPE="Prescott") == "Prescott"  # what ran, not the pin
