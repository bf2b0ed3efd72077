"""OpenCOOD corners of boxes, for the tests of the formats that take them."""

from __future__ import annotations

import numpy as np

from freealign.geometry import OPENCOOD_CORNER_SIGNS


def corners_of(boxes: np.ndarray) -> np.ndarray:
    """``(N, 8, 3)`` OpenCOOD corners of ``(N, 7)`` boxes: the sign table scaled by half the
    sizes, rotated by the yaw about z, moved to the centre (``boxes_to_corners_3d``)."""
    boxes = np.asarray(boxes, dtype=np.float64)
    local = OPENCOOD_CORNER_SIGNS[None] * boxes[:, None, 3:6] / 2.0
    c, s = np.cos(boxes[:, 6])[:, None], np.sin(boxes[:, 6])[:, None]
    return np.stack([c * local[..., 0] - s * local[..., 1], s * local[..., 0] + c * local[..., 1],
                     local[..., 2]], axis=-1) + boxes[:, None, :3]
