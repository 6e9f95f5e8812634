"""Every random stream of t2s, by name: seeds derived from (base seed, stream, position…).

A seed never depends on how many draws came before, so a resumed run, a run cut into
pieces and a one-task ``t2s train`` draw exactly what the uninterrupted run draws at the
same place. Each stream is hashed with its own name (NumPy's ``SeedSequence`` over
[base, a 32-bit code of the name, *position]), so no two streams share a seed by an
accident of arithmetic, and adding a stream changes none of the others.

Run streams (base: the run seed, ``--seed``):

=========================  ==========================================  ==================
stream                     draws                                       position
=========================  ==========================================  ==================
``train.torch``            torch's global RNG while a stage trains     stage
                           (dropout, input noise)
``train.batches``          the order of a stage's batches              stage
``eval.episode``           an evaluation episode's env reset seed      suite task id,
                           (the same in every row)                     init state
``eval.sampling``          one evaluation's sampling head              after task, epoch
                                                                       code, task
``eval.episode_sampling``  one episode's sampling stream (base: that   episode reset seed
                           evaluation's ``eval.sampling`` seed)
``er.memory``              ER's random memory (``memory=random``)      task
``er.replay``              ER's replay batches                         task
``ewc.fisher``             EWC's Fisher pass: window order; torch's    task
                           RNG in it
``packnet.retrain``        PackNet's retraining batches                task
``run.order``              ``--order shuffle`` (base: ``--order-seed``)
``policy.pool``            a T2S layer's untrained values: its pool's  layer, in order of
                           initial tokens, the language projection,    construction
                           the task-id embeddings
=========================  ==========================================  ==================

Dataset streams (base: the dataset seed, ``--data-seed``) are part of a demo file's
identity — every demo records the seed it was placed with — so they keep the plain
(seed, task, attempt) form the datasets and the expert benchmarks were made with:
:func:`demo_attempt_seed`, :func:`placement_retry_seed`, :func:`action_noise_rng`.
"""

from __future__ import annotations

import hashlib

import numpy as np

RUN_STREAMS = (
    "train.torch", "train.batches", "eval.episode", "eval.sampling", "eval.episode_sampling",
    "er.memory", "er.replay", "ewc.fisher", "packnet.retrain", "run.order", "policy.pool",
)
#: The second word of the DART noise generator's seed (apart from the placement's).
_ACTION_NOISE_WORD = 0xDA27


def derived_seed(*parts: int) -> int:
    """A 32-bit seed from integers (NumPy's ``SeedSequence``)."""
    return int(np.random.SeedSequence(list(parts)).generate_state(1)[0])


def _code(stream: str) -> int:
    if stream not in RUN_STREAMS:
        raise ValueError(f"unknown random stream {stream!r}; the streams are {RUN_STREAMS} (t2s.seeding)")
    return int.from_bytes(hashlib.sha256(stream.encode()).digest()[:4], "little")


def stream_seed(seed: int, stream: str, *position: int) -> int:
    """The seed of ``stream`` at ``position`` for base seed ``seed``."""
    return derived_seed(seed, _code(stream), *position)


def stream_rng(seed: int, stream: str, *position: int) -> np.random.Generator:
    return np.random.default_rng(stream_seed(seed, stream, *position))


def demo_attempt_seed(seed: int, task_id: int, attempt: int) -> int:
    """The placement seed of a dataset's attempt ``attempt`` at task ``task_id`` (also the expert
    benchmark's episode seed, so it measures the very placements the demos start from)."""
    return derived_seed(seed, task_id, attempt)


def placement_retry_seed(seed: int, attempt: int) -> int:
    """The placement tried after ``attempt`` broken ones from an episode seeded ``seed``."""
    return derived_seed(seed, attempt)


def action_noise_rng(seed: int) -> np.random.Generator:
    """DART's action noise of the episode placed with ``seed``."""
    return np.random.default_rng([seed, _ACTION_NOISE_WORD])
