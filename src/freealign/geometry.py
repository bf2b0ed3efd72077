"""SE(2) poses, box conversions and bird's-eye-view (BEV) footprints.

Conventions (docs/design.md section 2):

* boxes are float64 arrays ``(N, 7)`` ``[x, y, z, l, w, h, yaw]``: geometric centre in metres,
  yaw in radians counter-clockwise from +x;
* ``T_a_from_b`` maps coordinates expressed in frame ``b`` into frame ``a``; inside the library an
  SE(2) transform is a ``(3, 3)`` homogeneous matrix, ``(4, 4)`` matrices are accepted and produced
  at the boundaries.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from freealign._validation import as_boxes, as_finite_array

__all__ = [
    "SE2",
    "bev_iou",
    "planar_se2",
    "pose_error",
    "box_corners_bev",
    "boxes_from_corners",
    "se2_from_4x4",
    "se2_inverse",
    "se2_matrix",
    "se2_to_4x4",
    "transform_boxes",
    "transform_points",
    "wrap_angle",
]


def wrap_angle(angle: ArrayLike) -> NDArray[np.float64]:
    """Wrap angles (radians) to ``[-pi, pi)``."""
    a = np.asarray(angle, dtype=np.float64)
    return (a + np.pi) % (2.0 * np.pi) - np.pi


def se2_matrix(x: float, y: float, yaw: float) -> NDArray[np.float64]:
    """The ``(3, 3)`` homogeneous matrix of a rotation by ``yaw`` (rad) then translation (m)."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, x], [s, c, y], [0.0, 0.0, 1.0]], dtype=np.float64)


def _check_se2(T: ArrayLike, name: str = "transform") -> NDArray[np.float64]:
    M = as_finite_array(T, name)
    if M.shape != (3, 3):
        raise ValueError(f"{name}: expected a (3, 3) SE(2) matrix, got shape {M.shape}")
    R = M[:2, :2]
    if not np.allclose(R @ R.T, np.eye(2), atol=1e-6) or np.linalg.det(R) < 0:
        raise ValueError(f"{name}: the upper-left (2, 2) block is not a rotation: {R.tolist()}")
    if not np.allclose(M[2], [0.0, 0.0, 1.0]):
        raise ValueError(f"{name}: the last row must be [0, 0, 1], got {M[2].tolist()}")
    return M


def se2_inverse(T: ArrayLike) -> NDArray[np.float64]:
    """Inverse of a ``(3, 3)`` SE(2) matrix (exact, via the transpose of the rotation)."""
    M = _check_se2(T)
    R, t = M[:2, :2], M[:2, 2]
    out = np.eye(3)
    out[:2, :2] = R.T
    out[:2, 2] = -R.T @ t
    return out


def se2_from_4x4(T: ArrayLike) -> NDArray[np.float64]:
    """Project a ``(4, 4)`` rigid transform onto the ground plane: ``(3, 3)`` SE(2).

    The yaw is taken from the rotated x axis, so small roll and pitch do not leak into it.
    """
    M = as_finite_array(T, "transform")
    if M.shape != (4, 4):
        raise ValueError(f"transform: expected a (4, 4) matrix, got shape {M.shape}")
    yaw = float(np.arctan2(M[1, 0], M[0, 0]))
    return se2_matrix(float(M[0, 3]), float(M[1, 3]), yaw)


def se2_to_4x4(T: ArrayLike, z: float = 0.0) -> NDArray[np.float64]:
    """Lift a ``(3, 3)`` SE(2) matrix to a ``(4, 4)`` transform (rotation about z, height ``z``)."""
    M = _check_se2(T)
    out = np.eye(4)
    out[:2, :2] = M[:2, :2]
    out[:2, 3] = M[:2, 2]
    out[2, 3] = z
    return out


@dataclass(frozen=True)
class SE2:
    """A planar rigid transform: rotation by ``yaw`` (rad), then translation ``(x, y)`` (m)."""

    x: float
    y: float
    yaw: float

    @classmethod
    def from_matrix(cls, T: ArrayLike) -> SE2:
        """From a ``(3, 3)`` SE(2) matrix or a ``(4, 4)`` rigid transform."""
        M = np.asarray(T, dtype=np.float64)
        if M.shape == (4, 4):
            M = se2_from_4x4(M)
        M = _check_se2(M)
        return cls(float(M[0, 2]), float(M[1, 2]), float(np.arctan2(M[1, 0], M[0, 0])))

    def as_matrix(self) -> NDArray[np.float64]:
        """The ``(3, 3)`` homogeneous matrix."""
        return se2_matrix(self.x, self.y, self.yaw)

    def inverse(self) -> SE2:
        return SE2.from_matrix(se2_inverse(self.as_matrix()))

    def __matmul__(self, other: SE2) -> SE2:
        return SE2.from_matrix(self.as_matrix() @ other.as_matrix())


def transform_points(T: ArrayLike, points: ArrayLike) -> NDArray[np.float64]:
    """Apply a ``(3, 3)`` SE(2) matrix to ``(N, 2)`` points (m)."""
    M = _check_se2(T)
    P = as_finite_array(points, "points")
    if P.ndim != 2 or P.shape[1] != 2:
        raise ValueError(f"points: expected shape (N, 2), got {P.shape}")
    return P @ M[:2, :2].T + M[:2, 2]


