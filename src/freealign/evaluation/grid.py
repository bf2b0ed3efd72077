"""The sensor grid: named simulator detector models that the trust benchmarks run on.

A full factorial over the axes below would have hundreds of cells, so the grid is a base cell,
one-at-a-time variations of it along each axis, and a few hard cells that combine the worst
values. Every cell names what it changes; the base is a 360 deg lidar detector out to 60 m.

* centre noise (m): base 0.10; 0.05, 0.08, 0.2, 0.3, 0.4 (``centre-*``);
* yaw noise (deg): base 2; 1, 4, 6 (``yaw-*``);
* heading flips by pi: base 5 %; 0, 10 %, 20 % (``flips-*``);
* false positives per frame: base 1; 0, 3 (``fp-*``);
* range-dependent misses: base, the recall halves at 45 m; none, halves at 30 m
  (``range-misses-*``);
* occlusion: base on; off (``occlusion-off``);
* agents: base every ordered pair (vehicles and the roadside unit); vehicle pairs only, the
  pairs with the roadside unit (``agents-*``);
* hard cells: 0.4 m + 6 deg + 20 % flips + 3 false positives (every pair, and the roadside
  unit's pairs), and 0.2 m + 4 deg + 10 % + 3 false positives + misses halving at 30 m.

The centre noise is :attr:`~freealign.sim.sensor.SensorModel.centre_noise_m`, the per-axis
standard deviation at distance 0; in every cell it grows by half at 40 m
(``noise_growth_range_m`` 80 m). The yaw noise is the Laplace scale of the heading error. The
roadside unit (mounted 5-7 m high by :data:`freealign.evaluation.splits.SIM_CONFIG`) carries
the same detector as the vehicles; mounted high, it sees over cars.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace
from typing import Any, Literal

from freealign.sim.sensor import SensorModel

__all__ = ["AGENT_PAIRS", "BASE_CELL", "BASE_SENSOR", "GRID", "GridCell", "grid_cells"]

AgentPairs = Literal["all", "vehicles", "rsu"]

AGENT_PAIRS: tuple[str, ...] = ("all", "vehicles", "rsu")
"""Which ordered agent pairs a cell keeps: every pair, vehicle-vehicle pairs only, or the pairs
with the roadside unit on one side."""

BASE_SENSOR = SensorModel(
    range_m=60.0, bev_limits_m=None, fov_deg=360.0, recall_max=0.95,
    recall_half_range_m=45.0, recall_falloff_m=8.0, occlusion=True,
    centre_noise_m=0.10, noise_growth_range_m=80.0, heading_noise_deg=2.0,
    flip_probability=0.05, false_positives_per_frame=1.0, score_logit_slope_per_m=0.04)
"""The detector of the base cell (see the module docstring)."""


@dataclass(frozen=True)
class GridCell:
    """One cell of the sensor grid.

    Attributes:
        name: the cell's name (what it varies and to what).
        changes: the :class:`~freealign.sim.sensor.SensorModel` fields this cell sets away
            from :data:`BASE_SENSOR` (field name -> value).
        agents: which ordered agent pairs it keeps (one of :data:`AGENT_PAIRS`).
    """

    name: str
    changes: dict[str, Any] = field(default_factory=dict)
    agents: AgentPairs = "all"

    def __post_init__(self) -> None:
        if not self.name:
            raise ValueError("name: expected a non-empty cell name")
        known = {f.name for f in fields(SensorModel)}
        unknown = sorted(set(self.changes) - known)
        if unknown:
            raise ValueError(f"changes: unknown SensorModel fields {unknown}")
        if self.agents not in AGENT_PAIRS:
            raise ValueError(f"agents: expected one of {AGENT_PAIRS}, got {self.agents!r}")

    @property
    def sensor(self) -> SensorModel:
        """The cell's detector model, for vehicles and the roadside unit alike."""
        return replace(BASE_SENSOR, **self.changes)


BASE_CELL = GridCell("base")

_HARD = {"centre_noise_m": 0.4, "heading_noise_deg": 6.0, "flip_probability": 0.2,
         "false_positives_per_frame": 3.0}

GRID: tuple[GridCell, ...] = (
    BASE_CELL,
    GridCell("centre-0.05m", {"centre_noise_m": 0.05}),
    GridCell("centre-0.08m", {"centre_noise_m": 0.08}),
    GridCell("centre-0.2m", {"centre_noise_m": 0.2}),
    GridCell("centre-0.3m", {"centre_noise_m": 0.3}),
    GridCell("centre-0.4m", {"centre_noise_m": 0.4}),
    GridCell("yaw-1deg", {"heading_noise_deg": 1.0}),
    GridCell("yaw-4deg", {"heading_noise_deg": 4.0}),
    GridCell("yaw-6deg", {"heading_noise_deg": 6.0}),
    GridCell("flips-0pct", {"flip_probability": 0.0}),
    GridCell("flips-10pct", {"flip_probability": 0.1}),
    GridCell("flips-20pct", {"flip_probability": 0.2}),
    GridCell("fp-0", {"false_positives_per_frame": 0.0}),
    GridCell("fp-3", {"false_positives_per_frame": 3.0}),
    GridCell("range-misses-off", {"recall_half_range_m": None}),
    GridCell("range-misses-30m", {"recall_half_range_m": 30.0}),
    GridCell("occlusion-off", {"occlusion": False}),
    GridCell("agents-vehicles", agents="vehicles"),
    GridCell("agents-rsu", agents="rsu"),
    GridCell("hard-0.4m-6deg-20pct-3fp", dict(_HARD)),
    GridCell("hard-0.2m-4deg-10pct-3fp-30m", {
        "centre_noise_m": 0.2, "heading_noise_deg": 4.0, "flip_probability": 0.1,
        "false_positives_per_frame": 3.0, "recall_half_range_m": 30.0}),
    GridCell("hard-0.4m-6deg-20pct-3fp-rsu", dict(_HARD), agents="rsu"),
)
"""Every cell, base first (see the module docstring)."""


def grid_cells(names: list[str] | tuple[str, ...] | None = None) -> tuple[GridCell, ...]:
    """The cells of :data:`GRID` called ``names`` (in that order); None: all of them.

    Raises:
        ValueError: an unknown cell name.
    """
    if names is None:
        return GRID
    by_name = {c.name: c for c in GRID}
    unknown = [n for n in names if n not in by_name]
    if unknown:
        raise ValueError(f"names: unknown grid cells {unknown}; expected some of "
                         f"{list(by_name)}")
    return tuple(by_name[n] for n in names)
