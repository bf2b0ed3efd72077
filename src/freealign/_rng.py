"""One helper to normalise the ``rng`` argument of every random function."""

from __future__ import annotations

import numpy as np


def as_generator(rng: int | np.random.Generator | None) -> np.random.Generator:
    """``rng`` as a ``numpy.random.Generator``: a seed, an existing generator, or fresh entropy."""
    if isinstance(rng, np.random.Generator):
        return rng
    if rng is None or isinstance(rng, (int, np.integer)):
        return np.random.default_rng(rng)
    raise ValueError(f"rng: expected int, numpy.random.Generator or None, got {type(rng).__name__}")
