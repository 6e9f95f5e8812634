"""Seeds derived from (run seed, position, …), never from how many draws came before.

A stream is a named tuple of integers hashed by NumPy's ``SeedSequence``, so a resumed
run, a run cut into pieces and a one-task ``t2s train`` draw exactly what the
uninterrupted run draws at the same place.
"""

from __future__ import annotations

import numpy as np


def derived_seed(*parts: int) -> int:
    return int(np.random.SeedSequence(list(parts)).generate_state(1)[0])


def task_torch_seed(seed: int, k: int) -> int:
    """torch's global seed while task k (position k of the run) trains: dropout, input noise."""
    return derived_seed(seed, k)


def task_batch_rng(seed: int, k: int) -> np.random.Generator:
    """The order of task k's batches."""
    return np.random.default_rng(derived_seed(seed, k, 1))
