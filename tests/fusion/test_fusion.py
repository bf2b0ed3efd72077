"""Late fusion: box transforms, latency compensation, BEV NMS, weighted box fusion."""

from __future__ import annotations

import numpy as np
import pytest

from freealign.fusion.late import (
    CollabMessage,
    Detections,
    FusionConfig,
    bev_nms,
    collaborator_velocities,
    compensate_latency,
    late_fuse,
    rotate_velocities,
    weighted_box_fusion,
)
from freealign.geometry import bev_iou, se2_inverse, se2_matrix, transform_boxes


def box(x: float, y: float, yaw: float = 0.0, l: float = 4.0, w: float = 2.0) -> list[float]:
    return [x, y, 0.0, l, w, 1.5, yaw]


def test_nms_keeps_best_of_each_overlapping_group() -> None:
    boxes = np.array([box(0, 0), box(0.3, 0.1), box(10, 0), box(10.2, 0, np.pi), box(30, 0)])
    scores = np.array([0.6, 0.9, 0.5, 0.7, 0.1])
    keep = bev_nms(boxes, scores, iou_threshold=0.15)
    assert keep.tolist() == [1, 3, 4]  # descending score; yaw flipped by pi still overlaps


def test_nms_matches_brute_force_on_random_boxes() -> None:
    rng = np.random.default_rng(3)
    n = 80
    boxes = np.column_stack([rng.uniform(-15, 15, (n, 2)), np.zeros(n), rng.uniform(2, 5, n),
                             rng.uniform(1.5, 2.5, n), np.full(n, 1.5),
                             rng.uniform(-np.pi, np.pi, n)])
    scores = rng.uniform(size=n)
    iou = bev_iou(boxes, boxes)
    kept: list[int] = []
    for i in np.argsort(-scores, kind="stable"):
        if all(iou[i, j] <= 0.2 for j in kept):
            kept.append(int(i))
    assert bev_nms(boxes, scores, iou_threshold=0.2).tolist() == kept


def test_nms_class_aware() -> None:
    boxes = np.array([box(0, 0), box(0.1, 0)])
    assert len(bev_nms(boxes, [0.9, 0.8], labels=[0, 1])) == 2
    assert len(bev_nms(boxes, [0.9, 0.8], labels=[1, 1])) == 1
    assert len(bev_nms(boxes, [0.9, 0.8])) == 1


def test_weighted_box_fusion_averages_by_score_modulo_pi() -> None:
    boxes = np.array([box(0, 0, 0.1), box(1.0, 0, np.pi + 0.3), box(40, 0)])
    fused, scores, leaders = weighted_box_fusion(boxes, [0.75, 0.25, 0.5], iou_threshold=0.1)
    assert leaders.tolist() == [0, 2]
    np.testing.assert_allclose(fused[0, :2], [0.25, 0.0])
    assert fused[0, 6] == pytest.approx(0.75 * 0.1 + 0.25 * 0.3)
    np.testing.assert_allclose(fused[1], boxes[2])
    assert scores.tolist() == [0.75, 0.5]


def test_latency_compensation_and_velocity_rotation() -> None:
    boxes = np.array([box(1, 2), box(5, 5)])
    v = np.array([[10.0, -5.0], [np.nan, np.nan]])
    out = compensate_latency(boxes, v, 0.4)
    np.testing.assert_allclose(out[0, :2], [5.0, 0.0])
    np.testing.assert_allclose(out[1], boxes[1])  # no track: stays
    np.testing.assert_allclose(compensate_latency(boxes, None, 0.4), boxes)
    T = se2_matrix(3.0, 4.0, np.pi / 2)
    np.testing.assert_allclose(rotate_velocities(T, [[1.0, 0.0]]), [[0.0, 1.0]], atol=1e-12)
    with pytest.raises(ValueError, match="velocities_mps"):
        compensate_latency(boxes, np.zeros((3, 2)), 0.1)


def test_late_fuse_maps_compensates_merges_and_drops() -> None:
    """Planted truth: a collaborator 20 m ahead, turned 90 deg, sees one object the ego sees
    and one it does not, 0.3 s ago, moving at 10 m/s."""
    T = se2_matrix(20.0, 0.0, np.pi / 2)
    world_now = np.array([box(10, 5, 0.0), box(25, -8, 0.0)])
    velocities_ego = np.array([[10.0, 0.0], [0.0, 0.0]])
    world_then = world_now.copy()
    world_then[:, :2] -= velocities_ego * 0.3
    collab_boxes = transform_boxes(se2_inverse(T), world_then)
    collab_v = rotate_velocities(se2_inverse(T), velocities_ego)
    ego = Detections.create(world_now[:1], [0.5], [0])
    msg = CollabMessage(Detections.create(collab_boxes, [0.9, 0.8], [0, 0]), T, collab_v, 0.3)
    res = late_fuse(ego, [msg, CollabMessage(Detections.create([box(0, 0)]), None)])
    assert res.n_dropped == 1 and res.n_fused == 1
    assert len(res.detections) == 2
    order = np.argsort(res.detections.boxes[:, 0])
    np.testing.assert_allclose(res.detections.boxes[order, :2], world_now[:, :2], atol=1e-9)
    assert res.source[order].tolist() == [1, 1]  # the collaborator's better score wins
    wbf = late_fuse(ego, [msg], FusionConfig(method="wbf"))
    assert len(wbf.detections) == 2
    # without compensation the moving object would be 3 m behind: no overlap, a duplicate
    stale = late_fuse(ego, [CollabMessage(msg.detections, T)])
    assert len(stale.detections) == 3


def test_collaborator_velocities_from_own_tracks() -> None:
    # the collaborator drives at 5 m/s along x; an object ahead drives at 12 m/s along x
    period = 0.1
    history, odometry = [], []
    for k in range(3):
        t = -k * period
        own = se2_matrix(5.0 * t, 0.0, 0.0)  # T_world_from_collab at time t
        obj_world = np.array([box(20.0 + 12.0 * t, 3.0), box(-10.0, -4.0)])
        history.append(transform_boxes(se2_inverse(own), obj_world))
        odometry.append(own)
    odometry = [se2_inverse(odometry[0]) @ P for P in odometry]
    v = collaborator_velocities(history, odometry, period_s=period)
    np.testing.assert_allclose(v, [[12.0, 0.0], [0.0, 0.0]], atol=1e-9)


def test_bad_input() -> None:
    with pytest.raises(ValueError, match="method"):
        FusionConfig(method="mean")
    with pytest.raises(ValueError, match="iou_threshold"):
        FusionConfig(iou_threshold=1.0)
    with pytest.raises(ValueError, match="scores"):
        bev_nms([box(0, 0)], [0.1, 0.2])
    assert late_fuse(Detections.empty(), []).detections.boxes.shape == (0, 7)


def test_latency_and_velocities_are_validated() -> None:
    from freealign.fusion.late import compensate_latency

    boxes = np.array([[0.0, 0.0, 0.8, 4.5, 1.9, 1.6, 0.0]])
    for bad in (None, "x", float("inf"), True):
        with pytest.raises(ValueError, match="latency_s"):
            compensate_latency(boxes, np.zeros((1, 2)), bad)
    with pytest.raises(ValueError, match="velocities_mps"):
        compensate_latency(boxes, np.array([[np.inf, 0.0]]), 0.1)
    moved = compensate_latency(boxes, np.array([[2.0, -1.0]]), 0.5)
    np.testing.assert_allclose(moved[0, :2], [1.0, -0.5])
