"""Integer class labels shared by the loaders.

The V2X-Sim export already uses ``1`` car and ``2`` other; the other loaders keep those two
meanings and add two finer classes where their datasets name them:

====  ==========  ============================================================================
id    name        from
====  ==========  ============================================================================
1     car         V2X-Sim class 1; every OPV2V / V2XSet vehicle; DAIR-V2X ``Car``, ``Van``,
                  ``Truck``, ``Bus`` (DAIR-V2X's own evaluation groups these four as "car");
                  nuScenes-format ``vehicle.*`` but bicycles and motorcycles
2     other       V2X-Sim class 2; DAIR-V2X ``TrafficCone``, ``*Ignore``, ``Unknown*`` and any
                  type not listed here; nuScenes-format categories not listed here
3     pedestrian  DAIR-V2X ``Pedestrian``; nuScenes-format ``human.pedestrian.*``
4     cyclist     DAIR-V2X ``Cyclist``, ``Tricyclist``, ``Motorcyclist``, ``Barrowlist``
                  (riders of two- and three-wheelers; DAIR-V2X's evaluation ignores the last
                  three, but both sides see them as solid objects); nuScenes-format
                  ``vehicle.bicycle``, ``vehicle.motorcycle``
====  ==========  ============================================================================

The aligner only lets boxes of equal labels match, so a label must mean the same on both agents
of a pair; across datasets the ids agree as far as the datasets themselves distinguish classes.
"""

from __future__ import annotations

__all__ = ["CAR", "CYCLIST", "DAIR_TYPE_LABELS", "OTHER", "PEDESTRIAN", "dair_label",
           "nuscenes_label"]

CAR = 1
OTHER = 2
PEDESTRIAN = 3
CYCLIST = 4

DAIR_TYPE_LABELS: dict[str, int] = {
    "car": CAR,
    "van": CAR,
    "truck": CAR,
    "bus": CAR,
    "pedestrian": PEDESTRIAN,
    "cyclist": CYCLIST,
    "tricyclist": CYCLIST,
    "motorcyclist": CYCLIST,
    "barrowlist": CYCLIST,
    "barrow": CYCLIST,
}
"""DAIR-V2X ``type`` (lower case) -> label; a type not in the table is :data:`OTHER`."""


def dair_label(type_name: str) -> int:
    """The label of a DAIR-V2X ``type`` string (case-insensitive, surrounding spaces ignored)."""
    return DAIR_TYPE_LABELS.get(type_name.strip().lower(), OTHER)


def nuscenes_label(category_name: str) -> int:
    """The label of a nuScenes-format category name (V2X-Sim 2.0): ``vehicle.bicycle`` and
    ``vehicle.motorcycle`` (and their sub-categories) cyclist, any other ``vehicle.*`` car,
    ``human.pedestrian.*`` pedestrian, anything else other."""
    name = category_name.strip().lower()
    if name.startswith(("vehicle.bicycle", "vehicle.motorcycle")):
        return CYCLIST
    if name.startswith("vehicle."):
        return CAR
    if name.startswith("human.pedestrian"):
        return PEDESTRIAN
    return OTHER
