"""align_temporal / TemporalAligner: the lag and the pose from the ego's frame buffer."""

from __future__ import annotations

import numpy as np
import pytest

from freealign import AlignConfig
from freealign.geometry import pose_error, se2_inverse, se2_matrix, transform_boxes
from freealign.temporal.search import TemporalAligner, align_temporal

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


def test_streaming_aligner_reuses_its_tracks_only_while_the_buffer_stays():
    """Messages against one buffer share the buffer's own tracks; a new frame starts them
    afresh: every result equals the function's on the same frames."""
    history, _, odometry, _, ego_pose = _scenario(11, lag=0, frames=6)
    messages = [_scenario(11, lag=lag, frames=6)[1] for lag in (1, 3, 1)]
    stream = TemporalAligner(buffer_size=5, period_s=PERIOD_S)
    for k in range(5, 0, -1):  # frames 5 .. 1: the newest buffered frame is frame 1
        stream.push_ego(history[k], None if k == 5 else se2_inverse(ego_pose[k + 1]) @ ego_pose[k])
    n_constrained = 0
    for newest in (1, 0):
        if newest == 0:
            stream.push_ego(history[0], se2_inverse(ego_pose[1]) @ ego_pose[0])
        frames = history[newest:newest + 5]
        odo = [se2_inverse(odometry[newest]) @ T for T in odometry[newest:newest + 5]]
        for msg in messages:
            a, b = stream.align(msg), align_temporal(frames, msg, odo, period_s=PERIOD_S)
            assert (a.success, a.lag, a.reason) == (b.success, b.lag, b.reason)
            np.testing.assert_allclose(a.transform, b.transform, rtol=0, atol=1e-9)
            np.testing.assert_allclose(a.clock_offset_s, b.clock_offset_s, rtol=0, atol=1e-9)
            n_constrained += bool(a.success and np.isfinite(a.clock_offset_std_s))
    assert n_constrained >= 4  # the tracks entered most fits


def test_a_new_period_applies_from_the_next_message():
    """A buffer without timestamps is spaced by ``period_s``; setting it anew applies from the
    next message on, as a fresh aligner at that period (the buffer's tracks are derived again,
    not kept from the old spacing)."""
    history, _, _, _, ego_pose = _scenario(11, lag=0)
    msg = _scenario(11, lag=2)[1]
    stream = _streamed(history, ego_pose, buffer_size=5)
    before = stream.align(msg)
    stream.period_s = 2 * PERIOD_S
    after = stream.align(msg)
    fresh = _streamed(history, ego_pose, buffer_size=5)
    fresh.period_s = 2 * PERIOD_S
    expected = fresh.align(msg)
    assert stream.period_s == 2 * PERIOD_S
    assert after.success and expected.success and before.success
    assert after.clock_offset_s == expected.clock_offset_s != before.clock_offset_s
    assert after.clock_offset_std_s == expected.clock_offset_std_s
    with pytest.raises(ValueError, match="period_s"):
        stream.period_s = 0.0


