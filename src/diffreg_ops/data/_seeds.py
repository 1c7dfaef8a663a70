"""Deterministic random streams for the synthetic data, keyed by tuples of integers.

Every random choice of the generator (a scene's layout, a camera path, a pair's frames, a
frame's sensor noise) draws from its own stream, keyed by the seeds it depends on and a
constant that names the use, so the same seeds give the same data bit for bit and one
stream's length never shifts another's values.
"""

from __future__ import annotations

import numpy as np

__all__ = ["scene_seed", "seed_rng"]


def seed_rng(*keys: int) -> np.random.Generator:
    """A generator seeded by ``keys`` (each taken modulo ``2**32``)."""
    return np.random.default_rng(np.random.SeedSequence([int(k) & 0xFFFFFFFF for k in keys]))


def scene_seed(seed: int, index: int) -> int:
    """The seed of scene ``index`` of a dataset or stream with seed ``seed``."""
    return int(np.random.SeedSequence([int(seed) & 0xFFFFFFFF, index, 0x5EED]).generate_state(1)[0])
