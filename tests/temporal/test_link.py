"""LinkTracker: evidence over a link's stream, on planted streams with known odometry."""

from __future__ import annotations

import numpy as np
import pytest
from real_data import real_data_folder

from freealign import AlignConfig, LinkConfig, LinkResult, LinkTracker
from freealign.datasets import load_v2xsim
from freealign.evaluation.planted import make_layout
from freealign.geometry import pose_error, se2_inverse, se2_matrix, transform_boxes

RANGE_M = 40.0


def _view(world: np.ndarray, pose: np.ndarray, rng: np.random.Generator, noise_m: float,
          miss: float = 0.0) -> np.ndarray:
    """The boxes of ``world`` within ``RANGE_M`` of an agent at ``pose``, in its frame; each
    missed with probability ``miss``."""
    local = transform_boxes(se2_inverse(pose), world)
    local = local[np.hypot(local[:, 0], local[:, 1]) <= RANGE_M]
    if miss > 0.0:
        local = local[rng.random(len(local)) >= miss]
    local[:, :2] += rng.normal(0.0, noise_m, size=(len(local), 2))
    return local[rng.permutation(len(local))]


def _stream(seed: int, frames: int, *, noise_m: float = 0.05, n_objects: int = 30,
            miss: float = 0.0):
    """Ego and collaborator driving through one world of ``n_objects`` parked cars: per frame
    the two views (each box missed with probability ``miss``), both true poses (world from
    agent)."""
    rng = np.random.default_rng(seed)
    world = make_layout(n_objects, rng, 100.0)
    out = []
    for t in range(frames):
        P_ego = se2_matrix(-30.0 + 1.5 * t, -5.0, 0.3 + 0.004 * t)
        P_col = se2_matrix(20.0 - 1.2 * t, 8.0 + 0.3 * t, 2.5 - 0.003 * t)
        out.append((_view(world, P_ego, rng, noise_m, miss), _view(world, P_col, rng, noise_m,
                                                                   miss), P_ego, P_col))
    return out


def _run(tracker: LinkTracker, stream, *, drift=None, ego_jump=None, motions=None
         ) -> list[tuple[LinkResult, np.ndarray]]:
    """Feed ``stream``; ``drift``: per-frame odometry noise (m, deg) as a random walk;
    ``ego_jump``: {frame: extra (3, 3)} composed into the ego's motion there; ``motions``:
    {frame: (ego_motion, collab_motion)} replacing them. Returns (result, true T) per frame."""
    rng = np.random.default_rng(7)
    results = []
    prev = None
    for t, (ego, col, P_ego, P_col) in enumerate(stream):
        m_ego = m_col = None
        if prev is not None:
            m_ego = se2_inverse(prev[0]) @ P_ego
            m_col = se2_inverse(prev[1]) @ P_col
            if drift is not None:
                m_ego = m_ego @ se2_matrix(*rng.normal(0, drift[0], 2),
                                           np.radians(rng.normal(0, drift[1])))
                m_col = m_col @ se2_matrix(*rng.normal(0, drift[0], 2),
                                           np.radians(rng.normal(0, drift[1])))
            if ego_jump is not None and t in ego_jump:
                m_ego = m_ego @ ego_jump[t]
            if motions is not None and t in motions:
                m_ego, m_col = motions[t]
        res = tracker.update(ego, col, ego_motion=m_ego, collab_motion=m_col,
                             timestamp_s=0.2 * t)
        results.append((res, se2_inverse(P_ego) @ P_col))
        prev = (P_ego, P_col)
    return results


def _wrong(res: LinkResult, T_true: np.ndarray) -> bool:
    return res.success and pose_error(res.transform, T_true)[0] > 3.0


def test_planted_stream_is_accepted_within_two_frames_and_stays_right():
    results = _run(LinkTracker(), _stream(0, 15))
    assert results[0][0].success or results[1][0].success
    for t, (res, T_true) in enumerate(results[2:], start=2):
        assert res.success, (t, res.reason)
        dt, dyaw = pose_error(res.transform, T_true)
        assert dt < 0.3 and dyaw < 1.0, (t, dt, dyaw)
        assert res.frames_tracked >= 2
        assert res.evidence is not None and res.evidence.n_objects >= 3


def test_boxes_seen_twice_count_once_over_the_stream():
    """A copy of every other box in both views each frame (appended: the first is kept): the
    link's evidence is the one without copies, frame by frame; searched with every copy, the
    copies count against the right pose."""
    stream = _stream(2, 8)
    doubled = [(np.vstack([e, e[::2]]), np.vstack([c, c[::2]]), pe, pc)
               for e, c, pe, pc in stream]
    plain = _run(LinkTracker(), stream)
    twice = _run(LinkTracker(), doubled)
    every = _run(LinkTracker(LinkConfig(align=AlignConfig(duplicate_fraction=None))), doubled)
    for t, ((a, _), (b, _), (c, _)) in enumerate(zip(plain, twice, every, strict=True)):
        assert a.success == b.success and a.reason == b.reason, t
        np.testing.assert_allclose(b.transform, a.transform, atol=1e-9)
        if a.evidence is not None:
            assert b.evidence.evidence_nats == pytest.approx(a.evidence.evidence_nats), t
            assert c.evidence.frame_evidence_nats < b.evidence.frame_evidence_nats, t


