"""The vehicle-type mix: realistic sizes per class, sampled into SUMO vehicle types.

Labels follow the V2X-Sim files of the V2X-Sim export (docs/datasets.md): ``1`` four-wheeled vehicles (cars, vans,
trucks, buses), ``2`` other road users (here motorcycles).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["DEFAULT_MIX", "LABEL_OTHER", "LABEL_VEHICLE", "VehicleClass", "VehicleType",
           "sample_vehicle_types"]

LABEL_VEHICLE = 1
"""Ground-truth class of cars, vans, trucks and buses."""
LABEL_OTHER = 2
"""Ground-truth class of two-wheelers."""


@dataclass(frozen=True)
class VehicleClass:
    """A kind of vehicle and its size distribution.

    Attributes:
        name: type name prefix (``"car_sedan"``...).
        sumo_vclass: SUMO vehicle class (lane permissions, defaults), e.g. ``"passenger"``.
        label: ground-truth class (:data:`LABEL_VEHICLE` or :data:`LABEL_OTHER`).
        length_m, width_m, height_m: ``(mean, standard deviation)`` of the size (m).
        share: relative frequency in the traffic mix.
        max_speed_mps: top speed (m/s).
        connected: whether vehicles of this class may be chosen as connected agents.
    """

    name: str
    sumo_vclass: str
    label: int
    length_m: tuple[float, float]
    width_m: tuple[float, float]
    height_m: tuple[float, float]
    share: float
    max_speed_mps: float = 50.0
    connected: bool = False


DEFAULT_MIX: tuple[VehicleClass, ...] = (
    VehicleClass("car_compact", "passenger", LABEL_VEHICLE, (4.05, 0.20), (1.76, 0.05),
                 (1.48, 0.05), 0.28, connected=True),
    VehicleClass("car_sedan", "passenger", LABEL_VEHICLE, (4.75, 0.20), (1.84, 0.05),
                 (1.45, 0.04), 0.28, connected=True),
    VehicleClass("car_suv", "passenger", LABEL_VEHICLE, (4.80, 0.20), (1.95, 0.05),
                 (1.75, 0.07), 0.18, connected=True),
    VehicleClass("van", "delivery", LABEL_VEHICLE, (5.40, 0.35), (2.02, 0.06), (2.20, 0.20),
                 0.09, max_speed_mps=38.0),
    VehicleClass("truck", "truck", LABEL_VEHICLE, (8.50, 1.00), (2.50, 0.05), (3.40, 0.20),
                 0.05, max_speed_mps=25.0),
    VehicleClass("semitrailer", "trailer", LABEL_VEHICLE, (16.50, 0.40), (2.55, 0.03),
                 (4.00, 0.05), 0.02, max_speed_mps=25.0),
    VehicleClass("bus", "bus", LABEL_VEHICLE, (12.00, 0.30), (2.55, 0.03), (3.10, 0.10), 0.04,
                 max_speed_mps=22.0),
    VehicleClass("motorcycle", "motorcycle", LABEL_OTHER, (2.10, 0.12), (0.80, 0.05),
                 (1.40, 0.05), 0.06, max_speed_mps=45.0),
)
"""Urban traffic: about three cars in four, some vans, trucks, buses and motorcycles."""


@dataclass(frozen=True)
class VehicleType:
    """One sampled SUMO vehicle type: a class with fixed sizes (m)."""

    type_id: str
    vehicle_class: VehicleClass
    length_m: float
    width_m: float
    height_m: float


def sample_vehicle_types(
    rng: np.random.Generator, mix: tuple[VehicleClass, ...] = DEFAULT_MIX,
    variants_per_class: int = 3,
) -> tuple[list[VehicleType], np.ndarray]:
    """Draw ``variants_per_class`` size variants of each class (one SUMO type each).

    Returns:
        ``(types, probabilities)``: the types and ``(T,)`` probabilities to draw a vehicle of
        each (class share split evenly over its variants, normalised).
    """
    if variants_per_class < 1:
        raise ValueError(f"variants_per_class: expected >= 1, got {variants_per_class}")
    types: list[VehicleType] = []
    weights: list[float] = []
    for cls in mix:
        for k in range(variants_per_class):
            size = [max(0.3, rng.normal(mean, std)) for mean, std in
                    (cls.length_m, cls.width_m, cls.height_m)]
            types.append(VehicleType(f"{cls.name}_{k}", cls, *size))
            weights.append(cls.share / variants_per_class)
    p = np.asarray(weights, dtype=np.float64)
    if not np.all(np.isfinite(p)) or p.sum() <= 0:
        raise ValueError("mix: expected positive class shares")
    return types, p / p.sum()
