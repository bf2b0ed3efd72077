"""Clocks and timing: per-agent clock offsets, capture asynchrony, message latency.

Times are seconds. For agent ``a`` in frame ``f`` of a scene:

* the frame's true time is ``t_f = t_0 + f / frame_rate_hz``;
* the agent's sensor captures at the true time ``c_a = t_f + delta_a``, where ``delta`` is 0 for
  the reference agent (the roadside unit where there is one, else the ego) and, for every other
  agent, drawn per frame from ``capture_offset_mean_s + U(-w, w)`` with
  ``w = capture_offset_half_width_s`` (residual asynchrony of unsynchronised sensors);
* the agent stamps its data with its own clock: ``timestamp_a = c_a + offset_a``, with
  ``offset_a ~ N(0, clock_offset_std_s)`` drawn once per agent and scene (the reference agent
  too);
* its message reaches the others ``latency_a`` seconds after capture, drawn per frame from
  ``latency_mean_s + U(-latency_jitter_s, latency_jitter_s)``, clipped at 0.

DAIR-V2X-C's residual asynchrony (vehicle minus infrastructure lidar timestamp over 6,606
samples: mean -0.4 ms, std 17.5 ms, range -30..30 ms, percentiles 1/5/25/50/75/95/99 =
-29.6/-27.4/-16/-0.4/14.6/26.9/29.4 ms; docs/datasets.md) is a uniform distribution:
U(-30, 30) ms has std 17.3 ms and percentiles -29.4/-27/-15/0/15/27/29.4 ms. The ``dair``
preset uses mean -0.4 ms and half width 30 ms.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from freealign._validation import check_nonnegative

__all__ = ["ClockConfig", "capture_offsets_s", "clock_offsets_s", "latencies_s"]


@dataclass(frozen=True, kw_only=True)
class ClockConfig:
    """Timing of one scene (all in seconds; see the module docstring)."""

    clock_offset_std_s: float = 0.0
    capture_offset_mean_s: float = 0.0
    capture_offset_half_width_s: float = 0.0
    latency_mean_s: float = 0.05
    latency_jitter_s: float = 0.02

    def __post_init__(self) -> None:
        for name in ("clock_offset_std_s", "capture_offset_half_width_s", "latency_mean_s",
                     "latency_jitter_s"):
            check_nonnegative(name, getattr(self, name))
        if not np.isfinite(self.capture_offset_mean_s):
            raise ValueError(f"capture_offset_mean_s: expected a finite number (s), got "
                             f"{self.capture_offset_mean_s!r}")


def clock_offsets_s(agent_ids: list[str], config: ClockConfig,
                    rng: np.random.Generator) -> dict[str, float]:
    """Per-agent clock offsets (s) for one scene: own clock minus true time."""
    values = rng.normal(0.0, 1.0, len(agent_ids)) * config.clock_offset_std_s
    return {a: float(v) for a, v in zip(agent_ids, values, strict=True)}


def capture_offsets_s(agent_ids: list[str], reference_id: str, config: ClockConfig,
                      rng: np.random.Generator) -> dict[str, float]:
    """Per-agent capture offsets (s) of one frame, relative to the frame's true time; the
    reference agent captures at the frame time exactly."""
    draws = rng.uniform(-1.0, 1.0, len(agent_ids)) * config.capture_offset_half_width_s
    return {a: 0.0 if a == reference_id else float(config.capture_offset_mean_s + d)
            for a, d in zip(agent_ids, draws, strict=True)}


def latencies_s(agent_ids: list[str], config: ClockConfig,
                rng: np.random.Generator) -> dict[str, float]:
    """Per-agent message latencies (s) of one frame, >= 0."""
    draws = rng.uniform(-1.0, 1.0, len(agent_ids)) * config.latency_jitter_s
    return {a: float(max(0.0, config.latency_mean_s + d))
            for a, d in zip(agent_ids, draws, strict=True)}