def test_odometry_drift_is_tolerated():
    """0.02 m per axis and 0.05 deg per frame of random-walk drift on both odometries."""
    results = _run(LinkTracker(), _stream(1, 25), drift=(0.02, 0.05))
    for t, (res, T_true) in enumerate(results[2:], start=2):
        assert res.success, (t, res.reason)
        assert pose_error(res.transform, T_true)[0] < 0.5


def test_a_planted_false_hypothesis_is_dropped():
    """Frame 0 carries a perfect coincidence: the collaborator's message is a copy of the ego's
    own boxes under a false pose (the single-frame test cannot tell). From frame 1 on the
    messages are true; the carried false pose is contradicted, never reported again, dropped
    with a reason, and the true pose is accepted."""
    stream = _stream(2, 12)
    ego0, _, P_ego0, P_col0 = stream[0]
    T_false = se2_matrix(6.0, -4.0, 0.4) @ se2_inverse(P_ego0) @ P_col0
    stream[0] = (ego0, transform_boxes(se2_inverse(T_false), ego0), P_ego0, P_col0)
    results = _run(LinkTracker(), stream)
    first = results[0][0]
    assert first.success and pose_error(first.transform, T_false)[0] < 0.1  # the planted lie
    cfg = LinkConfig()
    wrong = [t for t, (res, T_true) in enumerate(results) if _wrong(res, T_true)]
    assert wrong == [0]
    assert len(wrong) <= cfg.drop_after_frames
    assert any(res.dropped is not None and "dropped" in res.dropped for res, _ in results)
    for t, (res, T_true) in enumerate(results[3:], start=3):
        assert res.success and pose_error(res.transform, T_true)[0] < 0.3, (t, res.reason)


def test_static_repetition_does_not_accumulate_evidence():
    """Neither agent moves and nothing moves: the same weak coincidence seen 30 times is one
    observation. Its evidence stays that of one frame and never crosses the threshold."""
    rng = np.random.default_rng(3)
    ego = np.array([[0.0, 0.0, 0.8, 2.0, 1.8, 1.6, 0.0],
                    [7.0, 1.0, 0.8, 2.0, 1.8, 1.6, 0.5],
                    [60.0, 40.0, 0.8, 4.5, 1.9, 1.6, 0.2]])
    T_false = se2_matrix(-12.0, 5.0, 0.7)
    collab_true = transform_boxes(se2_inverse(T_false), ego[:2])
    collab_true[:, 3:6] += [[0.4, 0.1, 0.0], [-0.3, 0.2, 0.0]]
    far = np.array([[-70.0, -50.0, 0.8, 4.4, 1.9, 1.6, 1.0]])
    tracker = LinkTracker()
    frame_evidence, evidence = [], []
    for t in range(30):
        collab = np.concatenate([collab_true, far])
        collab[:2, :2] += rng.normal(0.0, 0.15, size=(2, 2))
        res = tracker.update(ego, collab, ego_motion=None if t == 0 else np.eye(3),
                             collab_motion=None if t == 0 else np.eye(3))
        assert not res.success, (t, res.reason)
        assert res.evidence is not None
        frame_evidence.append(res.evidence.frame_evidence_nats)
        evidence.append(res.evidence.evidence_nats)
    # the coincidence is real evidence on every frame: summed over frames it would be accepted
    assert min(frame_evidence) > 0.0
    assert sum(frame_evidence) > 10 * LinkConfig().min_evidence_nats
    assert max(evidence) <= max(frame_evidence) + 1e-6


def test_relocalization_jump_drops_and_reacquires():
    stream = _stream(4, 20)
    jump = {10: se2_matrix(8.0, -3.0, np.radians(20.0))}
    results = _run(LinkTracker(), stream, ego_jump=jump)
    assert all(res.success for res, _ in results[2:10])
    assert not any(_wrong(res, T_true) for res, T_true in results)
    assert any(res.dropped is not None for res, _ in results[10:13])
    for t, (res, T_true) in enumerate(results[12:], start=12):
        assert res.success and pose_error(res.transform, T_true)[0] < 0.3, (t, res.reason)


