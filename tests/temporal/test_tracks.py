"""tracks: frame-to-frame association and ground velocities from an agent's own buffer."""

from __future__ import annotations

import numpy as np
import pytest

from freealign.geometry import se2_inverse, se2_matrix, transform_boxes
from freealign.temporal.tracks import associate_frames, estimate_motion, estimate_velocities

PERIOD_S = 0.1


def _moving_world(seed: int, n: int = 12):
    rng = np.random.default_rng(seed)
    centres = []
    while len(centres) < n:
        p = rng.uniform(-40, 40, size=2)
        if all(np.hypot(*(p - q)) > 8.0 for q in centres):
            centres.append(p)
    boxes = np.zeros((n, 7))
    boxes[:, :2] = centres
    boxes[:, 3:6] = (4.5, 1.9, 1.6)
    boxes[:, 6] = rng.uniform(-np.pi, np.pi, n)
    velocity = rng.uniform(-12.0, 12.0, size=(n, 2))
    velocity[: n // 3] = 0.0
    return boxes, velocity


def _history(boxes, velocity, frames: int, seed: int):
    """The ego drives and turns; frame k (time -k * period) is in the ego's frame at k, boxes
    shuffled per frame. Returns history, odometry T_now_from_k, the per-frame orders."""
    rng = np.random.default_rng(seed + 100)
    poses = [se2_matrix(-9.0 * k * PERIOD_S, 0.5 * k * PERIOD_S, 0.05 * k) for k in range(frames)]
    history, orders = [], []
    for k, P in enumerate(poses):
        world = boxes.copy()
        world[:, :2] += velocity * (-k * PERIOD_S)
        order = rng.permutation(len(boxes))
        history.append(transform_boxes(se2_inverse(P), world)[order])
        orders.append(order)
    odometry = [se2_inverse(poses[0]) @ P for P in poses]
    return history, odometry, orders, poses


def test_associate_frames_is_the_gated_optimal_assignment():
    a = np.array([[0.0, 0.0], [3.0, 0.0], [10.0, 0.0]])
    b = np.array([[2.2, 0.0], [0.4, 0.0], [30.0, 0.0]])
    pairs = associate_frames(a, b, gate_m=1.0)
    assert pairs.tolist() == [[0, 1], [1, 0]]
    # the labels forbid the nearest pair
    pairs = associate_frames(a, b, gate_m=1.0, labels_a=[0, 1, 0], labels_b=[0, 0, 0])
    assert pairs.tolist() == [[0, 1]]
    assert associate_frames(a, np.zeros((0, 2)), gate_m=1.0).shape == (0, 2)


@pytest.mark.parametrize("seed", range(3))
def test_velocities_are_exact_for_constant_motion_under_ego_motion(seed):
    boxes, velocity = _moving_world(seed)
    history, odometry, orders, poses = _history(boxes, velocity, 5, seed)
    v = estimate_velocities(history, odometry, period_s=PERIOD_S, gate_m=2.0)
    # ground velocities expressed in the current frame's axes
    R_now = poses[0][:2, :2]
    expected = velocity[orders[0]] @ R_now  # R^T v for each row
    np.testing.assert_allclose(v, expected, atol=1e-9)


def test_tracks_follow_each_object_through_the_buffer():
    boxes, velocity = _moving_world(1)
    history, odometry, orders, _ = _history(boxes, velocity, 5, 1)
    index = estimate_motion(history, odometry, period_s=PERIOD_S, gate_m=2.0).track_index
    assert index.shape == (len(boxes), 5)
    for k in range(5):
        # the object behind current box i is orders[0][i]; in frame k it sits at position
        # where orders[k] == that object
        obj = orders[0]
        expected = np.argsort(orders[k])[obj]
        assert index[:, k].tolist() == expected.tolist()


def test_velocities_of_an_older_frame_use_newer_and_older_frames():
    boxes, velocity = _moving_world(2)
    history, odometry, orders, poses = _history(boxes, velocity, 5, 2)
    v = estimate_velocities(history, odometry, period_s=PERIOD_S, gate_m=2.0, frame=4)
    expected = velocity[orders[4]] @ poses[4][:2, :2]
    np.testing.assert_allclose(v, expected, atol=1e-9)


def test_a_box_without_a_track_has_nan_velocity():
    boxes, velocity = _moving_world(0)
    history, odometry, _orders, _ = _history(boxes, velocity, 3, 0)
    lone = np.array([[200.0, 200.0, 0.8, 4.5, 1.9, 1.6, 0.0]])
    history[0] = np.concatenate([history[0], lone])
    v = estimate_velocities(history, odometry, period_s=PERIOD_S)
    assert np.isnan(v[-1]).all()
    assert np.isfinite(v[:-1]).all()
    single = estimate_velocities(history[:1], odometry[:1], period_s=PERIOD_S)
    assert np.isnan(single).all()


def test_bad_inputs_raise_value_error():
    boxes, velocity = _moving_world(0)
    history, odometry, _, _ = _history(boxes, velocity, 3, 0)
    with pytest.raises(ValueError, match="history"):
        estimate_velocities([], [], period_s=PERIOD_S)
    with pytest.raises(ValueError, match="odometry"):
        estimate_velocities(history, odometry[:2], period_s=PERIOD_S)
    with pytest.raises(ValueError, match="period_s"):
        estimate_velocities(history, odometry, period_s=0.0)
    with pytest.raises(ValueError, match="frame"):
        estimate_velocities(history, odometry, period_s=PERIOD_S, frame=3)
    with pytest.raises(ValueError, match="gate_m"):
        associate_frames(np.zeros((1, 2)), np.zeros((1, 2)), gate_m=-1.0)


def test_uneven_frame_times_give_exact_velocities():
    boxes, velocity = _moving_world(3)
    times = np.array([0.0, -0.09, -0.21, -0.3])
    poses = [se2_matrix(9.0 * t, 0.0, 0.3 * t) for t in times]
    history = []
    for t, P in zip(times, poses):
        world = boxes.copy()
        world[:, :2] += velocity * t
        history.append(transform_boxes(se2_inverse(P), world))
    odometry = [se2_inverse(poses[0]) @ P for P in poses]
    v = estimate_velocities(history, odometry, times_s=times)
    np.testing.assert_allclose(v, velocity @ poses[0][:2, :2], atol=1e-9)
    with pytest.raises(ValueError, match="exactly one"):
        estimate_velocities(history, odometry, times_s=times, period_s=0.1)
    with pytest.raises(ValueError, match="decreasing"):
        estimate_velocities(history, odometry, times_s=times[::-1])


def test_a_track_that_jumps_between_objects_has_a_large_line_residual():
    boxes = np.zeros((2, 7))
    boxes[:, 3:6] = (4.5, 1.9, 1.6)
    boxes[1, 0] = 3.0
    still = np.eye(3)
    # frame 0: a parked car at x=0; frames 1-3: only a passing car, near it, then farther
    history = [boxes[:1].copy()]
    for x in (1.2, 3.0, 3.4):
        b = boxes[:1].copy()
        b[0, 0] = x
        history.append(b)
    motion = estimate_motion(history, [still] * 4, period_s=PERIOD_S, gate_m=2.0)
    assert motion.track_length[0] == 4
    assert motion.track_rmse_m[0] > 0.3
    smooth = [boxes[:1].copy() for _ in range(4)]
    for k, b in enumerate(smooth):
        b[0, 0] = -0.8 * k
    motion = estimate_motion(smooth, [still] * 4, period_s=PERIOD_S, gate_m=2.0)
    assert motion.track_rmse_m[0] == pytest.approx(0.0, abs=1e-12)
    np.testing.assert_allclose(motion.velocities[0], [8.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(motion.positions[0], [0.0, 0.0], atol=1e-9)


def test_non_sequence_history_raises_value_error():
    for bad in (5, None, "frames"):
        with pytest.raises(ValueError, match="history|odometry"):
            estimate_velocities(bad, [np.eye(3)], period_s=PERIOD_S)