def test_the_tracks_gate_spans_the_longest_step_between_frames():
    """Unevenly spaced frames (one step of 0.5 s, three of 0.1 s): a car at 14 m/s moves 7 m
    over the long step, beyond the gate of the mean step (20 m/s x 0.2 s = 4 m) and within
    that of the longest (10 m); its track spans the buffer and gives its velocity."""
    from freealign.graph import build_graph
    from freealign.temporal.search import _EgoFrames

    times = np.array([0.0, -0.5, -0.6, -0.7, -0.8])
    parked = np.array([[30.0, 20.0, 0.0, 4.5, 1.9, 1.6, 0.0],
                       [-30.0, 25.0, 0.0, 4.5, 1.9, 1.6, 0.3]])
    frames = []
    for t in times:
        car = np.array([[14.0 * t, 0.0, 0.0, 4.5, 1.9, 1.6, 0.0]])
        frames.append(build_graph(np.concatenate([car, parked])))
    ego = _EgoFrames(frames, [np.eye(3)] * len(times), times)
    motion = ego.motion(0)
    assert motion.track_length.tolist() == [5, 5, 5]
    np.testing.assert_allclose(motion.velocities[0], [14.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(motion.velocities[1:], 0.0, atol=1e-9)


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


@pytest.mark.parametrize(("lag", "frame"), [(0.3, 0), (2.0, 2), (2.4, 2), (3.6, 4)])
def test_sub_frame_offset_is_recovered_between_frames(lag, frame):
    history, collab, odometry, T_true, _ = _scenario(21, lag)
    res = align_temporal(history, collab, odometry, period_s=PERIOD_S)
    assert res.success, res.reason
    assert res.lag == frame and res.lag_observable
    # noise-free planted motion: the fit is exact; the within-frame prior (29 ms) shrinks it
    # toward the frame by std^2 / (std^2 + prior^2) of the offset, under 2 % here
    assert res.clock_offset_std_s < 0.1 * PERIOD_S
    assert res.clock_offset_s == pytest.approx(-lag * PERIOD_S, abs=0.02 * PERIOD_S)
    dt, dr = pose_error(res.transform, T_true)
    assert dt < 1e-6 and dr < 1e-6


def test_objects_moving_together_carry_no_timing_information():
    rng = np.random.default_rng(3)
    world, _ = _world(rng, 0, 14)
    # one common velocity: the message's age is indistinguishable from a pose change
    velocity = np.array([8.0, 3.0])
    poses = [se2_matrix(-10.0 * k * PERIOD_S, 0.0, 0.0) for k in range(5)]

    def at(t):
        out = world.copy()
        out[:, :2] += velocity * t
        return out

    history = [transform_boxes(se2_inverse(P), at(-k * PERIOD_S)) for k, P in enumerate(poses)]
    odometry = [se2_inverse(poses[0]) @ P for P in poses]
    collab_pose = se2_matrix(12.0, 5.0, 0.4)
    collab = transform_boxes(se2_inverse(collab_pose), at(-2.3 * PERIOD_S))
    res = align_temporal(history, collab, odometry, period_s=PERIOD_S)
    assert res.success, res.reason
    assert not res.lag_observable
    assert res.clock_offset_std_s == np.inf


@pytest.mark.parametrize("seed", range(6))
def test_a_weak_motion_constraint_reports_the_buffer_spread(seed):
    # one object at 1 m/s among twelve parked, 0.1 m noise on every centre: the sub-frame fit
    # is finite but far wider than a frame, so the lag is a guess; the reported standard
    # deviation must not shrink to one frame's period (the guess is often a neighbour)
    rng = np.random.default_rng(seed)
    world, speed = _world(rng, 12, 1)
    speed[-1] = 1.0
    poses = [se2_matrix(-10.0 * k * PERIOD_S, 0.0, 0.0) for k in range(5)]

    def noisy(boxes):
        out = boxes.copy()
        out[:, :2] += rng.normal(0.0, 0.1, (len(boxes), 2))
        return out

    history = [noisy(transform_boxes(se2_inverse(P), _at(world, speed, -k * PERIOD_S)))
               for k, P in enumerate(poses)]
    odometry = [se2_inverse(poses[0]) @ P for P in poses]
    collab_pose = se2_matrix(12.0, 5.0, 0.4)
    collab = noisy(transform_boxes(se2_inverse(collab_pose), _at(world, speed, -2 * PERIOD_S)))
    res = align_temporal(history, collab, odometry, period_s=PERIOD_S)
    assert res.success, res.reason
    assert not res.lag_observable
    assert np.isfinite(res.clock_offset_std_s)
    times = -PERIOD_S * np.arange(5)
    # two standard deviations reach every buffered frame, the true one (lag 2) included
    assert 2.0 * res.clock_offset_std_s >= np.abs(times - res.clock_offset_s).max()


def test_motion_overruled_by_the_frame_evidence_is_not_observable(monkeypatch):
    # a message 0.3 frames old: the objects' motion names frame 0; when another frame's
    # evidence beats it by more than LAG_MARGIN_NATS the lag is reported as a guess (the
    # pose, lag and offset unchanged)
    from freealign.temporal import search

    history, collab, odometry, _, _ = _scenario(21, 0.3)
    agreed = align_temporal(history, collab, odometry, period_s=PERIOD_S)
    assert agreed.success and agreed.lag == 0 and agreed.lag_observable
    assert agreed.clock_offset_std_s < 0.1 * PERIOD_S  # the motion decided
    assert agreed.lag_evidence[0] >= agreed.lag_evidence.max() - search.LAG_MARGIN_NATS

    measured = search._Buffer.evidence

    def overruled(self, first):
        measured(self, first)  # keeps the moved poses the frames are judged on
        ev = np.zeros(len(self))
        ev[3] = search.LAG_MARGIN_NATS + 1.0  # frame 3 leads the motion's frame 0
        return ev

    monkeypatch.setattr(search._Buffer, "evidence", overruled)
    res = align_temporal(history, collab, odometry, period_s=PERIOD_S)
    assert res.success and not res.lag_observable
    assert res.lag == agreed.lag and res.clock_offset_s == agreed.clock_offset_s
    np.testing.assert_allclose(res.transform, agreed.transform)
    times = -PERIOD_S * np.arange(5)
    assert 2.0 * res.clock_offset_std_s >= np.abs(times - res.clock_offset_s).max()


def test_static_scene_offset_has_infinite_uncertainty():
    history, collab, odometry, _, _ = _scenario(5, lag=3, n_static=14, n_moving=0)
    res = align_temporal(history, collab, odometry, period_s=PERIOD_S)
    assert res.success and res.clock_offset_std_s == np.inf


def test_uneven_ego_timestamps_are_used():
    rng = np.random.default_rng(8)
    world, speed = _world(rng, 8, 10)
    times = np.array([10.0, 9.88, 9.81, 9.69, 9.6])  # the ego's own clock
    poses = [se2_matrix(10.0 * (t - times[0]), 0.0, 0.0) for t in times]
    history = [transform_boxes(se2_inverse(P), _at(world, speed, t - times[0]))
               for t, P in zip(times, poses)]
    odometry = [se2_inverse(poses[0]) @ P for P in poses]
    collab = transform_boxes(se2_inverse(se2_matrix(10.0, -4.0, 0.7)),
                             _at(world, speed, 9.84 - times[0]))
    res = align_temporal(history, collab, odometry, ego_times_s=times)
    assert res.success and res.lag == 2
    assert res.clock_offset_s == pytest.approx(9.84 - 10.0, abs=0.002)
    stream = TemporalAligner(buffer_size=5)
    for k in range(4, -1, -1):
        step = None if k == 4 else se2_inverse(poses[k + 1]) @ poses[k]
        stream.push_ego(history[k], step, timestamp_s=times[k])
    streamed = stream.align(collab)
    assert streamed.clock_offset_s == pytest.approx(res.clock_offset_s, abs=1e-9)
    with pytest.raises(ValueError, match="timestamp_s"):
        stream.push_ego(history[0], np.eye(3), timestamp_s=times[0])
    with pytest.raises(ValueError, match="times_s"):
        align_temporal(history, collab, odometry, ego_times_s=times[::-1])


def test_a_reported_pose_is_checked_in_the_temporal_search():
    history, collab, odometry, T_true, _ = _scenario(4, lag=1)
    good = align_temporal(history, collab, odometry, prior=T_true)
    spoofed = align_temporal(history, collab, odometry, prior=T_true @ se2_matrix(35, 0, 0))
    assert good.prior_check.verdict == "consistent"
    assert spoofed.prior_check.verdict == "attacked"
    np.testing.assert_array_equal(good.transform, spoofed.transform)
    gated = align_temporal(history, collab, odometry, prior=T_true,
                           config=AlignConfig(prior_gate_m=3.0))
    assert gated.success and gated.lag == 1
    np.testing.assert_allclose(gated.transform, good.transform, atol=1e-6)


def test_each_buffered_frame_raises_the_evidence_thresholds_by_ln_l():
    from freealign.temporal.search import _corrected

    cfg = AlignConfig()
    assert _corrected(cfg, 1) is cfg
    five = _corrected(cfg, 5).acceptance
    assert five.min_margin == pytest.approx(cfg.acceptance.min_margin + np.log(5))
    assert five.min_log_likelihood_ratio == pytest.approx(
        cfg.acceptance.min_log_likelihood_ratio + np.log(5))


def test_the_corrected_configuration_is_made_once_per_configuration_and_buffer():
    """Every message of a stream gets the same corrected configuration object, so its levels
    are derived once; an equal but distinct configuration, or another buffer length, gets its
    own, and short-lived configurations each get theirs (the raise is kept on the
    configuration, AlignConfig.raised_by)."""
    from freealign.temporal.search import _corrected

    cfg = AlignConfig(centre_noise_m=0.11)
    five = _corrected(cfg, 5)
    assert _corrected(cfg, 5) is five
    assert _corrected(cfg, 4) is not five
    assert _corrected(cfg, 4).acceptance.min_margin == pytest.approx(
        cfg.acceptance.min_margin + np.log(4))
    twin = AlignConfig(centre_noise_m=0.11)
    assert _corrected(twin, 5) is not five and _corrected(twin, 5) == five
    for k in range(100):  # short-lived configurations, ids reused
        other = AlignConfig(centre_noise_m=0.1 + 0.001 * k)
        assert _corrected(other, 5).centre_noise_m == other.centre_noise_m
    again = _corrected(cfg, 5)
    assert again == five and _corrected(cfg, 5) is again


def test_the_frame_the_lag_names_is_refined_not_searched_again(monkeypatch):
    # frame 0 aligns on the static objects; the moving ones name frame 4: the pose is moved
    # there and refined, without a second search
    from freealign.temporal import search

    calls = []
    original = search.align_graphs

    def counting(*args, **kwargs):
        calls.append(1)
        return original(*args, **kwargs)

    monkeypatch.setattr(search, "align_graphs", counting)
    history, collab, odometry, T_true, _ = _scenario(0, lag=4)
    res = align_temporal(history, collab, odometry, period_s=PERIOD_S)
    assert res.success, res.reason
    assert res.lag == 4 and res.matched_frame == 4
    assert len(calls) == 1
    dt, dr = pose_error(res.transform, T_true)
    assert dt < 0.05 and dr < 0.1


@pytest.mark.parametrize("std_s, refit_std_s, lead, matched, observable", [
    (0.04, 0.04, 5.0, 2, False),  # a weak constraint names frame 2; the lag is a guess
    (0.06, 0.06, 5.0, 0, False),  # beyond MOTION_DECIDES_STD_S the evidence names frame 0
    (0.04, 0.01, 5.0, 2, False),  # tight at frame 2, but frame 0's evidence rules it out
    (0.04, 0.01, 2.0, 2, True),   # tight at frame 2 and not ruled out: observable
])
def test_a_weak_motion_constraint_names_the_frame_over_the_evidence(
        monkeypatch, std_s, refit_std_s, lead, matched, observable):
    """Every frame of a static scene aligns. The frame-level evidence favours frame 0 by
    ``lead`` nats; the sub-frame fit against frame 0 puts the message at frame 2 with a
    standard deviation above a quarter period, and the fit against frame 2 has
    ``refit_std_s``. Up to MOTION_DECIDES_STD_S (50 ms) the fit names the matched frame,
    beyond it the evidence does; the lag is observable only as when the motion constrains the
    offset: a tight fit at the frame it names, which the evidence does not rule out
    (LAG_MARGIN_NATS)."""
    from freealign.temporal import search
    from freealign.temporal.subframe import SubframeFit

    assert search.OBSERVABLE_STD_PERIODS * PERIOD_S < 0.04 <= search.MOTION_DECIDES_STD_S < 0.06
    assert 0.01 <= search.OBSERVABLE_STD_PERIODS * PERIOD_S
    assert 2.0 < search.LAG_MARGIN_NATS < 5.0
    history, collab, odometry, _, _ = _scenario(5, lag=2, n_static=14, n_moving=0)
    times = -PERIOD_S * np.arange(len(history))

    def fit_at_frame_2(buf, k):
        pose = (buf.judged(k) if buf.first >= 0 else buf.results[k]).transform
        return SubframeFit(delta_s=float(times[2] - times[k]),
                           std_s=std_s if k == 0 else refit_std_s, transform=pose, n_used=6)

    original = search._Buffer.evidence

    def evidence_favouring_frame_0(buf, first):
        evidence = original(buf, first)
        assert np.ptp(evidence) < 0.5  # the static scene's frames are alike
        return np.where(np.arange(len(evidence)) == 0, evidence.max() + lead, evidence)

    monkeypatch.setattr(search._Buffer, "subframe", fit_at_frame_2)
    monkeypatch.setattr(search._Buffer, "evidence", evidence_favouring_frame_0)
    res = align_temporal(history, collab, odometry, period_s=PERIOD_S)
    assert res.success, res.reason
    assert res.matched_frame == matched
    assert res.lag_observable == observable


def test_the_named_frame_is_judged_at_the_level_that_accepted(monkeypatch):
    # 0.25 m of centre noise on the message against a first level of 0.05 m: only a later
    # level of the noise ladder accepts, and the frame the lag names must be judged at that
    # level too (at the first level its residuals fail)
    from freealign.temporal import search

    history, collab, odometry, T_true, _ = _scenario(3, lag=4)
    noisy = collab.copy()
    noisy[:, :2] += np.random.default_rng(3).normal(0.0, 0.25, (len(collab), 2))
    cfg = AlignConfig(centre_noise_m=0.05)
    res = align_temporal(history, noisy, odometry, period_s=PERIOD_S, config=cfg)
    assert res.success, res.reason
    assert res.evidence.noise_m > cfg.centre_noise_m
    assert res.matched_frame == 4 and res.lag == 4
    dt, _ = pose_error(res.transform, T_true)
    assert dt < 0.5
    monkeypatch.setattr(search, "accepting_level", lambda cfg, result: cfg)
    at_first = align_temporal(history, noisy, odometry, period_s=PERIOD_S, config=cfg)
    assert at_first.matched_frame != 4  # judged at the first level, frame 4 does not pass


def test_boxes_seen_twice_count_once_in_the_temporal_search():
    """Every collaborator box sent twice, the copy (appended) the more confident, and in every
    ego frame a more confident copy of a different half of its boxes put first: the search is
    the one without copies, function and stream alike, and its matches name the rows given
    (the kept copies' on both sides, in the frame matched)."""
    history, collab, odometry, _, ego_pose = _scenario(13, lag=1)
    n = len(collab)
    plain = align_temporal(history, collab, odometry, period_s=PERIOD_S,
                           ego_scores_history=[np.full(len(b), 0.9) for b in history],
                           collab_scores=np.full(n, 0.5))
    assert plain.success, plain.reason
    rng = np.random.default_rng(0)
    copied = [np.sort(rng.choice(len(b), len(b) // 2, replace=False)) for b in history]
    doubled = [np.vstack([b[c], b]) for b, c in zip(history, copied, strict=True)]
    doubled_scores = [np.r_[np.full(len(c), 0.95), np.full(len(b), 0.9)]
                      for b, c in zip(history, copied, strict=True)]
    sent = np.vstack([collab, collab])
    sent_scores = np.r_[np.full(n, 0.5), np.full(n, 0.9)]
    twice = align_temporal(doubled, sent, odometry, period_s=PERIOD_S,
                           ego_scores_history=doubled_scores, collab_scores=sent_scores)
    stream = TemporalAligner(buffer_size=5, period_s=PERIOD_S)
    for k in range(len(history) - 1, -1, -1):
        step = None if k == len(history) - 1 else se2_inverse(ego_pose[k + 1]) @ ego_pose[k]
        stream.push_ego(doubled[k], step, scores=doubled_scores[k])
    streamed = stream.align(sent, scores=sent_scores)
    for res in (twice, streamed):
        assert res.success and res.lag == plain.lag == 1
        assert res.matched_frame == plain.matched_frame
        np.testing.assert_allclose(res.transform, plain.transform, atol=1e-9)
        c = copied[res.matched_frame]
        # row r of the frame given: a copy of box c[r] (r < len(c)), else box r - len(c)
        given = np.where(res.matches[:, 0] < len(c), c[np.minimum(res.matches[:, 0], len(c) - 1)],
                         res.matches[:, 0] - len(c))
        assert not np.isin(res.matches[:, 0] - len(c), c).any()
        assert (res.matches[:, 1] >= n).all()
        assert (sorted(zip(given.tolist(), (res.matches[:, 1] - n).tolist()))
                == sorted(map(tuple, plain.matches.tolist())))
