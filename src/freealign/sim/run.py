"""``generate`` / ``simulate``: frames from a preset, scene after scene."""

from __future__ import annotations

import logging
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from freealign._rng import as_generator
from freealign._validation import check_count
from freealign.datasets import Frame
from freealign.sim.network import require_simulator
from freealign.sim.presets import SimConfig, make_config
from freealign.sim.records import SimFrame
from freealign.sim.scene import SceneSetupError
from freealign.sim.worker import run_scene_isolated

__all__ = ["MAX_SCENE_FAILURES", "generate", "simulate"]

log = logging.getLogger(__name__)

MAX_SCENE_FAILURES = 20
"""Consecutive scenes that fail to host their agents before :func:`simulate` gives up."""


def simulate(
    preset: str | SimConfig,
    *,
    n_frames: int,
    rng: int | np.random.Generator | None = None,
    **overrides: Any,
) -> Iterator[SimFrame]:
    """Yield ``n_frames`` simulated frames with their timing and GNSS truth.

    Scenes of ``frames_per_scene`` frames follow each other (scene ids 0, 1, ...; frame ids
    restart at 0 in each scene); each scene is a fresh SUMO run on a network drawn from the
    preset, in a fresh Python process of its own (:mod:`freealign.sim.worker`); every scene is
    simulated completely before its first frame is yielded.

    Args:
        preset: ``"opv2v"``, ``"dair"``, ``"v2xsim"`` or a :class:`SimConfig`.
        n_frames: number of frames (>= 0).
        rng: seed or generator; the same seed gives the same frames.
        **overrides: configuration fields (see :func:`freealign.sim.make_config`).

    Raises:
        ValueError: unknown preset or option, bad value, negative ``n_frames``.
        MissingExtraError: SUMO is not installed (``pip install 'freealign[sim]'``).
        RuntimeError: SUMO failed, or :data:`MAX_SCENE_FAILURES` scenes in a row could not
            place their agents.
    """
    check_count("n_frames", n_frames, 0)
    config = make_config(preset, **overrides)
    require_simulator("freealign.sim.simulate")
    gen = as_generator(rng)
    produced, scene, failures = 0, 0, 0
    with tempfile.TemporaryDirectory(prefix="freealign-sim-") as workdir:
        while produced < n_frames:
            scene_rng = gen.spawn(1)[0]
            wanted = min(config.frames_per_scene, int(n_frames) - produced)
            try:
                frames = run_scene_isolated(config, scene, wanted, scene_rng, Path(workdir))
            except SceneSetupError as exc:
                failures += 1
                log.warning("scene %d discarded (%s); drawing another", scene, exc)
                if failures >= MAX_SCENE_FAILURES:
                    raise RuntimeError(f"{failures} scenes in a row could not place their "
                                       f"agents: {exc}") from exc
                continue
            failures = 0
            yield from frames
            produced += len(frames)
            scene += 1


def generate(
    preset: str | SimConfig,
    *,
    n_frames: int,
    rng: int | np.random.Generator | None = None,
    **overrides: Any,
) -> Iterator[Frame]:
    """Yield ``n_frames`` :class:`freealign.datasets.Frame` of simulated detections.

    Each agent's ``boxes`` / ``scores`` / ``labels`` are its simulated detections in its own
    frame, ``gt_boxes`` / ``gt_labels`` every object within the preset's evaluation range,
    ``T_global_from_agent`` its true ``(4, 4)`` pose. See :func:`simulate` for the arguments
    and for the timing and GNSS truth.
    """
    for sim_frame in simulate(preset, n_frames=n_frames, rng=rng, **overrides):
        yield sim_frame.frame