@pytest.mark.parametrize("bad", ["nan", "far"])
def test_nan_or_implausible_motion_resets_with_a_reason(bad):
    stream = _stream(5, 14)
    P_e, P_c = stream[7][2], stream[8][2]
    motion = (np.full((3, 3), np.nan) if bad == "nan"
              else se2_matrix(10_000.0, 0.0, 0.0) @ se2_inverse(P_e) @ P_c)
    results = _run(LinkTracker(), stream, motions={8: (motion, np.eye(3))})
    res = results[8][0]
    assert res.dropped is not None and res.dropped.startswith("reset: ego_motion")
    assert ("not finite" in res.dropped) if bad == "nan" else ("max_motion_m" in res.dropped)
    assert res.frames_tracked <= 1  # nothing carried over the reset
    assert not any(_wrong(r, T_true) for r, T_true in results)
    assert all(r.success for r, _ in results[10:])


def test_a_gap_in_timestamps_starts_afresh():
    stream = _stream(6, 6)
    tracker = LinkTracker(LinkConfig(max_gap_s=1.0))
    prev = None
    for t, (ego, col, P_e, P_c) in enumerate(stream):
        m = (None, None) if prev is None else (se2_inverse(prev[0]) @ P_e,
                                               se2_inverse(prev[1]) @ P_c)
        res = tracker.update(ego, col, ego_motion=m[0], collab_motion=m[1],
                             timestamp_s=0.2 * t + (5.0 if t >= 4 else 0.0))
        prev = (P_e, P_c)
        if t == 4:
            assert res.dropped is not None and "max_gap_s" in res.dropped
            assert res.frames_tracked <= 1


def test_bad_input_raises_value_error_naming_the_argument():
    ego, col, _, _ = _stream(0, 1)[0]
    tracker = LinkTracker()
    kw = {"ego_motion": None, "collab_motion": None}
    with pytest.raises(ValueError, match="ego_boxes"):
        tracker.update(ego[:, :6], col, **kw)
    bad = col.copy()
    bad[0, 0] = np.nan
    with pytest.raises(ValueError, match="collab_boxes"):
        tracker.update(ego, bad, **kw)
    with pytest.raises(ValueError, match="ego_labels"):
        tracker.update(ego, col, ego_labels=np.zeros(len(ego) + 1, dtype=int), **kw)
    with pytest.raises(ValueError, match="collab_scores"):
        tracker.update(ego, col, collab_scores=np.ones(len(col) - 1), **kw)
    with pytest.raises(ValueError, match="ego_motion"):
        tracker.update(ego, col, ego_motion=np.eye(2), collab_motion=None)
    with pytest.raises(ValueError, match="collab_motion"):
        tracker.update(ego, col, ego_motion=None, collab_motion=np.ones((3, 3)))
    with pytest.raises(ValueError, match="timestamp_s"):
        tracker.update(ego, col, timestamp_s=float("nan"), **kw)
    with pytest.raises(ValueError, match="config"):
        LinkTracker(config="fast")
    with pytest.raises(ValueError, match="window_frames"):
        LinkConfig(window_frames=0)
    with pytest.raises(ValueError, match="keep_margin_nats"):
        LinkConfig(min_margin_nats=3.0, keep_margin_nats=5.0)
    # nothing above was taken in: the tracker starts afresh and accepts a good frame
    assert tracker.update(ego, col, **kw).n_hypotheses >= 1


def test_the_link_estimates_its_detectors_noise():
    """0.12 m of per-axis noise on both sides: the residuals of the accepted frames move the
    link's noise estimate from the 0.1 m prior to the planted level."""
    results = _run(LinkTracker(), _stream(21, 40, noise_m=0.12))
    accepted = [r for r, _ in results if r.success]
    assert len(accepted) >= 30
    assert results[0][0].noise_m == pytest.approx(0.1, abs=0.05)
    assert results[-1][0].noise_m == pytest.approx(0.12, rel=0.2)
    clean = _run(LinkTracker(), _stream(21, 40, noise_m=0.02))
    assert clean[-1][0].noise_m < 0.06


def test_a_noisy_link_is_tracked_at_its_own_noise():
    """0.5 m of per-axis noise on both sides of a street of 20 parked cars: a tracker that works
    at the link's estimated noise (``calibrate_noise``) accepts more frames than one held at
    the 0.1 m default, none of them wrong (the miss rate held at its prior in both, since
    matches lost to a noise model too narrow count as misses); on a clean link it stays at the
    default."""
    right = {False: 0, True: 0}
    for seed in range(4):
        stream = _stream(30 + seed, 30, noise_m=0.5, n_objects=20)
        for calibrate in (False, True):
            results = _run(LinkTracker(LinkConfig(calibrate_noise=calibrate,
                                                  calibrate_miss_rate=False)), stream)
            right[calibrate] += sum(r.success and pose_error(r.transform, T)[0] <= 3.0
                                    for r, T in results)
            assert not any(_wrong(r, T) for r, T in results)
    assert right[True] >= right[False] + 8
    clean = LinkTracker(LinkConfig(calibrate_noise=True))
    _run(clean, _stream(21, 20, noise_m=0.02))
    assert clean._working_config() is clean.config.align  # never left the 0.1 m default
    with pytest.raises(ValueError, match="calibrate_noise"):
        LinkConfig(calibrate_noise=1)


