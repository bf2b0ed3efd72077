"""align_temporal / TemporalAligner: the lag and the pose from the ego's frame buffer."""

from __future__ import annotations

import numpy as np
import pytest

from freealign.geometry import se2_inverse, se2_matrix, transform_boxes
from freealign.metrics import pose_error
from freealign.temporal import TemporalAligner, align_temporal

PERIOD_S = 0.1


def _world(rng: np.random.Generator, n_static: int, n_moving: int):
    """Car-like boxes at least 6 m apart in a 100 m square; velocities (m/s) of the moving."""
    centres = []
    while len(centres) < n_static + n_moving:
        p = rng.uniform(-50, 50, size=2)
        if all(np.hypot(*(p - q)) > 6.0 for q in centres):
            centres.append(p)
    n = len(centres)
    boxes = np.zeros((n, 7))
    boxes[:, :2] = centres
    boxes[:, 3] = rng.uniform(3.8, 5.2, n)
    boxes[:, 4] = rng.uniform(1.7, 2.1, n)
    boxes[:, 5] = 1.6
    boxes[:, 6] = rng.uniform(-np.pi, np.pi, n)
    speed = np.zeros(n)
    speed[n_static:] = rng.uniform(8.0, 12.0, n_moving)
    return boxes, speed


def _at(boxes, speed, t):
    """The world at time t (s): moving boxes drive along their heading."""
    out = boxes.copy()
    out[:, 0] += speed * np.cos(boxes[:, 6]) * t
    out[:, 1] += speed * np.sin(boxes[:, 6]) * t
    return out


def _scenario(seed: int, lag: int, n_static: int = 10, n_moving: int = 10, frames: int = 5):
    rng = np.random.default_rng(seed)
    world, speed = _world(rng, n_static, n_moving)
    # the ego drives along +x at 10 m/s; pose at frame k (time -k * period)
    ego_pose = [se2_matrix(-10.0 * k * PERIOD_S, 0.0, 0.02 * k) for k in range(frames)]
    history = [transform_boxes(se2_inverse(P), _at(world, speed, -k * PERIOD_S))
               for k, P in enumerate(ego_pose)]
    odometry = [se2_inverse(ego_pose[0]) @ P for P in ego_pose]
    collab_pose = se2_matrix(15.0, -8.0, 1.1)
    collab = transform_boxes(se2_inverse(collab_pose), _at(world, speed, -lag * PERIOD_S))
    collab = collab[rng.permutation(len(collab))]
    return history, collab, odometry, se2_inverse(ego_pose[0]) @ collab_pose, ego_pose


@pytest.mark.parametrize("seed", range(3))
@pytest.mark.parametrize("lag", [0, 2, 4])
def test_recovers_the_planted_lag_and_pose(seed, lag):
    history, collab, odometry, T_true, _ = _scenario(seed, lag)
    res = align_temporal(history, collab, odometry, period_s=PERIOD_S)
    assert res.success, res.reason
    assert res.lag == lag
    assert res.clock_offset_s == pytest.approx(-lag * PERIOD_S)
    assert res.lag_observable
    dt, dr = pose_error(res.transform, T_true)
    assert dt < 0.05 and dr < 0.1
    assert res.lag_evidence.shape == (len(history),)


def test_static_scene_gives_the_pose_but_flags_the_lag_unobservable():
    history, collab, odometry, T_true, _ = _scenario(5, lag=3, n_static=14, n_moving=0)
    res = align_temporal(history, collab, odometry, period_s=PERIOD_S)
    assert res.success, res.reason
    assert not res.lag_observable
    dt, dr = pose_error(res.transform, T_true)
    assert dt < 0.05 and dr < 0.1


def test_unrelated_message_is_discarded():
    history, _, odometry, _, _ = _scenario(7, lag=0)
    other, _ = _world(np.random.default_rng(99), 15, 0)
    res = align_temporal(history, other, odometry, period_s=PERIOD_S)
    assert not res.success
    assert res.lag == -1 and np.isnan(res.clock_offset_s)
    assert res.reason.startswith("no_frame_aligns")
    np.testing.assert_array_equal(res.transform, np.eye(3))


def _streamed(history, ego_pose, buffer_size):
    """A TemporalAligner fed the history oldest first, each frame with T_prev_from_now."""
    stream = TemporalAligner(buffer_size=buffer_size, period_s=PERIOD_S)
    for k in range(len(history) - 1, -1, -1):
        step = None if k == len(history) - 1 else se2_inverse(ego_pose[k + 1]) @ ego_pose[k]
        stream.push_ego(history[k], step)
    return stream


def test_streaming_aligner_equals_the_function():
    history, collab, odometry, _, ego_pose = _scenario(11, lag=1)
    stream = _streamed(history, ego_pose, buffer_size=5)
    assert len(stream) == 5
    streamed = stream.align(collab)
    direct = align_temporal(history, collab, odometry, period_s=PERIOD_S)
    assert streamed.success and direct.success
    assert streamed.lag == direct.lag == 1
    np.testing.assert_allclose(streamed.transform, direct.transform, atol=1e-9)


def test_streaming_buffer_keeps_the_newest_frames():
    history, collab, _, _, ego_pose = _scenario(13, lag=0)
    stream = _streamed(history, ego_pose, buffer_size=2)
    assert len(stream) == 2
    res = stream.align(collab)
    assert res.success and res.lag == 0 and res.lag_evidence.shape == (2,)


def test_bad_inputs_raise_value_error():
    history, collab, odometry, _, _ = _scenario(17, lag=0)
    with pytest.raises(ValueError, match="ego_odometry"):
        align_temporal(history, collab, odometry[:-1])
    shifted = [se2_matrix(1.0, 0.0, 0.0)] + odometry[1:]
    with pytest.raises(ValueError, match=r"ego_odometry\[0\]"):
        align_temporal(history, collab, shifted)
    reflected = [np.diag([1.0, -1.0, 1.0])] + odometry[1:]
    with pytest.raises(ValueError):
        align_temporal(history, collab, reflected)
    with pytest.raises(ValueError, match="period_s"):
        align_temporal(history, collab, odometry, period_s=0.0)
    with pytest.raises(ValueError, match="ego_history"):
        align_temporal([], collab, [])
    with pytest.raises(ValueError, match="ego_labels_history"):
        align_temporal(history, collab, odometry, ego_labels_history=[None])
    stream = TemporalAligner()
    with pytest.raises(ValueError, match="push_ego"):
        stream.align(collab)
    stream.push_ego(history[0])
    with pytest.raises(ValueError, match="T_prev_from_now"):
        stream.push_ego(history[1], None)
    with pytest.raises(ValueError, match="buffer_size"):
        TemporalAligner(buffer_size=0)
