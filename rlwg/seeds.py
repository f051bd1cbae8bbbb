"""The seed mixers: integers (and a regime name) in, one seed of a random stream out.

Each keys one family of noise streams, with its own formula:

- :func:`mix_seed` (splitmix64 rounds over any number of integers): ``GRPOModule``'s streams
  (:class:`Stream`),
  ``(seed, stream, step, context index)`` for the rollout seeds of a context (training, validation, the
  held-out table) and ``(seed, stream, iteration, rank)`` for the draw of the trained steps and the
  null-control advantages.
- :func:`rollout_seed` (numpy's ``SeedSequence``): the sampler's per-rollout generators,
  ``(seed, stream, rollout index)`` inside :func:`rlwg.diffusion.rollout`.
- :func:`sequence_seed` (a linear mix with the regime's CRC32): the run seed of one evaluation
  sequence in ``python -m rlwg.evaluate``, shared by every method (common random numbers).

They stay three formulas on purpose: each fixes every noise stream of its users, so replacing one by
another (or merging them) changes every sample, rollout and table made with it.
"""

from __future__ import annotations

import zlib
from enum import IntEnum

import numpy as np


class Stream(IntEnum):
    """The named noise streams of ``GRPOModule`` (the second integer of :func:`mix_seed`). The values are
    fixed: renumbering one changes every rollout, trained step or null control drawn from it. Benchmarks
    draw integers above these (e.g. 7, 10-18) for noise that training never sees."""

    TRAINING = 0  # the rollouts trained on, per (noise iteration, context)
    TRAINED_STEPS = 1  # the random subset of sampler steps trained, per (iteration, rank)
    VALIDATION = 2  # the validation loop's rollouts, per context
    HELDOUT = 3  # the held-out tables' rollouts, per context
    NULL_ADVANTAGES = 4  # the null control's advantages, per (iteration, rank)


def mix_seed(*parts: int) -> int:
    """A 63-bit seed from integers (splitmix64 rounds), stable across runs and processes."""
    x = 0x9E3779B97F4A7C15
    for p in parts:
        x = (x ^ (int(p) & 0xFFFFFFFFFFFFFFFF)) * 0xBF58476D1CE4E5B9 & 0xFFFFFFFFFFFFFFFF
        x ^= x >> 31
    return x & 0x7FFFFFFFFFFFFFFF


def rollout_seed(seed: int, stream: int, index: int) -> int:
    """A 63-bit seed of ``(seed, stream, index)`` through numpy's ``SeedSequence``."""
    return int(np.random.SeedSequence([seed, stream, index]).generate_state(1, np.uint64)[0] >> 1)


def sequence_seed(seed: int, regime: str, index: int) -> int:
    """A 63-bit seed of (run seed, regime, sequence index), stable across Python processes."""
    return (seed * 1_000_003 + zlib.crc32(regime.encode()) * 7_919 + index) % (2**63 - 1)
