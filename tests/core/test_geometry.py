"""SE(2) group laws, box conversions and BEV IoU (freealign.geometry)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from tolerances import ATOL

from freealign.evaluation.planted import make_layout
from freealign.geometry import (
    OPENCOOD_CORNER_SIGNS,
    SE2,
    bev_iou,
    bev_overlaps,
    box_corners_bev,
    boxes_from_corners,
    boxes_or_corners,
    convex_intersection_area,
    lengthwise,
    mirror_boxes,
    mirror_transform,
    se2_from_4x4,
    se2_inverse,
    se2_matrix,
    se2_to_4x4,
    transform_boxes,
    transform_points,
    wrap_angle,
)

coord = st.floats(-1000.0, 1000.0, allow_nan=False, allow_infinity=False)
angle = st.floats(-20.0, 20.0, allow_nan=False, allow_infinity=False)
poses = st.builds(SE2, coord, coord, angle)
size = st.floats(0.2, 10.0)
boxes_st = st.builds(
    lambda x, y, z, l, w, h, yaw: np.array([x, y, z, l, w, h, yaw]),
    coord, coord, st.floats(-5.0, 5.0), size, size, size, angle,
)
box_sets = st.lists(boxes_st, min_size=1, max_size=6).map(np.array)

FAST = settings(max_examples=60, deadline=None)


def same_angle(a, b, atol=ATOL) -> bool:
    """Equal modulo 2 pi."""
    return bool(np.all(np.abs(wrap_angle(np.asarray(a) - np.asarray(b))) <= atol))


def rot_x(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def rot_y(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def rot_z(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def opencood_corners(box) -> np.ndarray:
    """``(8, 3)`` corners of one box written out by hand in OpenCOOD's order
    (``box_utils.boxes_to_corners_3d``'s template; the names hold in OpenCOOD's left-handed
    frames, y to the right)."""
    x, y, z, l, w, h, yaw = box
    local = np.array([
        [l / 2, -w / 2, -h / 2],   # 0 front-left, bottom
        [l / 2, w / 2, -h / 2],    # 1 front-right
        [-l / 2, w / 2, -h / 2],   # 2 rear-right
        [-l / 2, -w / 2, -h / 2],  # 3 rear-left
        [l / 2, -w / 2, h / 2],    # 4-7: the same, top
        [l / 2, w / 2, h / 2],
        [-l / 2, w / 2, h / 2],
        [-l / 2, -w / 2, h / 2],
    ])
    return local @ rot_z(yaw).T + np.array([x, y, z])


# --------------------------------------------------------------------------- SE(2) group laws


@FAST
@given(poses)
def test_compose_with_inverse_is_identity(p):
    assert np.allclose((p @ p.inverse()).as_matrix(), np.eye(3), atol=ATOL)
    assert np.allclose((p.inverse() @ p).as_matrix(), np.eye(3), atol=ATOL)
    assert np.allclose(se2_inverse(p.as_matrix()) @ p.as_matrix(), np.eye(3), atol=ATOL)


@FAST
@given(poses, poses, poses)
def test_composition_is_associative(a, b, c):
    left = ((a @ b) @ c).as_matrix()
    right = (a @ (b @ c)).as_matrix()
    assert np.allclose(left, right, atol=1e-8)
    # composition is the matrix product
    assert np.allclose((a @ b).as_matrix(), a.as_matrix() @ b.as_matrix(), atol=ATOL)


@FAST
@given(poses)
def test_from_matrix_as_matrix_round_trip(p):
    q = SE2.from_matrix(p.as_matrix())
    assert q.x == pytest.approx(p.x, abs=ATOL)
    assert q.y == pytest.approx(p.y, abs=ATOL)
    assert same_angle(q.yaw, p.yaw)
    assert -np.pi <= q.yaw <= np.pi
    assert np.allclose(q.as_matrix(), p.as_matrix(), atol=ATOL)


@FAST
@given(poses, st.floats(-50.0, 50.0))
def test_3x3_4x4_round_trip(p, z):
    T = p.as_matrix()
    T4 = se2_to_4x4(T, z=z)
    assert T4.shape == (4, 4)
    assert T4[2, 3] == z
    assert np.allclose(T4[:3, :3], rot_z(p.yaw), atol=ATOL)
    assert np.allclose(T4[3], [0, 0, 0, 1])
    assert np.allclose(se2_from_4x4(T4), T, atol=ATOL)
    q = SE2.from_matrix(T4)  # 4x4 accepted at the boundary
    assert np.allclose(q.as_matrix(), T, atol=ATOL)


def test_se2_matrix_by_hand():
    T = se2_matrix(1.0, 2.0, np.pi / 2)
    assert np.allclose(T, [[0, -1, 1], [1, 0, 2], [0, 0, 1]], atol=ATOL)
    # a point on the collaborator's x axis lands on the ego's +y side
    assert np.allclose(transform_points(T, [[3.0, 0.0]]), [[1.0, 5.0]], atol=ATOL)


@FAST
@given(st.floats(-0.15, 0.15), st.floats(-0.15, 0.15), angle, coord, coord, st.floats(-5, 5))
def test_se2_from_4x4_with_small_roll_pitch_keeps_yaw(roll, pitch, yaw, x, y, z):
    T4 = np.eye(4)
    T4[:3, :3] = rot_z(yaw) @ rot_y(pitch) @ rot_x(roll)
    T4[:3, 3] = [x, y, z]
    T = se2_from_4x4(T4)
    assert np.allclose(T[:2, 2], [x, y], atol=ATOL)
    assert same_angle(np.arctan2(T[1, 0], T[0, 0]), yaw)
    assert np.allclose(T[:2, :2] @ T[:2, :2].T, np.eye(2), atol=ATOL)  # a proper rotation


def test_reflection_and_bad_shapes_rejected():
    reflection = np.diag([1.0, -1.0, 1.0])
    with pytest.raises(ValueError, match="not a rotation"):
        SE2.from_matrix(reflection)
    with pytest.raises(ValueError, match="not a rotation"):
        se2_inverse(np.diag([2.0, 2.0, 1.0]))
    with pytest.raises(ValueError, match=r"\(3, 3\).*got shape \(2, 2\)"):
        se2_inverse(np.eye(2))
    with pytest.raises(ValueError, match=r"\(4, 4\).*got shape \(3, 3\)"):
        se2_from_4x4(np.eye(3))
    with pytest.raises(ValueError, match=r"\(N, 2\)"):
        transform_points(np.eye(3), np.zeros((3, 3)))
    with pytest.raises(ValueError, match="finite"):
        transform_points(np.eye(3), [[np.nan, 0.0]])
    with pytest.raises(ValueError, match=r"\(N, 7\)"):
        transform_boxes(np.eye(3), np.zeros((2, 6)))


# --------------------------------------------------------------------------- transforms, wrapping


@FAST
@given(poses, box_sets)
def test_transform_boxes_consistent_with_points(p, boxes):
    T = p.as_matrix()
    out = transform_boxes(T, boxes)
    assert np.allclose(out[:, :2], transform_points(T, boxes[:, :2]), atol=1e-8)
    assert np.array_equal(out[:, 2:6], boxes[:, 2:6])
    assert same_angle(out[:, 6], boxes[:, 6] + p.yaw, atol=1e-8)
    assert np.all((out[:, 6] >= -np.pi) & (out[:, 6] < np.pi))
    # the footprint moves rigidly with the box
    moved = transform_points(T, box_corners_bev(boxes).reshape(-1, 2)).reshape(-1, 4, 2)
    assert np.allclose(box_corners_bev(out), moved, atol=1e-8)
    # and the inverse brings it back
    back = transform_boxes(se2_inverse(T), out)
    assert np.allclose(back[:, :6], boxes[:, :6], atol=1e-8)
    assert same_angle(back[:, 6], boxes[:, 6], atol=1e-8)


def test_transform_boxes_does_not_modify_input():
    boxes = make_layout(4, 0)
    copy = boxes.copy()
    transform_boxes(se2_matrix(3.0, -2.0, 1.0), boxes)
    assert np.array_equal(boxes, copy)


@FAST
@given(st.floats(-1e4, 1e4))
def test_wrap_angle_range_and_equivalence(a):
    w = float(wrap_angle(a))
    assert -np.pi <= w < np.pi
    turns = (a - w) / (2 * np.pi)
    assert turns == pytest.approx(round(turns), abs=1e-9)


def test_wrap_angle_by_hand():
    got = wrap_angle([0.0, np.pi, -np.pi, 3 * np.pi, 2 * np.pi, np.pi / 2 + 2 * np.pi, -3.5])
    want = [0.0, -np.pi, -np.pi, -np.pi, 0.0, np.pi / 2, 2 * np.pi - 3.5]
    assert np.allclose(got, want, atol=ATOL)
    assert wrap_angle(np.radians(359.0)) == pytest.approx(np.radians(-1.0))


# --------------------------------------------------------------------------- corners


def test_boxes_from_corners_by_hand():
    # l = 4 along +y (yaw 90 deg), w = 2, h = 1, centre (1, 2, 0.5). OpenCOOD's corner 0 is
    # (+l/2, -w/2, -h/2) in the box's axes = (2, -1, -0.5); rotated by 90 deg: (1, 2, -0.5);
    # moved to the centre: (2, 4, 0). Corner 1 (+l/2, +w/2) -> (-1, 2) -> (0, 4), and so on.
    corners = np.array([[
        [2.0, 4.0, 0.0],  # 0: front, on the box's -y side
        [0.0, 4.0, 0.0],  # 1: front, +y side
        [0.0, 0.0, 0.0],  # 2: rear, +y side
        [2.0, 0.0, 0.0],  # 3: rear, -y side
        [2.0, 4.0, 1.0],
        [0.0, 4.0, 1.0],
        [0.0, 0.0, 1.0],
        [2.0, 0.0, 1.0],
    ]])
    assert np.allclose(boxes_from_corners(corners), [[1, 2, 0.5, 4, 2, 1, np.pi / 2]], atol=ATOL)
    assert np.allclose(opencood_corners([1, 2, 0.5, 4, 2, 1, np.pi / 2]), corners[0], atol=ATOL)
    template = corners[0] - [1.0, 2.0, 0.5]
    template = template @ rot_z(np.pi / 2)  # back into the box's own axes
    assert np.allclose(template / [2.0, 1.0, 0.5], OPENCOOD_CORNER_SIGNS, atol=ATOL)
    # front and rear swapped (0-3 <-> 3-0): the heading turns by pi, nothing else changes
    flipped = corners[:, [2, 3, 0, 1, 6, 7, 4, 5]]
    assert np.allclose(boxes_from_corners(flipped), [[1, 2, 0.5, 4, 2, 1, -np.pi / 2]],
                       atol=ATOL)


@FAST
@given(box_sets)
def test_boxes_from_corners_round_trip(boxes):
    corners = np.stack([opencood_corners(b) for b in boxes])
    out = boxes_from_corners(corners)
    assert out.shape == boxes.shape
    assert np.allclose(out[:, :6], boxes[:, :6], atol=1e-8)
    assert same_angle(out[:, 6], boxes[:, 6], atol=1e-8)


def test_boxes_from_corners_rejects_bad_input():
    assert boxes_from_corners(np.zeros((0, 8, 3))).shape == (0, 7)
    with pytest.raises(ValueError, match=r"\(N, 8, 3\).*\(2, 4, 3\)"):
        boxes_from_corners(np.zeros((2, 4, 3)))
    with pytest.raises(ValueError, match="zero or negative"):
        boxes_from_corners(np.zeros((1, 8, 3)))
    with pytest.raises(ValueError, match="^ego_boxes: "):
        boxes_from_corners(np.zeros((1, 8, 3)), "ego_boxes")


def test_boxes_or_corners_takes_either_layout():
    box = np.array([[1.0, 2.0, 0.5, 4.0, 2.0, 1.0, 0.3]])
    corners = opencood_corners(box[0])[None]
    assert np.allclose(boxes_or_corners(corners, "b"), box, atol=ATOL)
    assert np.array_equal(boxes_or_corners(box, "b"), box)
    assert boxes_or_corners([], "b").shape == (0, 7)
    with pytest.raises(ValueError, match=r"^b: expected boxes of shape \(N, 7\).*\(N, 8, 3\)"
                                         r", got \(13, 8, 2\)"):
        boxes_or_corners(np.zeros((13, 8, 2)), "b")


def test_mirror_flips_y_and_yaw_and_is_its_own_inverse():
    boxes = np.array([[3.0, 4.0, -1.0, 4.5, 1.8, 1.5, 0.5]])
    assert np.allclose(mirror_boxes(boxes), [[3.0, -4.0, -1.0, 4.5, 1.8, 1.5, -0.5]])
    assert np.allclose(mirror_boxes(mirror_boxes(boxes)), boxes)
    assert mirror_boxes([]).shape == (0, 7)
    T = se2_matrix(10.0, 5.0, np.radians(30.0))
    assert np.allclose(mirror_transform(T), se2_matrix(10.0, -5.0, np.radians(-30.0)))
    assert np.allclose(mirror_transform(se2_to_4x4(T, z=1.5)),
                       se2_to_4x4(se2_matrix(10.0, -5.0, np.radians(-30.0)), z=1.5))
    # the mirrored transform maps the mirrored boxes as T maps the boxes
    assert np.allclose(transform_boxes(mirror_transform(T), mirror_boxes(boxes)),
                       mirror_boxes(transform_boxes(T, boxes)))
    with pytest.raises(ValueError, match="transform"):
        mirror_transform(np.eye(2))


def test_lengthwise_turns_boxes_whose_width_is_the_longer_side():
    boxes = np.array([[1.0, 2.0, 0.0, 1.9, 4.5, 1.5, 0.3],
                      [5.0, 0.0, 0.0, 4.5, 1.9, 1.5, 3.0],
                      [0.0, 5.0, 0.0, 1.9, 4.5, 1.5, 3.0]])
    out = lengthwise(boxes)
    assert np.allclose(out[:, 3:5], [[4.5, 1.9]] * 3)
    assert np.allclose(out[:, 6], [0.3 + np.pi / 2, 3.0, 3.0 + np.pi / 2 - 2 * np.pi])
    assert np.array_equal(out[:, :3], boxes[:, :3]) and np.array_equal(boxes[0, 3:5], [1.9, 4.5])
    # the same footprints: the corners are the same points, in another order
    for a, b in zip(box_corners_bev(boxes), box_corners_bev(out), strict=True):
        assert min(np.abs(np.roll(a, k, axis=0) - b).max() for k in range(4)) < 1e-9
    kept = boxes[[1]]
    assert lengthwise(kept) is kept


def test_box_corners_bev_by_hand():
    corners = box_corners_bev([[1, 2, 0.5, 4, 2, 1, np.pi / 2]])
    # counter-clockwise from front-left: front-left, rear-left, rear-right, front-right
    assert np.allclose(corners, [[[0, 4], [0, 0], [2, 0], [2, 4]]], atol=ATOL)
    corners = box_corners_bev([[0, 0, 0, 2, 1, 1, 0.0]])
    assert np.allclose(corners, [[[1, 0.5], [-1, 0.5], [-1, -0.5], [1, -0.5]]], atol=ATOL)


@FAST
@given(box_sets)
def test_box_corners_bev_matches_opencood_bottom_face(boxes):
    bev = box_corners_bev(boxes)
    hand = np.stack([opencood_corners(b)[[1, 2, 3, 0], :2] for b in boxes])
    assert np.allclose(bev, hand, atol=1e-8)
    # counter-clockwise: positive signed area equal to l * w
    x, y = bev[..., 0], bev[..., 1]
    area = 0.5 * np.sum(x * np.roll(y, -1, axis=1) - np.roll(x, -1, axis=1) * y, axis=1)
    assert np.allclose(area, boxes[:, 3] * boxes[:, 4], rtol=1e-6)


# --------------------------------------------------------------------------- BEV IoU


def _clip(subject: list, a, b) -> list:
    """Sutherland-Hodgman: keep the part of ``subject`` left of the directed edge a -> b."""
    def side(p):
        return (b[0] - a[0]) * (p[1] - a[1]) - (b[1] - a[1]) * (p[0] - a[0])

    out = []
    for i, p in enumerate(subject):
        q = subject[(i + 1) % len(subject)]
        sp, sq = side(p), side(q)
        if sp >= 0:
            out.append(p)
        if (sp >= 0) != (sq >= 0):
            t = sp / (sp - sq)
            out.append((p[0] + t * (q[0] - p[0]), p[1] + t * (q[1] - p[1])))
    return out


def _area(poly) -> float:
    if len(poly) < 3:
        return 0.0
    p = np.asarray(poly)
    return 0.5 * abs(np.sum(p[:, 0] * np.roll(p[:, 1], -1) - np.roll(p[:, 0], -1) * p[:, 1]))


def reference_iou(box_a, box_b) -> float:
    """Independent rotated IoU of two boxes: convex clipping written here, no shapely."""
    pa = [tuple(c) for c in opencood_corners(box_a)[[1, 2, 3, 0], :2]]  # counter-clockwise
    pb = [tuple(c) for c in opencood_corners(box_b)[[1, 2, 3, 0], :2]]
    inter = pa
    for i in range(4):
        if not inter:
            break
        inter = _clip(inter, pb[i], pb[(i + 1) % 4])
    ai = _area(inter)
    return ai / (box_a[3] * box_a[4] + box_b[3] * box_b[4] - ai)


def test_bev_iou_hand_cases():
    unit = [0, 0, 0, 1, 1, 1, 0.0]
    assert bev_iou([unit], [unit])[0, 0] == pytest.approx(1.0)
    far = [5, 5, 0, 1, 1, 1, 0.3]
    assert bev_iou([unit], [far])[0, 0] == 0.0
    half = [0.5, 0, 0, 1, 1, 1, 0.0]  # overlap 0.5, union 1.5
    assert bev_iou([unit], [half])[0, 0] == pytest.approx(1 / 3)
    # a unit square and itself turned 45 deg: a regular octagon, IoU exactly 1 / sqrt(2)
    turned = [0, 0, 0, 1, 1, 1, np.pi / 4]
    assert bev_iou([unit], [turned])[0, 0] == pytest.approx(1 / np.sqrt(2))
    # 2 x 1 and the same turned 90 deg: overlap 1, union 3
    long = [0, 0, 0, 2, 1, 1, 0.0]
    cross = [0, 0, 0, 2, 1, 1, np.pi / 2]
    assert bev_iou([long], [cross])[0, 0] == pytest.approx(1 / 3)
    # height and z play no part in BEV IoU; yaw + pi is the same footprint
    assert bev_iou([unit], [[0, 0, 9, 1, 1, 5, np.pi]])[0, 0] == pytest.approx(1.0)


def test_bev_iou_rotated_case_against_independent_computation():
    a = [0.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.3]
    b = [1.0, 0.5, 0.0, 4.5, 1.8, 1.5, 1.1]
    want = reference_iou(a, b)
    assert 0.05 < want < 0.95  # a genuine partial overlap
    assert bev_iou([a], [b])[0, 0] == pytest.approx(want, rel=1e-9)


OVERLAPPING_BOXES = st.lists(
    st.builds(
        lambda x, y, l, w, yaw: np.array([x, y, 0.0, l, w, 1.5, yaw]),
        st.floats(-3, 3), st.floats(-3, 3), st.floats(0.5, 6), st.floats(0.5, 3),
        st.floats(-np.pi, np.pi),
    ),
    min_size=1, max_size=4,
).map(np.array)
"""1-4 boxes of varied footprint within a few metres of each other."""


@settings(max_examples=40, deadline=None)
@given(OVERLAPPING_BOXES, OVERLAPPING_BOXES)
def test_bev_iou_matrix_against_independent_computation(a, b):
    got = bev_iou(a, b)
    assert got.shape == (len(a), len(b))
    want = np.array([[reference_iou(x, y) for y in b] for x in a])
    assert np.allclose(got, want, atol=1e-9)
    assert np.allclose(bev_iou(b, a), got.T, atol=1e-12)  # symmetric
    assert np.all((got >= 0) & (got <= 1 + 1e-12))


def test_bev_iou_empty_and_invariant():
    boxes = make_layout(5, 1, extent_m=12.0)
    assert bev_iou(np.zeros((0, 7)), boxes).shape == (0, 5)
    assert bev_iou(boxes, []).shape == (5, 0)
    iou = bev_iou(boxes, boxes)
    assert np.allclose(np.diag(iou), 1.0)
    T = se2_matrix(10.0, -4.0, 0.7)
    moved = transform_boxes(T, boxes)
    assert np.allclose(bev_iou(moved, moved), iou, atol=1e-9)


def test_bev_iou_degenerate_boxes_overlap_nothing():
    unit = [0, 0, 0, 1, 1, 1, 0.0]
    flat = [0, 0, 0, 1, 0.0, 1, 0.0]  # zero width: no footprint
    assert bev_iou([unit, flat], [unit, flat]).tolist() == [[1.0, 0.0], [0.0, 0.0]]
    with pytest.raises(ValueError, match="boxes_b"):
        bev_iou([unit], [[0, 0, 0, 1, -1, 1, 0.0]])


def test_bev_overlaps_is_the_sparse_form_of_bev_iou():
    boxes = make_layout(30, 4, extent_m=15.0, min_separation_m=0.0)
    dense = bev_iou(boxes, boxes)
    ia, ib, iou = bev_overlaps(boxes, boxes)
    assert len(ia) < dense.size  # not every pair overlaps
    assert set(zip(ia.tolist(), ib.tolist(), strict=True)) == set(zip(*np.nonzero(dense)))
    assert np.array_equal(dense[ia, ib], iou)


def test_bev_iou_of_nearly_coincident_boxes():
    """GEOS's overlay returns an empty intersection for these two boxes (same centre and yaw,
    lengths 3.5 and 3.59375 m); the IoU is the shorter box's share of the longer one."""
    a = np.array([[0.0, 1.0, 0.0, 3.5, 0.5, 1.5, 1.3457245490628305]])
    b = a.copy()
    b[0, 3] = 3.59375
    assert bev_iou(a, b)[0, 0] == pytest.approx(3.5 / 3.59375, abs=1e-12)


def test_convex_intersection_area_by_hand():
    square = box_corners_bev([[0, 0, 0, 2, 2, 1, 0.0]])
    shifted = box_corners_bev([[1, 1, 0, 2, 2, 1, 0.0]])
    diamond = box_corners_bev([[0, 0, 0, 2, 2, 1, np.pi / 4]])
    far = box_corners_bev([[5, 0, 0, 2, 2, 1, 0.0]])
    got = convex_intersection_area(np.concatenate([square, square, square, square]),
                                   np.concatenate([square, shifted, diamond, far]))
    # the square with itself, a quarter, the octagon of a square and its 45 deg turn, nothing
    octagon = 8 * (np.sqrt(2) - 1)
    np.testing.assert_allclose(got, [4.0, 1.0, octagon, 0.0], atol=1e-12)