def test_a_link_whose_detectors_miss_boxes_is_weighed_at_its_own_miss_rate():
    """Each agent misses 60 % of the boxes in its view: the boxes one should have seen under
    the accepted poses move the link's miss rate from the 0.135 prior towards the planted
    level, and a tracker that weighs unexplained boxes at it (``calibrate_miss_rate``) accepts
    more frames than one held at the prior, none of them wrong; on a link that misses
    nothing it stays at the prior."""
    right = {False: 0, True: 0}
    for seed in range(4):
        stream = _stream(40 + seed, 30, miss=0.6, n_objects=40)
        for calibrate in (False, True):
            results = _run(LinkTracker(LinkConfig(calibrate_miss_rate=calibrate)), stream)
            right[calibrate] += sum(r.success and pose_error(r.transform, T)[0] <= 3.0
                                    for r, T in results)
            assert not any(_wrong(r, T) for r, T in results)
            assert results[0][0].miss_rate == pytest.approx(0.135, abs=0.1)
            assert results[-1][0].miss_rate > 0.4
    assert right[True] >= right[False] + 5
    clean = LinkTracker()
    results = _run(clean, _stream(21, 20, noise_m=0.02))
    assert results[-1][0].miss_rate < 0.05
    assert clean._working_config() is clean.config.align  # never left the prior
    with pytest.raises(ValueError, match="calibrate_miss_rate"):
        LinkConfig(calibrate_miss_rate=1)
    for bad in (0.1, 0.69, 0.9, True):
        with pytest.raises(ValueError, match="max_miss_rate"):
            LinkConfig(max_miss_rate=bad)


def test_the_miss_rate_counts_still_boxes_only():
    """The collaborator never reports 14 of the 28 cars around it. Parked, they are misses, and
    the link's miss rate rises; driving, they are left out of it (a replayed message leaves
    exactly the moving objects unexplained), and the rate stays near its prior."""
    rates = {}
    for moving in (False, True):
        rng = np.random.default_rng(9)
        world = make_layout(28, rng, 40.0)
        velocity = np.zeros((28, 2))
        if moving:
            velocity[14:] = [1.5, 0.0]
        P_ego, P_col = se2_matrix(-6.0, -4.0, 0.2), se2_matrix(6.0, 5.0, 2.9)
        stream = []
        for t in range(12):
            now = world.copy()
            now[:, :2] += t * velocity
            stream.append((_view(now, P_ego, rng, 0.05), _view(now[:14], P_col, rng, 0.05),
                           P_ego, P_col))
        results = _run(LinkTracker(), stream)
        assert all(r.success and pose_error(r.transform, T)[0] < 0.3 for r, T in results[1:])
        rates[moving] = results[-1][0].miss_rate
    assert rates[False] > 0.25, rates
    assert rates[True] < 0.135, rates


def test_a_moving_object_followed_across_the_window_counts_once():
    """Six cars driving along with both agents, seen in every frame: each is one object of the
    evidence however many frames saw it (``track_objects``); counted per frame, the same six
    cars would grow the evidence tenfold."""
    rng = np.random.default_rng(3)
    cars = make_layout(6, rng, 25.0)
    cars[:, 6] = 0.0
    stream = []
    for t in range(10):
        world = cars.copy()
        world[:, 0] += 2.0 * t
        P_ego, P_col = se2_matrix(-8.0 + 2.0 * t, -6.0, 0.1), se2_matrix(10.0 + 2.0 * t, 7.0, 2.8)
        stream.append((_view(world, P_ego, rng, 0.05), _view(world, P_col, rng, 0.05), P_ego,
                       P_col))
    tracked = _run(LinkTracker(), stream)
    per_frame = _run(LinkTracker(LinkConfig(track_objects=False)), stream)
    assert all(r.success and pose_error(r.transform, T)[0] < 0.3 for r, T in tracked)
    assert [r.evidence.n_objects for r, _ in tracked] == [6] * 10
    assert per_frame[-1][0].evidence.n_objects == 6 * 8  # the window's 8 frames
    assert per_frame[-1][0].evidence.evidence_nats > 5 * tracked[-1][0].evidence.evidence_nats
    with pytest.raises(ValueError, match="track_objects"):
        LinkConfig(track_objects=1)


