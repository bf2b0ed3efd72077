"""Simulated collaborative-perception data with known truth, on the SUMO traffic simulator.

``generate(preset, n_frames=..., rng=...)`` yields :class:`freealign.datasets.Frame` objects:
per agent (connected vehicles, roadside units) the detections a calibrated detector model
reports in the agent's frame, the ground truth, and the true pose. ``simulate`` yields
:class:`SimFrame` with the timing (capture time, own-clock timestamp, latency) and the reported
GNSS pose of each agent as well. Presets: ``opv2v``, ``dair``, ``v2xsim``
(:mod:`freealign.sim.presets`).

SUMO is the ``sim`` extra (``pip install 'freealign[sim]'``). This package imports without it
(configurations, presets, records); a simulation checks for it when it starts
(:func:`require_simulator`).

Modules: ``network`` (road networks), ``roads`` (lanes, intersections), ``vehicles`` (type
mix), ``traffic`` (libsumo run), ``parking``, ``conversion`` (SUMO poses to boxes),
``occlusion``, ``sensor`` (detector model), ``agents``, ``clock``, ``gnss``, ``presets``,
``scene`` (one scene), ``worker`` (a scene in a fresh process), ``run`` (the public
generators), ``io`` (JSON Lines files).
"""

from freealign.sim.clock import ClockConfig
from freealign.sim.gnss import AttackConfig, GnssConfig
from freealign.sim.network import require_simulator
from freealign.sim.parking import ParkingConfig
from freealign.sim.presets import PRESETS, SimConfig, make_config
from freealign.sim.records import AgentTruth, SimFrame
from freealign.sim.run import generate, simulate
from freealign.sim.sensor import SensorModel
from freealign.sim.traffic import TrafficConfig

__all__ = [
    "PRESETS",
    "AgentTruth",
    "AttackConfig",
    "ClockConfig",
    "GnssConfig",
    "ParkingConfig",
    "SensorModel",
    "SimConfig",
    "SimFrame",
    "TrafficConfig",
    "generate",
    "make_config",
    "require_simulator",
    "simulate",
]
