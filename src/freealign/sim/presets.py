"""Scene configurations and the presets mirroring the paper's datasets.

* ``opv2v``: 2-5 connected vehicles in urban traffic (and now and then the A10 motorway),
  10 Hz, communication range 70 m, detector and evaluation range x in [-140, 140] m,
  y in [-40, 40] m (OPV2V's), noise growing with distance.
* ``dair``: one vehicle and one roadside unit at an intersection, 10 Hz, communication range
  100 m, x in [-100, 100] m, y in [-40, 40] m; detections noisier than V2X-Sim's; the
  roadside lidar looks at the intersection over 120 deg; residual asynchrony of DAIR-V2X-C
  (see :mod:`freealign.sim.clock`).
* ``v2xsim``: a roadside unit plus 2-5 vehicles around an intersection, 5 Hz keyframes, the
  V2X-Sim detector of the V2X-Sim export (docs/datasets.md) (64 m x 64 m grid, its noise), parked-car rows.

Overrides: any field of :class:`SimConfig` by name, and fields of its nested configurations
with a double underscore (``vehicle_sensor__centre_noise_m=0.2``, ``gnss__pos_std_m=1.0``,
``attack__mode="offset"``). Each value must have the field's type (a number for a float
field, ``true`` / ``false`` for a flag, a list for a tuple, one of the names for a choice);
lists become tuples and integers floats where the field says so.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from dataclasses import dataclass, field, replace
from typing import Any

from freealign.sim.clock import ClockConfig
from freealign.sim.gnss import AttackConfig, GnssConfig
from freealign.sim.network import NETWORKS
from freealign.sim.parking import ParkingConfig
from freealign.sim.sensor import SensorModel
from freealign.sim.traffic import TrafficConfig

__all__ = ["PRESETS", "SimConfig", "make_config"]


@dataclass(frozen=True, kw_only=True)
class SimConfig:
    """Everything that defines a simulated data set (units in the names).

    Attributes:
        name: preset name.
        networks: road networks to draw each scene's from (see
            :data:`freealign.sim.network.NETWORKS`).
        network_weights: their relative probabilities (None: uniform).
        frame_rate_hz: frames per second.
        frames_per_scene: frames of one scene (one SUMO run).
        n_vehicle_agents: ``(min, max)`` connected vehicles per scene (inclusive).
        with_rsu: whether a roadside unit stands at the scene's intersection.
        prefer_signalised: draw the scene's intersection among those with traffic lights first.
        rsu_height_m: ``(min, max)`` mounting height (m) of the roadside unit.
        lidar_above_roof_m: a vehicle lidar's height above its roof (m).
        agent_radius_m: vehicles carrying agents start within this distance (m) of the
            intersection / roadside unit.
        group_radius_m: the other connected vehicles start within this distance (m) of the
            ego; None: of the intersection.
        comm_range_m: agents farther than this (m) from the ego are left out of a frame; None
            keeps every agent.
        gt_limits_m: ``(x_min, x_max, y_min, y_max)`` (m) of the ground truth kept per agent,
            in its own frame (every object inside, occluded or not).
        vehicle_sensor, rsu_sensor: detector models.
        traffic, parking, clock, gnss, attack: see their classes.
    """

    name: str
    networks: tuple[str, ...]
    network_weights: tuple[float, ...] | None = None
    frame_rate_hz: float = 10.0
    frames_per_scene: int = 100
    n_vehicle_agents: tuple[int, int] = (2, 5)
    with_rsu: bool = False
    prefer_signalised: bool = False
    rsu_height_m: tuple[float, float] = (5.0, 7.0)
    lidar_above_roof_m: float = 0.3
    agent_radius_m: float = 60.0
    group_radius_m: float | None = None
    comm_range_m: float | None = None
    gt_limits_m: tuple[float, float, float, float] = (-70.0, 70.0, -70.0, 70.0)
    vehicle_sensor: SensorModel = field(default_factory=SensorModel)
    rsu_sensor: SensorModel = field(default_factory=SensorModel)
    traffic: TrafficConfig = field(default_factory=TrafficConfig)
    parking: ParkingConfig = field(default_factory=ParkingConfig)
    clock: ClockConfig = field(default_factory=ClockConfig)
    gnss: GnssConfig = field(default_factory=GnssConfig)
    attack: AttackConfig = field(default_factory=AttackConfig)

    def __post_init__(self) -> None:
        unknown = [n for n in self.networks if n not in NETWORKS]
        if not self.networks or unknown:
            raise ValueError(f"networks: expected names from {list(NETWORKS)}, got "
                             f"{list(self.networks)}")
        if self.network_weights is not None and (
                len(self.network_weights) != len(self.networks)
                or min(self.network_weights) < 0 or sum(self.network_weights) <= 0):
            raise ValueError(f"network_weights: expected {len(self.networks)} weights >= 0 "
                             f"with a positive sum, got {self.network_weights}")
        if not self.frame_rate_hz > 0:
            raise ValueError(f"frame_rate_hz: expected > 0, got {self.frame_rate_hz}")
        step = self.traffic.step_length_s
        steps = 1.0 / (self.frame_rate_hz * step)
        if abs(steps - round(steps)) > 1e-6 or round(steps) < 1:
            raise ValueError(f"frame_rate_hz: the frame period must be a multiple of the SUMO "
                             f"step {step} s, got {self.frame_rate_hz} Hz")
        if self.frames_per_scene < 1:
            raise ValueError(f"frames_per_scene: expected >= 1, got {self.frames_per_scene}")
        lo, hi = self.n_vehicle_agents
        if not 1 <= lo <= hi:
            raise ValueError(f"n_vehicle_agents: expected 1 <= min <= max, got "
                             f"{self.n_vehicle_agents}")
        if self.rsu_height_m[0] > self.rsu_height_m[1] or self.rsu_height_m[0] <= 0:
            raise ValueError(f"rsu_height_m: expected 0 < min <= max, got {self.rsu_height_m}")
        x0, x1, y0, y1 = self.gt_limits_m
        if not (x0 < x1 and y0 < y1):
            raise ValueError(f"gt_limits_m: expected min < max, got {self.gt_limits_m}")

    @property
    def frame_period_s(self) -> float:
        return 1.0 / self.frame_rate_hz


_V2XSIM_SENSOR = SensorModel()

_OPV2V_SENSOR = SensorModel(
    range_m=140.0, bev_limits_m=(-140.0, 140.0, -40.0, 40.0), recall_half_range_m=85.0,
    recall_falloff_m=12.0, score_logit_slope_per_m=0.035)

_DAIR_VEHICLE = SensorModel(
    range_m=100.0, bev_limits_m=(-100.0, 100.0, -40.0, 40.0), recall_max=0.9,
    recall_half_range_m=70.0, recall_falloff_m=10.0, centre_noise_m=0.08,
    heading_noise_deg=2.5, flip_probability=0.03, size_noise_m=(0.25, 0.1, 0.08),
    false_positives_per_frame=3.0, score_logit_near=2.8, score_logit_slope_per_m=0.04)

_DAIR_RSU = replace(_DAIR_VEHICLE, fov_deg=120.0, bev_limits_m=(0.0, 100.0, -60.0, 60.0))

PRESETS: dict[str, SimConfig] = {
    "opv2v": SimConfig(
        name="opv2v", networks=("grid", "spider", "bs3d", "fkk_in", "A10KW"),
        network_weights=(3.0, 2.0, 3.0, 1.0, 1.0), frame_rate_hz=10.0, frames_per_scene=150,
        n_vehicle_agents=(2, 5), with_rsu=False, agent_radius_m=60.0, group_radius_m=60.0,
        comm_range_m=70.0, gt_limits_m=(-140.0, 140.0, -40.0, 40.0),
        vehicle_sensor=_OPV2V_SENSOR, rsu_sensor=_OPV2V_SENSOR,
        traffic=TrafficConfig(region_radius_m=400.0),
        parking=ParkingConfig(edge_fraction=0.25, occupancy=0.5)),
    "dair": SimConfig(
        name="dair", networks=("fkk_in", "fokr_bs_demo", "grid", "spider"),
        frame_rate_hz=10.0, frames_per_scene=100, n_vehicle_agents=(1, 1), with_rsu=True,
        prefer_signalised=True, agent_radius_m=50.0, comm_range_m=100.0,
        gt_limits_m=(-100.0, 100.0, -40.0, 40.0), vehicle_sensor=_DAIR_VEHICLE,
        rsu_sensor=_DAIR_RSU, traffic=TrafficConfig(vehicles_per_lane_km=16.0),
        parking=ParkingConfig(edge_fraction=0.4, occupancy=0.6),
        clock=ClockConfig(capture_offset_mean_s=-0.0004, capture_offset_half_width_s=0.030)),
    "v2xsim": SimConfig(
        name="v2xsim", networks=("grid", "spider", "bs3d", "fkk_in"), frame_rate_hz=5.0,
        frames_per_scene=100, n_vehicle_agents=(2, 5), with_rsu=True, prefer_signalised=True,
        agent_radius_m=35.0, comm_range_m=None, gt_limits_m=(-70.0, 70.0, -70.0, 70.0),
        rsu_height_m=(6.5, 7.5), vehicle_sensor=_V2XSIM_SENSOR, rsu_sensor=_V2XSIM_SENSOR,
        traffic=TrafficConfig(vehicles_per_lane_km=20.0),
        parking=ParkingConfig(edge_fraction=1.0, occupancy=0.85, junction_clearance_m=8.0)),
}
"""The presets by name (see the module docstring)."""


def _coerce(hint: Any, value: Any) -> Any:
    """``value`` with lists as tuples and integers as floats where ``hint`` says so."""
    origin = typing.get_origin(hint)
    if origin in (types.UnionType, typing.Union):
        for option in typing.get_args(hint):
            converted = _coerce(option, value)
            if _conforms(option, converted):
                return converted
        return value
    if origin is tuple and isinstance(value, (list, tuple)):
        args = typing.get_args(hint)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(args[0], v) for v in value)
        if len(args) == len(value):
            return tuple(_coerce(h, v) for h, v in zip(args, value, strict=True))
        return tuple(value)
    if hint is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    return value


def _conforms(hint: Any, value: Any) -> bool:
    """Whether ``value`` has the type ``hint`` (bools are not numbers)."""
    origin = typing.get_origin(hint)
    if origin in (types.UnionType, typing.Union):
        return any(_conforms(option, value) for option in typing.get_args(hint))
    if origin is typing.Literal:
        return any(type(value) is type(c) and value == c for c in typing.get_args(hint))
    if origin is tuple:
        args = typing.get_args(hint)
        if not isinstance(value, tuple):
            return False
        if len(args) == 2 and args[1] is Ellipsis:
            return all(_conforms(args[0], v) for v in value)
        return len(args) == len(value) and all(
            _conforms(h, v) for h, v in zip(args, value, strict=True))
    if hint is float:
        return isinstance(value, float)
    if hint is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if isinstance(hint, type):
        return isinstance(value, hint)
    return True


def _describe(hint: Any) -> str:
    if typing.get_origin(hint) is typing.Literal:
        return "one of " + ", ".join(repr(c) for c in typing.get_args(hint))
    if isinstance(hint, type) and typing.get_origin(hint) is None:
        return "None" if hint is type(None) else hint.__name__
    return str(hint).replace("typing.", "").replace("NoneType", "None")


def _apply(obj: Any, overrides: dict[str, Any], where: str) -> Any:
    names = {f.name for f in dataclasses.fields(obj)}
    hints = typing.get_type_hints(type(obj))
    direct: dict[str, Any] = {}
    nested: dict[str, dict[str, Any]] = {}
    for key, value in overrides.items():
        head, _, rest = key.partition("__")
        if head not in names:
            raise ValueError(f"{where}: unknown option {key!r}; expected one of {sorted(names)}")
        if rest:
            nested.setdefault(head, {})[rest] = value
        else:
            hint = hints[head]
            if dataclasses.is_dataclass(hint):
                raise ValueError(f"{where}: option {key!r} holds settings; set its fields "
                                 f"with {key}__FIELD=VALUE")
            converted = _coerce(hint, value)
            if not _conforms(hint, converted):
                raise ValueError(f"{where}: option {key!r}: expected {_describe(hint)}, got "
                                 f"{value!r}")
            direct[head] = converted
    for head, sub in nested.items():
        inner = direct.get(head, getattr(obj, head))
        if not dataclasses.is_dataclass(inner):
            raise ValueError(f"{where}: option {head!r} has no fields to set ({sorted(sub)})")
        direct[head] = _apply(inner, sub, f"{where}.{head}")
    try:
        return replace(obj, **direct)
    except TypeError as exc:
        raise ValueError(f"{where}: {exc}") from exc


def make_config(preset: str | SimConfig, **overrides: Any) -> SimConfig:
    """The configuration of ``preset`` (a name of :data:`PRESETS` or a :class:`SimConfig`) with
    ``overrides`` applied (``field=value``; nested ``field__subfield=value``).

    Raises:
        ValueError: unknown preset or option, or an invalid value.
    """
    if isinstance(preset, SimConfig):
        base = preset
    elif preset in PRESETS:
        base = PRESETS[preset]
    else:
        raise ValueError(f"preset: expected one of {sorted(PRESETS)}, got {preset!r}")
    return _apply(base, overrides, base.name) if overrides else base