def _moving_cars_stream(velocities: np.ndarray, frames: int = 6):
    """Cars on a 12 m grid moving at ``velocities`` ``(n, 2)`` (m per frame), seen by two
    parked agents 22 m apart."""
    rng = np.random.default_rng(5)
    side = int(np.ceil(np.sqrt(len(velocities))))
    grid = np.stack(np.meshgrid(np.arange(side), np.arange(side)), axis=-1).reshape(-1, 2)
    cars = make_layout(len(velocities), rng, 10.0)
    cars[:, :2] = 12.0 * (grid[:len(velocities)] - (side - 1) / 2.0)
    cars[:, 6] = np.arctan2(velocities[:, 1], velocities[:, 0])
    P_ego, P_col = se2_matrix(-8.0, -6.0, 0.1), se2_matrix(10.0, 7.0, 2.8)
    out = []
    for t in range(frames):
        world = cars.copy()
        world[:, :2] += t * velocities
        out.append((_view(world, P_ego, rng, 0.05), _view(world, P_col, rng, 0.05), P_ego,
                    P_col))
    return out


def test_velocities_that_agree_weigh_unless_every_track_moves_alike():
    """Under the true pose, each matched car's velocity agrees with the ego's track of it.
    Where cars cross in six directions, a car drawn at random from the ego's tracks rarely
    moves that way, so the windowed evidence grows with every moving car
    (``velocity_evidence``); in a convoy, whose cars all move alike, agreeing velocities tell
    nothing and the evidence stays as it was."""
    angles = np.arange(10) * np.pi / 3.0
    crossing = np.r_[np.zeros((2, 2)), np.stack([np.cos(angles), np.sin(angles)], axis=1)]
    convoy = np.tile([1.0, 0.0], (12, 1))
    for velocities, n_moving, lo, hi in ((crossing, 10, 0.8, 3.0), (convoy, 12, -0.2, 0.2)):
        stream = _moving_cars_stream(velocities)
        with_v = _run(LinkTracker(), stream)
        without = _run(LinkTracker(LinkConfig(velocity_evidence=False)), stream)
        assert all(r.success and pose_error(r.transform, T)[0] < 0.3 for r, T in with_v)
        gain = with_v[-1][0].evidence.evidence_nats - without[-1][0].evidence.evidence_nats
        assert lo * n_moving < gain < hi * n_moving, (n_moving, gain)
        first_gain = (with_v[0][0].evidence.evidence_nats
                      - without[0][0].evidence.evidence_nats)
        assert first_gain == 0.0  # one frame: no track has a velocity yet
    for bad in (0.0, 1.0, True):
        with pytest.raises(ValueError, match="velocity_outlier_share"):
            LinkConfig(velocity_outlier_share=bad)
    with pytest.raises(ValueError, match="velocity_floor_m"):
        LinkConfig(velocity_floor_m=0.0)
    with pytest.raises(ValueError, match="velocity_evidence"):
        LinkConfig(velocity_evidence=1)


def test_a_convoy_coincidence_on_real_data_is_not_locked():
    """V2X-Sim scene 1 (tune split), agents 1 and 3, 113 m apart on one road, share no object;
    the cars around each drive in the same lanes with nearly the same spacing, so a shift of
    84 m along the road matches 3-4 of them on every frame. Counted anew on each frame, those
    moving cars lock the tracker on the shift for 5-7 frames; followed as tracks, never."""
    folder = real_data_folder()
    if not (folder / "scene_001.jsonl").is_file():
        pytest.skip(f"V2X-Sim export not found at {folder} (set FREEALIGN_DATA to its folder)")
    frames = sorted(load_v2xsim(folder / "scene_001.jsonl"), key=lambda f: f.frame)
    for config, expect_wrong in ((LinkConfig(track_objects=False), True), (LinkConfig(), False)):
        for ego_id, collab_id in (("1", "3"), ("3", "1")):
            tracker, prev, wrong = LinkTracker(config), None, 0
            for f in frames:
                if ego_id not in f.agents or collab_id not in f.agents:
                    continue
                e, c = f.agents[ego_id], f.agents[collab_id]
                motions = (None, None) if prev is None else (se2_inverse(prev[0]) @ e.pose,
                                                             se2_inverse(prev[1]) @ c.pose)
                res = tracker.update(e.boxes, c.boxes, ego_motion=motions[0],
                                     collab_motion=motions[1], ego_labels=e.labels,
                                     collab_labels=c.labels, ego_scores=e.scores,
                                     collab_scores=c.scores, timestamp_s=f.frame * 0.2)
                wrong += _wrong(res, se2_inverse(e.pose) @ c.pose)
                prev = (e.pose, c.pose)
            assert (wrong >= 5) == expect_wrong, (config.track_objects, ego_id, wrong)


