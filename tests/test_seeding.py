"""Named random streams: one table, no two streams alike, a dataset's seeds as its files record them."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from t2s.envs.rollout import eval_seed
from t2s.seeding import RUN_STREAMS, demo_attempt_seed, stream_seed


def test_every_stream_draws_its_own_seeds_at_every_position():
    seeds = {(name, seed, k): stream_seed(seed, name, k)
             for name in RUN_STREAMS for seed in range(3) for k in range(20)}
    assert len(set(seeds.values())) == len(seeds)
    assert stream_seed(4, "train.batches", 2) == stream_seed(4, "train.batches", 2)  # positional, not stateful


def test_evaluation_episodes_are_never_the_placements_demos_start_from():
    evaluation = {eval_seed(s, t, i) for s, t, i in itertools.product(range(3), range(10), range(50))}
    demos = {demo_attempt_seed(s, t, i) for s, t, i in itertools.product(range(3), range(10), range(50))}
    assert not evaluation & demos and len(evaluation) == 3 * 10 * 50


def test_a_datasets_placement_seeds_are_the_plain_triple_its_files_record():
    """Datasets made before the streams were named must regenerate identically."""
    assert demo_attempt_seed(0, 8, 3) == int(np.random.SeedSequence([0, 8, 3]).generate_state(1)[0])


def test_an_unknown_stream_is_an_error_naming_the_table():
    with pytest.raises(ValueError, match="unknown random stream 'train.batch'.*train.batches"):
        stream_seed(0, "train.batch", 1)