def transform_boxes(T: ArrayLike, boxes: ArrayLike) -> NDArray[np.float64]:
    """Express ``(N, 7)`` boxes given in frame b in frame a, with ``T = T_a_from_b`` ``(3, 3)``.

    Centres are moved, yaw is rotated and wrapped to ``[-pi, pi)``; z and sizes are unchanged.
    """
    M = _check_se2(T)
    B = as_boxes(boxes, "boxes").copy()
    B[:, :2] = B[:, :2] @ M[:2, :2].T + M[:2, 2]
    B[:, 6] = wrap_angle(B[:, 6] + np.arctan2(M[1, 0], M[0, 0]))
    return B


def boxes_from_corners(corners: ArrayLike) -> NDArray[np.float64]:
    """Convert OpenCOOD-style corners ``(N, 8, 3)`` to boxes ``(N, 7)``.

    The corner order is OpenCOOD's (``boxes_to_corners_3d``): bottom face 0-3 then top face 4-7,
    with 0 front-left, 1 front-right, 2 rear-right, 3 rear-left (and 4-7 above them). The centre
    is the mean of the eight corners; length, width and height are the mean extents along the
    box's own axes; yaw points from the rear face to the front face.
    """
    C = as_finite_array(corners, "corners")
    if C.ndim != 3 or C.shape[1:] != (8, 3):
        raise ValueError(f"corners: expected shape (N, 8, 3), got {C.shape}")
    out = np.zeros((C.shape[0], 7))
    if C.shape[0] == 0:
        return out
    bottom, top = C[:, :4], C[:, 4:]
    along = (bottom[:, 0] + bottom[:, 1] - bottom[:, 2] - bottom[:, 3]) / 2.0
    across = (bottom[:, 0] + bottom[:, 3] - bottom[:, 1] - bottom[:, 2]) / 2.0
    out[:, :3] = C.mean(axis=1)
    out[:, 3] = np.linalg.norm(along[:, :2], axis=1)
    out[:, 4] = np.linalg.norm(across[:, :2], axis=1)
    out[:, 5] = top[:, :, 2].mean(axis=1) - bottom[:, :, 2].mean(axis=1)
    out[:, 6] = np.arctan2(along[:, 1], along[:, 0])
    degenerate = np.flatnonzero(np.any(out[:, 3:6] <= 1e-9, axis=1))
    if len(degenerate):
        raise ValueError(
            "corners: expected OpenCOOD corner order with positive extents; boxes "
            f"{degenerate.tolist()} have zero or negative length, width or height"
        )
    return out


def box_corners_bev(boxes: ArrayLike) -> NDArray[np.float64]:
    """Ground footprints ``(N, 4, 2)`` of ``(N, 7)`` boxes, counter-clockwise from front-left."""
    B = as_boxes(boxes, "boxes")
    c, s = np.cos(B[:, 6]), np.sin(B[:, 6])
    hl, hw = B[:, 3] / 2.0, B[:, 4] / 2.0
    local = np.stack(
        [np.stack([hl, hw], -1), np.stack([-hl, hw], -1), np.stack([-hl, -hw], -1),
         np.stack([hl, -hw], -1)],
        axis=1,
    )
    rot = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], axis=1)
    return np.einsum("nij,nkj->nki", rot, local) + B[:, None, :2]


def bev_iou(boxes_a: ArrayLike, boxes_b: ArrayLike) -> NDArray[np.float64]:
    """Exact rotated BEV IoU ``(N, M)`` between two box sets, by polygon clipping (shapely)."""
    import shapely

    A = box_corners_bev(boxes_a)
    B = box_corners_bev(boxes_b)
    out = np.zeros((len(A), len(B)))
    if len(A) == 0 or len(B) == 0:
        return out
    polys_a = shapely.polygons(A)
    polys_b = shapely.polygons(B)
    tree = shapely.STRtree(polys_b)
    ia, ib = tree.query(polys_a, predicate="intersects")
    if len(ia):
        inter = shapely.area(shapely.intersection(polys_a[ia], polys_b[ib]))
        union = shapely.area(polys_a[ia]) + shapely.area(polys_b[ib]) - inter
        out[ia, ib] = np.where(union > 0, inter / np.maximum(union, 1e-12), 0.0)
    return out


def planar_se2(T: ArrayLike, name: str) -> NDArray[np.float64]:
    """``T`` as a ``(3, 3)`` SE(2) matrix, or a ``(4, 4)`` rigid transform projected onto the ground."""
    M = as_finite_array(T, name)
    if M.shape == (4, 4):
        return se2_from_4x4(M)
    if M.shape != (3, 3):
        raise ValueError(
            f"{name}: expected a (3, 3) SE(2) matrix or a (4, 4) transform, got shape {M.shape}"
        )
    return M


def pose_error(T_est: ArrayLike, T_true: ArrayLike) -> tuple[float, float]:
    """(translation error in m, absolute wrapped rotation error in degrees) of two ``(3, 3)``
    SE(2) matrices (``(4, 4)`` transforms are projected onto the ground plane first)."""
    E, G = planar_se2(T_est, "T_est"), planar_se2(T_true, "T_true")
    dt = float(np.linalg.norm(E[:2, 2] - G[:2, 2]))
    dyaw = wrap_angle(np.arctan2(E[1, 0], E[0, 0]) - np.arctan2(G[1, 0], G[0, 0]))
    return dt, float(abs(np.degrees(dyaw)))