def _lagged_stream(seed: int, frames: int, lag: int, buffer: int):
    """A street of 8 parked and 14 moving cars (10 m/s along x, 0.1 s frames); the
    collaborator's message at frame t is its view at t - ``lag``. Per frame: the ego's buffer
    (newest first), its odometry ``T_egoNow_from_egoK``, the message, the true
    ``T_egoNow_from_collabCapture`` and both agents' true poses (now, capture)."""
    rng = np.random.default_rng(seed)
    parked = make_layout(8, rng, 60.0)
    moving = make_layout(14, rng, 60.0)
    moving[:, 6] = 0.0

    def world(t: int) -> np.ndarray:
        cars = moving.copy()
        cars[:, 0] += 1.0 * t
        return np.concatenate([parked, cars])

    def P_ego(t: int) -> np.ndarray:
        return se2_matrix(-10.0 + 0.8 * t, -4.0, 0.05)

    def P_col(t: int) -> np.ndarray:
        return se2_matrix(15.0 - 0.6 * t, 6.0, 3.0)

    out = []
    for t in range(lag + buffer, lag + buffer + frames):
        history = [_view(world(t - k), P_ego(t - k), rng, 0.05) for k in range(buffer)]
        odometry = [se2_inverse(P_ego(t)) @ P_ego(t - k) for k in range(buffer)]
        message = _view(world(t - lag), P_col(t - lag), rng, 0.05)
        out.append((history, odometry, message, se2_inverse(P_ego(t)) @ P_col(t - lag),
                    (P_ego(t), P_col(t - lag))))
    return out


def test_a_late_message_is_paired_with_the_ego_frame_of_its_capture_time():
    stream = _lagged_stream(3, 16, lag=2, buffer=5)
    tracker = LinkTracker()
    prev = None
    results = []
    for history, odometry, message, T_true, (P_e, P_c) in stream:
        m_ego = m_col = None
        if prev is not None:
            m_ego, m_col = se2_inverse(prev[0]) @ P_e, se2_inverse(prev[1]) @ P_c
        res = tracker.update_buffered(history, message, ego_odometry=odometry, ego_motion=m_ego,
                                      collab_motion=m_col, period_s=0.1)
        results.append((res, T_true))
        prev = (P_e, P_c)
    assert not any(_wrong(r, T) for r, T in results)
    assert [r.lag_frames for r, _ in results[-8:]] == [2] * 8
    assert tracker.lag_frames == 2
    assert sum(r.success for r, _ in results) >= 13
    last, T_true = results[-1]
    assert last.success and pose_error(last.transform, T_true)[0] < 0.2
    assert pose_error(last.estimate, T_true)[0] < 0.2


def test_update_buffered_rejects_bad_buffers_and_resets_on_broken_odometry():
    (history, odometry, message, _, _), = _lagged_stream(4, 1, lag=1, buffer=3)
    tracker = LinkTracker()
    with pytest.raises(ValueError, match="ego_history"):
        tracker.update_buffered([], message, ego_odometry=[], ego_motion=None,
                                collab_motion=None)
    with pytest.raises(ValueError, match="ego_odometry"):
        tracker.update_buffered(history, message, ego_odometry=odometry[:2], ego_motion=None,
                                collab_motion=None)
    with pytest.raises(ValueError, match=r"ego_odometry\[0\]"):
        tracker.update_buffered(history, message, ego_odometry=odometry[::-1],
                                ego_motion=None, collab_motion=None)
    with pytest.raises(ValueError, match="ego_labels_history"):
        tracker.update_buffered(history, message, ego_odometry=odometry, ego_motion=None,
                                collab_motion=None, ego_labels_history=[None])
    broken = [odometry[0], np.full((3, 3), np.nan), odometry[2]]
    res = tracker.update_buffered(history, message, ego_odometry=broken, ego_motion=None,
                                  collab_motion=None)
    assert not res.success and "ego_odometry[1] is not finite" in res.reason
    assert tracker.n_hypotheses == 0 and tracker.lag_frames == 0


def test_every_reset_reason_has_its_code():
    from freealign import ReasonCode

    stream = _stream(2, 3)
    tracker = LinkTracker()
    last, _ = _run(tracker, stream, motions={2: (None, np.eye(3))})[-1]
    assert last.dropped is not None and ReasonCode.of(last.dropped) is ReasonCode.RESET
    res = tracker.update_buffered([stream[0][0]], stream[0][1], ego_odometry=[np.full((3, 3), np.nan)],
                                  ego_motion=None, collab_motion=None)
    assert ReasonCode.of(res.reason) is ReasonCode.RESET


