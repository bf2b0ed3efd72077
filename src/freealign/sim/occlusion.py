"""Bird's-eye-view occlusion: how much of each box a sensor at the origin can see.

Each box's footprint subtends an interval of azimuths seen from the sensor. A box is sampled by
``n_rays`` rays spread over its interval; a ray is blocked by another box whose interval covers
it, whose footprint is nearer to the sensor, and which is tall enough to cut the ray on its way
to the target: the ray runs from the sensor (height 0 in the sensor frame) to a point
``target_height_fraction`` of the way up the target, and the occluder blocks it when its top is
above the ray where the ray passes it. A sensor mounted high (a roadside unit at 5-7 m) thus
sees over cars onto what lies behind them, a car's roof lidar does not.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from freealign._validation import as_boxes
from freealign.geometry import box_corners_bev, wrap_angle

__all__ = ["footprint_distance", "visible_fraction"]


def footprint_distance(boxes: ArrayLike) -> NDArray[np.float64]:
    """``(N,)`` distance (m) from the origin to each ``(N, 7)`` box's BEV footprint (0 inside)."""
    B = as_boxes(boxes, "boxes")
    c, s = np.cos(B[:, 6]), np.sin(B[:, 6])
    # the origin expressed in each box's own frame
    px = -(c * B[:, 0] + s * B[:, 1])
    py = -(-s * B[:, 0] + c * B[:, 1])
    dx = np.maximum(np.abs(px) - B[:, 3] / 2.0, 0.0)
    dy = np.maximum(np.abs(py) - B[:, 4] / 2.0, 0.0)
    return np.hypot(dx, dy)


def visible_fraction(
    boxes: ArrayLike,
    *,
    n_rays: int = 12,
    target_height_fraction: float = 0.5,
    min_distance_m: float = 0.3,
) -> NDArray[np.float64]:
    """Fraction of each box's azimuth interval that the sensor at the origin sees.

    Args:
        boxes: ``(N, 7)`` boxes in the sensor frame (sensor at the origin, z = 0 at the sensor;
            a box's z is its centre's height relative to the sensor, so ground objects under a
            sensor mounted 6 m high have z about -5).
        n_rays: rays per box.
        target_height_fraction: height of the aim point on the target, as a fraction of its
            height from its bottom.
        min_distance_m: boxes whose footprint is closer than this (m) to the sensor (the sensor
            sits in or on them) neither block others nor are seen.

    Returns:
        ``(N,)`` in ``[0, 1]``: 1 fully visible, 0 fully hidden.
    """
    B = as_boxes(boxes, "boxes")
    n = len(B)
    if n == 0:
        return np.zeros(0)
    if n_rays < 1:
        raise ValueError(f"n_rays: expected >= 1, got {n_rays}")
    near = footprint_distance(B)
    valid = near >= min_distance_m
    centre_az = np.arctan2(B[:, 1], B[:, 0])
    corners = box_corners_bev(B)
    rel = wrap_angle(np.arctan2(corners[..., 1], corners[..., 0]) - centre_az[:, None])
    lo, hi = rel.min(axis=1), rel.max(axis=1)
    # rays on each target, as absolute azimuths (N, K)
    frac = (np.arange(n_rays) + 0.5) / n_rays
    ray_az = centre_az[:, None] + lo[:, None] + frac[None, :] * (hi - lo)[:, None]
    # the height of each target's aim point, and each occluder's top (sensor frame)
    aim_z = B[:, 2] - B[:, 5] / 2.0 + target_height_fraction * B[:, 5]
    top_z = B[:, 2] + B[:, 5] / 2.0
    # occluder o can block target t: nearer, tall enough where the ray passes it, not itself
    ratio = near[None, :] / np.maximum(near[:, None], 1e-9)          # (t, o)
    ray_z_at_o = aim_z[:, None] * ratio
    can_block = (near[None, :] < near[:, None]) & (top_z[None, :] > ray_z_at_o)
    can_block &= valid[None, :]
    np.fill_diagonal(can_block, False)
    # ray k of target t lies within occluder o's interval (t, k, o)
    d = wrap_angle(ray_az[:, :, None] - centre_az[None, None, :])
    inside = (d >= lo[None, None, :]) & (d <= hi[None, None, :])
    blocked = (inside & can_block[:, None, :]).any(axis=2)
    out = 1.0 - blocked.mean(axis=1)
    out[~valid] = 0.0
    return out
