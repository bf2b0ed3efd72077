"""SE(2) poses, box conversions and bird's-eye-view (BEV) footprints.

Conventions (docs/design.md section 2):

* boxes are float64 arrays ``(N, 7)`` ``[x, y, z, l, w, h, yaw]``: geometric centre in metres,
  yaw in radians counter-clockwise from +x;
* ``T_a_from_b`` maps coordinates expressed in frame ``b`` into frame ``a``; inside the library an
  SE(2) transform is a ``(3, 3)`` homogeneous matrix, ``(4, 4)`` matrices are accepted and produced
  at the boundaries;
* frames are right-handed (x forward, y left, z up); a left-handed frame (CARLA, OpenCOOD: y
  right) maps to its right-handed mirror image by ``y -> -y``, ``yaw -> -yaw``
  (:func:`mirror_boxes`) and a transform between two such frames by ``S T S``
  (:func:`mirror_transform`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from freealign._validation import as_boxes, as_finite_array, as_footprint_boxes

__all__ = [
    "MIN_FOOTPRINT_M2",
    "MIRROR_Y_2D",
    "OPENCOOD_CORNER_SIGNS",
    "SE2",
    "bev_iou",
    "bev_overlaps",
    "box_corners_bev",
    "boxes_from_corners",
    "boxes_or_corners",
    "convex_intersection_area",
    "lengthwise",
    "mirror_boxes",
    "mirror_transform",
    "planar_se2",
    "pose_error",
    "rigid_se2",
    "se2_from_4x4",
    "se2_inverse",
    "se2_matrix",
    "se2_to_4x4",
    "transform_boxes",
    "transform_points",
    "wrap_angle",
]

MIN_FOOTPRINT_M2 = 1e-12
"""A footprint of at most this area (m^2) is degenerate: it overlaps nothing."""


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
    # np.allclose's tests written out on scalars (|x - y| <= atol + rtol |y|, rtol 1e-5): this
    # check runs on every motion and odometry entry of a stream, where allclose's cost shows
    (a, b, _), (c, d, _), (p, q, r) = M.tolist()
    rotation = (abs(a * a + b * b - 1.0) <= 1e-6 + 1e-5 and abs(c * c + d * d - 1.0) <= 1e-6 + 1e-5
                and abs(a * c + b * d) <= 1e-6)
    if not rotation or a * d - b * c < 0:
        raise ValueError(f"{name}: the upper-left (2, 2) block is not a rotation: "
                         f"{M[:2, :2].tolist()}")
    if not (abs(p) <= 1e-8 and abs(q) <= 1e-8 and abs(r - 1.0) <= 1e-8 + 1e-5):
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


OPENCOOD_CORNER_SIGNS = np.array([
    [1, -1, -1], [1, 1, -1], [-1, 1, -1], [-1, -1, -1],
    [1, -1, 1], [1, 1, 1], [-1, 1, 1], [-1, -1, 1],
], dtype=np.float64)
"""``(8, 3)``: corner ``k`` of a box in OpenCOOD's order (``box_utils.boxes_to_corners_3d``,
``order="lwh"``) lies at ``(sx * l / 2, sy * w / 2, sz * h / 2)`` in the box's own axes, with
``(sx, sy, sz)`` row ``k`` of this table, rotated by the box's yaw about z and moved to its
centre: bottom face 0-3, top face 4-7 above them."""


def boxes_from_corners(corners: ArrayLike, name: str = "corners") -> NDArray[np.float64]:
    """Convert OpenCOOD-style corners ``(N, 8, 3)`` to boxes ``(N, 7)`` in the same frame.

    The corner order is OpenCOOD's (:data:`OPENCOOD_CORNER_SIGNS`): in the box's own axes
    corner 0 is ``(+l/2, -w/2, -h/2)``, 1 ``(+l/2, +w/2, -h/2)``, 2 ``(-l/2, +w/2, -h/2)``,
    3 ``(-l/2, -w/2, -h/2)``, and 4-7 the same at ``+h/2``. In a left-handed frame such as
    OpenCOOD's (y to the right of x) that is 0 front-left, 1 front-right, 2 rear-right,
    3 rear-left; in a right-handed one (y to the left) 0 front-right, 1 front-left, 2
    rear-left, 3 rear-right. The centre is the mean of the eight corners; length, width and
    height are the mean extents along the box's own axes; yaw (rad) is the angle from +x to
    the direction from the rear face to the front face, measured from +x towards +y of the
    frame the corners are given in (so the conversion is the same in either handedness).
    ``name`` names the argument in error messages.
    """
    C = as_finite_array(corners, name)
    if C.ndim != 3 or C.shape[1:] != (8, 3):
        raise ValueError(f"{name}: expected shape (N, 8, 3), got {C.shape}")
    out = np.zeros((C.shape[0], 7))
    if C.shape[0] == 0:
        return out
    bottom, top = C[:, :4], C[:, 4:]
    along = (bottom[:, 0] + bottom[:, 1] - bottom[:, 2] - bottom[:, 3]) / 2.0
    across = (bottom[:, 1] + bottom[:, 2] - bottom[:, 0] - bottom[:, 3]) / 2.0
    out[:, :3] = C.mean(axis=1)
    out[:, 3] = np.linalg.norm(along[:, :2], axis=1)
    out[:, 4] = np.linalg.norm(across[:, :2], axis=1)
    out[:, 5] = top[:, :, 2].mean(axis=1) - bottom[:, :, 2].mean(axis=1)
    out[:, 6] = np.arctan2(along[:, 1], along[:, 0])
    degenerate = np.flatnonzero(np.any(out[:, 3:6] <= 1e-9, axis=1))
    if len(degenerate):
        raise ValueError(
            f"{name}: expected OpenCOOD corner order with positive extents; boxes "
            f"{degenerate.tolist()} have zero or negative length, width or height"
        )
    return out


def boxes_or_corners(value: ArrayLike, name: str) -> NDArray[np.float64]:
    """Boxes given as ``(N, 7)`` rows ``[x, y, z, l, w, h, yaw]`` or as OpenCOOD corners
    ``(N, 8, 3)`` (:func:`boxes_from_corners`), as ``(N, 7)`` in the same frame; an empty input
    gives ``(0, 7)``. The rows are validated by the caller (``ValueError`` naming ``name``)."""
    arr = as_finite_array(value, name)
    if arr.ndim == 3 and arr.shape[1:] == (8, 3):
        return boxes_from_corners(arr, name)
    if arr.size == 0:
        return np.zeros((0, 7))
    if arr.ndim != 2 or arr.shape[1] != 7:
        raise ValueError(f"{name}: expected boxes of shape (N, 7) [x, y, z, l, w, h, yaw] or "
                         f"OpenCOOD corners of shape (N, 8, 3), got {arr.shape}")
    return arr


MIRROR_Y_2D = np.diag([1.0, -1.0, 1.0])
"""``(3, 3)`` ``S``: the homogeneous planar mirror ``y -> -y`` between a left-handed frame
(x forward, y right, as CARLA and OpenCOOD) and the right-handed one (y left)."""


def mirror_boxes(boxes: ArrayLike, name: str = "boxes") -> NDArray[np.float64]:
    """``(N, 7)`` boxes mirrored ``y -> -y``, ``yaw -> -yaw``: the same boxes in the frame of
    the opposite handedness (its own inverse; x, z and sizes unchanged)."""
    B = as_finite_array(boxes, name).copy()
    if B.size == 0:
        return np.zeros((0, 7))
    if B.ndim != 2 or B.shape[1] != 7:
        raise ValueError(f"{name}: expected shape (N, 7) [x, y, z, l, w, h, yaw], got {B.shape}")
    B[:, 1] *= -1.0
    B[:, 6] *= -1.0
    return B


def lengthwise(boxes: NDArray[np.float64]) -> NDArray[np.float64]:
    """``(N, 7)`` boxes (float64, checked) with ``l >= w``: a box given with its width the
    longer side is the same footprint with ``l`` and ``w`` swapped and its yaw turned by a
    quarter turn (wrapped to ``[-pi, pi)``). Returns ``boxes`` itself when every box already
    has ``l >= w``, else a copy."""
    turned = boxes[:, 4] > boxes[:, 3]
    if not turned.any():
        return boxes
    out = boxes.copy()
    out[turned, 3], out[turned, 4] = boxes[turned, 4], boxes[turned, 3]
    out[turned, 6] = wrap_angle(boxes[turned, 6] + np.pi / 2)
    return out


def mirror_transform(T: ArrayLike, name: str = "transform") -> NDArray[np.float64]:
    """``S @ T @ S`` with ``S`` the mirror ``y -> -y``: a ``(3, 3)`` SE(2) or ``(4, 4)`` rigid
    transform between two frames expressed between their mirror images (a level transform
    keeps x, negates y and yaw). Its own inverse; still a proper rotation."""
    M = as_finite_array(T, name)
    if M.shape == (3, 3):
        return MIRROR_Y_2D @ M @ MIRROR_Y_2D
    if M.shape == (4, 4):
        S = np.diag([1.0, -1.0, 1.0, 1.0])
        return S @ M @ S
    raise ValueError(f"{name}: expected a (3, 3) or (4, 4) transform, got shape {M.shape}")


def _footprints(boxes: NDArray[np.float64]) -> NDArray[np.float64]:
    """Ground footprints ``(N, 4, 2)`` of already validated ``(N, 7)`` boxes."""
    c, s = np.cos(boxes[:, 6]), np.sin(boxes[:, 6])
    hl, hw = boxes[:, 3] / 2.0, boxes[:, 4] / 2.0
    local = np.stack(
        [np.stack([hl, hw], -1), np.stack([-hl, hw], -1), np.stack([-hl, -hw], -1),
         np.stack([hl, -hw], -1)],
        axis=1,
    )
    rot = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], axis=1)
    return np.einsum("nij,nkj->nki", rot, local) + boxes[:, None, :2]


def box_corners_bev(boxes: ArrayLike) -> NDArray[np.float64]:
    """Ground footprints ``(N, 4, 2)`` of ``(N, 7)`` boxes, counter-clockwise from front-left."""
    return _footprints(as_boxes(boxes, "boxes"))


def _cross(a: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.float64]:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def convex_intersection_area(P: ArrayLike, Q: ArrayLike) -> NDArray[np.float64]:
    """Areas ``(K,)`` (m^2) of the intersections of convex quadrilaterals ``P`` and ``Q``, each
    ``(K, 4, 2)`` counter-clockwise (:func:`box_corners_bev`).

    The intersection of two convex polygons is the convex polygon whose vertices are the
    corners of each inside the other and the crossings of their edges; those points are put
    in order by their angle around their centroid and the area follows from the shoelace
    formula. Plain arithmetic, so that collinear or touching edges cannot make it fail
    (GEOS's polygon overlay, shapely's ``intersection``, returns an empty polygon for some
    nearly coincident boxes)."""
    P = np.asarray(P, dtype=np.float64)
    Q = np.asarray(Q, dtype=np.float64)
    k = len(P)
    if k == 0:
        return np.zeros(0)
    eps = 1e-9

    def inside(points: NDArray, poly: NDArray) -> NDArray[np.bool_]:
        """``(K, n)``: which points lie in (or on) the convex polygon ``(K, 4, 2)``."""
        start = poly[:, None, :, :]
        edge = np.roll(poly, -1, axis=1)[:, None] - start
        return (_cross(edge, points[:, :, None, :] - start) >= -eps).all(axis=2)

    a0, a1 = P[:, :, None, :], np.roll(P, -1, axis=1)[:, :, None, :]
    b0, b1 = Q[:, None, :, :], np.roll(Q, -1, axis=1)[:, None, :, :]
    da, db = a1 - a0, b1 - b0
    denom = _cross(da, db)
    parallel = np.abs(denom) < eps
    safe = np.where(parallel, 1.0, denom)
    t = _cross(b0 - a0, db) / safe
    u = _cross(b0 - a0, da) / safe
    crossing = ~parallel & (t >= -eps) & (t <= 1 + eps) & (u >= -eps) & (u <= 1 + eps)
    crossings = (a0 + t[..., None] * da).reshape(k, 16, 2)
    points = np.concatenate([P, Q, crossings], axis=1)
    valid = np.concatenate([inside(P, Q), inside(Q, P), crossing.reshape(k, 16)], axis=1)
    count = valid.sum(axis=1)
    centroid = (points * valid[..., None]).sum(axis=1) / np.maximum(count, 1)[:, None]
    rel = points - centroid[:, None, :]
    angle = np.where(valid, np.arctan2(rel[..., 1], rel[..., 0]), np.inf)
    order = np.argsort(angle, axis=1)
    ordered = np.take_along_axis(rel, order[..., None], axis=1)
    ok = np.take_along_axis(valid, order, axis=1)
    last = np.take_along_axis(ordered, np.maximum(count - 1, 0)[:, None, None], axis=1)
    ordered = np.where(ok[..., None], ordered, last)
    area = 0.5 * _cross(ordered, np.roll(ordered, -1, axis=1)).sum(axis=1)
    return np.where(count >= 3, np.abs(area), 0.0)


def bev_overlaps(
    boxes_a: ArrayLike, boxes_b: ArrayLike
) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.float64]]:
    """The pairs of boxes whose BEV footprints overlap, with their exact rotated IoU.

    Candidate pairs are those whose bounding rectangles meet (a shapely 2 STRtree, so that
    sparse scenes cost about ``O((N + M) log M)``); their overlap is
    :func:`convex_intersection_area`. Boxes are ``(N, 7)`` / ``(M, 7)`` (m, rad) with sizes
    ``>= 0``: a box of zero length or width has no footprint and overlaps nothing.

    Returns:
        ``(ia, ib, iou)``: ``(K,)`` indices into ``boxes_a`` and ``boxes_b`` and the ``(K,)``
        IoU in ``(0, 1]`` of each overlapping pair (pairs that only touch, IoU 0, are left
        out).
    """
    import shapely

    A = as_footprint_boxes(boxes_a, "boxes_a")
    B = as_footprint_boxes(boxes_b, "boxes_b")
    ia_ok = np.flatnonzero(A[:, 3] * A[:, 4] > MIN_FOOTPRINT_M2)
    ib_ok = np.flatnonzero(B[:, 3] * B[:, 4] > MIN_FOOTPRINT_M2)
    none = np.zeros(0, dtype=np.int64)
    if len(ia_ok) == 0 or len(ib_ok) == 0:
        return none, none, np.zeros(0)
    corners_a, corners_b = _footprints(A[ia_ok]), _footprints(B[ib_ok])
    ia, ib = shapely.STRtree(shapely.polygons(corners_b)).query(shapely.polygons(corners_a))
    inter = convex_intersection_area(corners_a[ia], corners_b[ib])
    area_a = A[ia_ok[ia], 3] * A[ia_ok[ia], 4]
    area_b = B[ib_ok[ib], 3] * B[ib_ok[ib], 4]
    iou = np.clip(inter / np.maximum(area_a + area_b - inter, 1e-12), 0.0, 1.0)
    keep = iou > 1e-12
    return (ia_ok[ia[keep]].astype(np.int64), ib_ok[ib[keep]].astype(np.int64),
            np.asarray(iou[keep], dtype=np.float64))


def bev_iou(boxes_a: ArrayLike, boxes_b: ArrayLike) -> NDArray[np.float64]:
    """Exact rotated BEV IoU ``(N, M)`` between two box sets (:func:`bev_overlaps`); a box of
    zero length or width has IoU 0 with everything."""
    A = as_footprint_boxes(boxes_a, "boxes_a")
    B = as_footprint_boxes(boxes_b, "boxes_b")
    out = np.zeros((len(A), len(B)))
    ia, ib, iou = bev_overlaps(A, B)
    out[ia, ib] = iou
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


def rigid_se2(T: ArrayLike, name: str) -> NDArray[np.float64]:
    """:func:`planar_se2`, and ``ValueError`` naming ``name`` unless the result is rigid (a
    rotation block and the last row ``[0, 0, 1]``)."""
    return _check_se2(planar_se2(T, name), name)


def pose_error(T_est: ArrayLike, T_true: ArrayLike) -> tuple[float, float]:
    """(translation error in m, absolute wrapped rotation error in degrees) of two ``(3, 3)``
    SE(2) matrices (``(4, 4)`` transforms are projected onto the ground plane first)."""
    E, G = planar_se2(T_est, "T_est"), planar_se2(T_true, "T_true")
    dt = float(np.linalg.norm(E[:2, 2] - G[:2, 2]))
    dyaw = wrap_angle(np.arctan2(E[1, 0], E[0, 0]) - np.arctan2(G[1, 0], G[0, 0]))
    return dt, float(abs(np.degrees(dyaw)))