def test_no_pose_is_reported_before_the_temporal_search_has_aligned_the_link(monkeypatch):
    """The paired frame would be a guess: moving objects seen at another time would pull the
    pose off by their motion. With a temporal search that never aligns, nothing is accepted."""
    from dataclasses import replace

    import freealign.temporal.link as link_module
    from freealign import ReasonCode

    real = link_module.align_temporal

    def never_aligns(*args, **kwargs):
        return replace(real(*args, **kwargs), success=False)

    monkeypatch.setattr(link_module, "align_temporal", never_aligns)
    stream = _lagged_stream(3, 8, lag=2, buffer=5)
    tracker = LinkTracker()
    prev = None
    for history, odometry, message, _, (P_e, P_c) in stream:
        motions = (None, None) if prev is None else (se2_inverse(prev[0]) @ P_e,
                                                      se2_inverse(prev[1]) @ P_c)
        res = tracker.update_buffered(history, message, ego_odometry=odometry,
                                      ego_motion=motions[0], collab_motion=motions[1])
        assert not res.success
        prev = (P_e, P_c)
    assert ReasonCode.of(res.reason) is ReasonCode.UNCONFIRMED
    assert "lag is not known" in res.reason


def _traffic_stream(seed: int, frames: int, *, replay_frames: int = 0,
                    ego_blind: range = range(0), miss: float = 0.0):
    """30 parked cars and 10 moving ones (8 m/s, 1.6 m per 0.2 s frame) around two driving
    agents. With ``replay_frames`` > 0 the collaborator's message at frame t is its own view of
    frame ``t - replay_frames`` (a recorded, self-consistent stream); its motions are those of
    that time. On the frames of ``ego_blind`` the ego sees none of the moving cars (occluded).
    Each agent misses each box with probability ``miss``. Per frame: ego view, message, true
    ego pose, the pose the message was taken at, and the collaborator's true pose now."""
    rng = np.random.default_rng(seed)
    parked = make_layout(30, rng, 100.0)
    start = make_layout(10, rng, 60.0)
    heading = rng.uniform(-np.pi, np.pi, 10)
    start[:, 6] = heading

    def world(t: int) -> np.ndarray:
        moving = start.copy()
        moving[:, 0] += 1.6 * t * np.cos(heading)
        moving[:, 1] += 1.6 * t * np.sin(heading)
        return np.concatenate([parked, moving])

    def P_ego(t: int) -> np.ndarray:
        return se2_matrix(-30.0 + 1.5 * t, -5.0, 0.3 + 0.004 * t)

    def P_col(t: int) -> np.ndarray:
        return se2_matrix(20.0 - 1.2 * t, 8.0 + 0.3 * t, 2.5 - 0.003 * t)

    out = []
    for t in range(replay_frames, replay_frames + frames):
        then = t - replay_frames
        out.append((_view(world(t)[:30] if t - replay_frames in ego_blind else world(t),
                          P_ego(t), rng, 0.05, miss),
                    _view(world(then), P_col(then), rng, 0.05, miss), P_ego(t), P_col(then),
                    P_col(t)))
    return out


def _run_messages(tracker: LinkTracker, stream) -> list[tuple[LinkResult, np.ndarray]]:
    """Feed a traffic stream: the message's motions are those of the poses it was taken at;
    (result, true T now) per frame."""
    results, prev = [], None
    for t, (ego, msg, P_ego, P_msg, P_col_now) in enumerate(stream):
        m_ego = None if prev is None else se2_inverse(prev[0]) @ P_ego
        m_msg = None if prev is None else se2_inverse(prev[1]) @ P_msg
        res = tracker.update(ego, msg, ego_motion=m_ego, collab_motion=m_msg,
                             timestamp_s=0.2 * t)
        results.append((res, se2_inverse(P_ego) @ P_col_now))
        prev = (P_ego, P_msg)
    return results


def test_moving_objects_that_agree_keep_a_present_link_accepted():
    results = _run_messages(LinkTracker(LinkConfig(stale_nats=-6.0)), _traffic_stream(11, 15))
    for t, (res, T_true) in enumerate(results[2:], start=2):
        assert res.success, (t, res.reason)
        assert pose_error(res.transform, T_true)[0] < 0.3
    moving = results[-1][0].evidence
    assert moving.n_moving >= 5 and moving.n_moving_matched >= 0.7 * moving.n_moving
    assert moving.motion_nats > 0


def test_a_replayed_stream_is_rejected_as_stale():
    """The collaborator's own messages from 4 s earlier, replayed with their odometry: the
    parked cars agree under the old pose (24 m from the present one), the moving cars do not.
    Without the motion test (the default) the tracker accepts the replay on every frame; with
    it, only on the link's first frame, where nothing can be seen to move yet: the next frame
    drops it."""
    stream = _traffic_stream(12, 15, replay_frames=20)
    off = _run_messages(LinkTracker(), stream)
    assert all(_wrong(res, T_true) for res, T_true in off[1:])
    results = _run_messages(LinkTracker(LinkConfig(stale_nats=-6.0)), stream)
    assert [t for t, (res, T_true) in enumerate(results) if _wrong(res, T_true)] == [0]
    assert results[1][0].dropped is not None and "stale" in results[1][0].dropped
    assert all(res.reason_code == "stale" for res, _ in results[2:]), [
        res.reason for res, _ in results]
    assert results[-1][0].evidence.n_moving_matched <= 0.2 * results[-1][0].evidence.n_moving


