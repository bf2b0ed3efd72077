"""SUMO vehicle poses to the box conventions of docs/design.md section 2.

SUMO (TraCI ``vehicle.getPosition``) reports the centre of the *front bumper* and a
*navigational* angle: degrees, 0 = north (+y), growing clockwise (90 = east, +x). freealign boxes
have their *geometric centre* and a yaw in radians counter-clockwise from +x. SUMO's network frame
is right-handed (x east, y north), so only the angle convention and the reference point differ.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from freealign.geometry import wrap_angle

__all__ = ["centre_from_front_bumper", "navigation_angle_to_yaw", "yaw_to_navigation_angle"]


def navigation_angle_to_yaw(angle_deg: ArrayLike) -> NDArray[np.float64]:
    """Navigational angle (deg, 0 = north, clockwise) to yaw (rad, CCW from +x), in [-pi, pi)."""
    return wrap_angle(np.radians(90.0 - np.asarray(angle_deg, dtype=np.float64)))


def yaw_to_navigation_angle(yaw: ArrayLike) -> NDArray[np.float64]:
    """Yaw (rad, CCW from +x) to SUMO's navigational angle (deg, 0 = north, clockwise) in
    [0, 360)."""
    return (90.0 - np.degrees(np.asarray(yaw, dtype=np.float64))) % 360.0


def centre_from_front_bumper(
    front_xy: ArrayLike, angle_deg: ArrayLike, length_m: ArrayLike
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Geometric BEV centres and yaws of vehicles given as SUMO reports them.

    Args:
        front_xy: ``(N, 2)`` front-bumper centres (m), SUMO network frame.
        angle_deg: ``(N,)`` navigational angles (deg, 0 = north, clockwise).
        length_m: ``(N,)`` vehicle lengths (m).

    Returns:
        ``(centres (N, 2) in m, yaws (N,) in rad CCW from +x)``: the centre lies half a length
        behind the front bumper along the heading.
    """
    front = np.asarray(front_xy, dtype=np.float64).reshape(-1, 2)
    yaw = navigation_angle_to_yaw(np.asarray(angle_deg, dtype=np.float64).reshape(-1))
    half = np.asarray(length_m, dtype=np.float64).reshape(-1) / 2.0
    centres = front - half[:, None] * np.stack([np.cos(yaw), np.sin(yaw)], axis=1)
    return centres, yaw
