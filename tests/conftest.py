"""Shared fixtures. The planted-scene generator itself lives in ``freealign.evaluation.planted``."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from freealign.evaluation.planted import ScenePair, make_pair


@pytest.fixture
def rng() -> np.random.Generator:
    """A seeded generator, fresh for every test."""
    return np.random.default_rng(20240517)


@pytest.fixture
def planted_pair(rng: np.random.Generator) -> ScenePair:
    """Noise-free pair: 8 common objects, 3 ego-only, 3 collaborator-only."""
    return make_pair(8, 3, 3, 0.0, rng)


@pytest.fixture
def noisy_planted_pair(rng: np.random.Generator) -> ScenePair:
    """Pair with 0.1 m centre noise: 10 common objects, 4 ego-only, 4 collaborator-only."""
    return make_pair(10, 4, 4, 0.1, rng)


@pytest.fixture
def hide_modules(monkeypatch: pytest.MonkeyPatch):
    """``hide_modules("libsumo", ...)``: those packages look uninstalled for the rest of the
    test (``import`` raises ``ModuleNotFoundError``, ``importlib.util.find_spec`` finds
    nothing), as in a core-only install."""

    def hide(*modules: str) -> None:
        for module in modules:
            monkeypatch.setitem(sys.modules, module, None)

    return hide