def test_a_present_link_keeps_its_pose_while_its_moving_objects_are_hidden():
    """The ego loses sight of every moving car for 6 frames: the collaborator's go unmatched and
    the window's motion evidence falls to about -17 nats. The pose had shown what moves agree
    (+6 nats and more), so it meets ``stale_keep_nats`` (-20), not ``stale_nats`` (-6): kept.
    With the keep bar at -6, the same frames are rejected as stale."""
    stream = _traffic_stream(11, 20, ego_blind=range(8, 14))
    kept = _run_messages(LinkTracker(LinkConfig(stale_nats=-6.0)), stream)
    assert all(res.success and not _wrong(res, T) for res, T in kept), [
        res.reason for res, _ in kept]
    assert min(res.evidence.motion_nats for res, _ in kept) < -6.0
    strict = _run_messages(LinkTracker(LinkConfig(stale_nats=-6.0, stale_keep_nats=-6.0)),
                           stream)
    assert sum(res.reason_code == "stale" for res, _ in strict) >= 2


def test_a_replay_never_earns_the_keep_bar():
    """Accepted on its first frame (nothing seen to move yet), a replay's moving objects never
    agree with its pose: however low ``stale_keep_nats``, it meets ``stale_nats`` and is
    dropped on the next frame."""
    stream = _traffic_stream(12, 15, replay_frames=20)
    results = _run_messages(LinkTracker(LinkConfig(stale_nats=-6.0, stale_keep_nats=-1000.0)),
                            stream)
    assert [t for t, (res, T_true) in enumerate(results) if _wrong(res, T_true)] == [0]


@pytest.mark.parametrize("miss, seed", [(0.6, 12), (0.7, 13)])
def test_motion_rates_follow_the_link_miss_rate(miss, seed):
    """Detectors that miss 60-70 % of the boxes match few moving objects on a present link.
    Held at V2X-Sim's rates (the link's miss rate off), the motion test rejects some of its
    frames as stale; scaled by the link's miss rate, none."""
    stream = _traffic_stream(seed, 30, miss=miss)
    scaled = _run_messages(LinkTracker(LinkConfig(stale_nats=-6.0)), stream)
    assert not any(res.reason_code == "stale" for res, _ in scaled)
    assert not any(_wrong(res, T) for res, T in scaled)
    assert scaled[-1][0].miss_rate > 0.4
    held = _run_messages(LinkTracker(LinkConfig(stale_nats=-6.0, calibrate_miss_rate=False)),
                         stream)
    assert any(res.reason_code == "stale" for res, _ in held)


@pytest.mark.parametrize("field, value", [
    ("moving_step_m", (2.0, 1.0)), ("moving_step_m", (0.5,)), ("moving_match_rates", (0.2, 0.5)),
    ("moving_match_rates", (0.9, 0.0)), ("stale_nats", np.inf), ("stale_nats", "x"),
    ("stale_keep_nats", np.inf), ("stale_keep_nats", True)])
def test_motion_test_settings_are_checked(field, value):
    with pytest.raises(ValueError, match=field):
        LinkConfig(**{field: value})


def test_the_lag_vote_searches_at_the_prior_miss_rate(monkeypatch):
    """The lag vote's temporal search weighs misses at ``miss_rate_true``, without ``align``'s
    miss-rate level, and skips the noise ladder's steps (the link learns its own rate and
    noise); everything else is the link's configuration."""
    import freealign.temporal.link as link_module
    from freealign import AcceptanceConfig, AlignConfig

    seen = []
    real = link_module.align_temporal

    def spy(*args, **kwargs):
        seen.append(kwargs["config"])
        return real(*args, **kwargs)

    monkeypatch.setattr(link_module, "align_temporal", spy)
    (history, odometry, message, _, _), = _lagged_stream(4, 1, lag=1, buffer=3)
    align_cfg = AlignConfig(centre_noise_m=0.12, acceptance=AcceptanceConfig(min_margin=10.0))
    tracker = LinkTracker(LinkConfig(align=align_cfg))
    tracker.update_buffered(history, message, ego_odometry=odometry, ego_motion=None,
                            collab_motion=None)
    assert len(seen) == 1 and seen[0].max_miss_rate is None
    assert seen[0].centre_noise_m == 0.12 and seen[0].acceptance.min_margin == 10.0
    assert [c.centre_noise_m for c in seen[0].levels()] == [0.12, 0.4]
    assert align_cfg.max_miss_rate == 0.5  # the single-frame default keeps its level
    assert [c.centre_noise_m for c in align_cfg.levels()] == pytest.approx([0.12, 0.24, 0.4])
