"""The systems side by side on simulated frames: planted truth and invariances."""

from __future__ import annotations

import numpy as np
import pytest

from freealign.datasets import load_v2xsim
from freealign.datasets.demo import demo_path
from freealign.fusion.pose_tracker import PoseTracker
from freealign.fusion.systems import (
    SYSTEMS,
    ExperimentConfig,
    build_cases,
    fuse_frame,
    run_systems,
)
from freealign.geometry import pose_error, se2_inverse, se2_matrix
from freealign.sim import make_config, simulate

PRESET = "dair"


@pytest.fixture(scope="module")
def frames():
    pytest.importorskip("libsumo", reason="needs the simulator: pip install 'freealign[sim]'")
    return list(simulate(PRESET, n_frames=24, rng=3, frames_per_scene=24))


def _run(frames, **kw):
    cfg = make_config(PRESET)
    return run_systems(frames, ExperimentConfig(**kw), period_s=cfg.frame_period_s,
                       limits_m=cfg.gt_limits_m, rng=0, progress=False)


def test_cases_carry_the_truth(frames) -> None:
    cfg = ExperimentConfig(latency_frames=2, clock_deviation_s=0.1)
    cases = list(build_cases(frames, cfg, period_s=0.1, rng=0))
    assert cases
    for case in cases[:10]:
        assert len(case.ego_history) == cfg.buffer_size
        np.testing.assert_allclose(case.ego_odometry[0], np.eye(3), atol=1e-12)
        for c in case.collabs:
            assert c.latency_s == pytest.approx(0.2)
            assert c.reported_latency_s == pytest.approx(0.3)
            # T_true = inv(ego pose now) @ collab pose when it sensed (2 frames earlier)
            T = se2_inverse(case.odometry_pose) @ c.odometry_pose
            np.testing.assert_allclose(c.T_true, T, atol=1e-9)
            np.testing.assert_allclose(c.T_reported, c.T_true, atol=0.5)  # sim noise 0


def test_own_boxes_are_sent_and_aligned_but_not_fused_as_the_egos(frames) -> None:
    plain = list(build_cases(frames, ExperimentConfig(), period_s=0.1, rng=0))
    own = list(build_cases(frames, ExperimentConfig(send_own_box=True), period_s=0.1, rng=0))
    assert [c.name for c in own] == [c.name for c in plain] and own
    for p, o in zip(plain[:12], own[:12], strict=True):
        vehicle = frames[0].truth[o.ego_id].kind == "vehicle"
        # the ego fuses its detections alone; it aligns (now and in its buffer) with its box
        np.testing.assert_array_equal(o.ego.boxes, p.ego.boxes)
        np.testing.assert_array_equal(p.ego_history[0], p.ego.boxes)
        assert [len(h) for h in o.ego_history] == [len(h) + vehicle for h in p.ego_history]
        assert [len(h) for h in o.ego_labels_history] == [len(h) for h in o.ego_history]
        for cp, co in zip(p.collabs, o.collabs, strict=True):
            added = frames[0].truth[co.agent_id].kind == "vehicle"
            assert len(co.detections.boxes) == len(cp.detections.boxes) + added
            assert co.velocities_mps is None or len(co.velocities_mps) == len(
                co.detections.boxes)
    # the aligned boxes' last row is the ego's own box (the last case: the scene's last frame)
    last = own[-1]
    ego_agent = frames[-1].frame.agents[last.ego_id]
    assert frames[-1].truth[last.ego_id].kind == "vehicle" and ego_agent.own_box is not None
    np.testing.assert_allclose(last.ego_history[0][-1], ego_agent.own_box)


def test_noise_and_attack_hurt_gnss_not_freealign(frames) -> None:
    clean = _run(frames)
    noisy = _run(frames, noise_std=8.0)
    attacked = _run(frames, attack="offset")
    assert set(clean.ap) == set(SYSTEMS)
    t = clean.table()
    # zero noise: the reported pose is the true pose
    assert t["late_gnss"] == t["late_true_pose"]
    # FreeAlign never uses the reported pose to align: identical under noise and attack
    for other in (noisy, attacked):
        assert other.table()["late_freealign"] == t["late_freealign"]
        assert other.table()["late_true_pose"] == t["late_true_pose"]
        assert other.table()["single"] == t["single"]
    assert attacked.n_spoofed > 0 and clean.n_spoofed == 0
    for rep in (noisy, attacked):
        assert rep.table()["late_gnss"]["ap50"] < t["late_true_pose"]["ap50"]
    assert clean.n_freealign_wrong == 0
    assert clean.n_tracked_used >= clean.n_freealign_accepted > 0
    # the link trackers fuse more messages than the single frames accept, none of them wrong
    assert clean.n_link_accepted > clean.n_freealign_accepted
    assert clean.n_link_wrong == 0
    assert t["late_freealign"]["ap50"] >= t["late_freealign_frame"]["ap50"]
    # collaboration with the true pose sees more than the ego alone
    assert t["late_true_pose"]["ap50"] > t["single"]["ap50"]


def test_latency_compensation_helps_and_deviation_hurts() -> None:
    """400 ms old messages on opv2v traffic: compensating with the true latency beats not
    compensating, and a 300 ms clock deviation loses part of the gain."""
    pytest.importorskip("libsumo", reason="needs the simulator: pip install 'freealign[sim]'")
    cfg = make_config("opv2v")
    frames = list(simulate(cfg, n_frames=40, rng=5, frames_per_scene=40))
    only = ("single", "late_true_pose")

    def ap50(**kw) -> float:
        rep = run_systems(frames, ExperimentConfig(latency_frames=4, only=only, **kw),
                          period_s=cfg.frame_period_s, limits_m=cfg.gt_limits_m, rng=0,
                          progress=False)
        assert set(rep.ap) == set(only)
        return rep.table()["late_true_pose"]["ap50"]

    compensated, stale = ap50(), ap50(track_frames=1)
    deviated = ap50(clock_deviation_s=0.3)
    assert compensated > deviated
    assert compensated > stale


def test_freealign_latency_ignores_timestamps(frames) -> None:
    only = ("late_freealign", "late_freealign_timestamp")
    right = _run(frames, latency_frames=2, only=only)
    off = _run(frames, latency_frames=2, clock_deviation_s=0.3, only=only)
    # FreeAlign's own latency estimate does not read the timestamps; the timestamp variant does
    assert off.table()["late_freealign"] == right.table()["late_freealign"]
    assert off.table()["late_freealign_timestamp"] != right.table()["late_freealign_timestamp"]
    assert 0.0 <= right.freealign_latency_correct <= 1.0


def test_late_messages_go_to_the_buffered_link_trackers(frames) -> None:
    """With latency the link trackers pair each message with a buffered ego frame: they fuse
    messages, none of them more than 3 m wrong, and at least as many as the per-frame temporal
    search."""
    rep = _run(frames, latency_frames=2, only=("late_freealign", "late_freealign_frame"))
    assert rep.n_link_accepted >= rep.n_freealign_accepted > 0
    assert rep.n_link_wrong == 0
    assert 0.0 <= rep.link_latency_correct <= 1.0


def test_pose_tracker_carries_pose_with_odometry() -> None:
    ego0, col0 = se2_matrix(0.0, 0.0, 0.1), se2_matrix(20.0, 5.0, 1.0)
    ego1, col1 = se2_matrix(1.5, 0.2, 0.12), se2_matrix(19.0, 6.4, 1.05)
    tracker = PoseTracker(max_age_s=1.0)
    tracker.update("pair", se2_inverse(ego0) @ col0, 0.2, ego0, col0, time_s=10.0)
    T, latency = tracker.predict("pair", ego1, col1, time_s=10.5)
    assert pose_error(T, se2_inverse(ego1) @ col1) == pytest.approx((0.0, 0.0), abs=1e-9)
    assert latency == 0.2
    assert tracker.predict("pair", ego1, col1, time_s=11.6) is None
    assert tracker.predict("other", ego1, col1, time_s=10.5) is None
    with pytest.raises(ValueError, match="max_age_s"):
        PoseTracker(max_age_s=-1.0)


def test_a_carried_pose_is_fused_only_when_current_boxes_confirm_it() -> None:
    from freealign import AlignConfig
    from freealign.evaluation.planted import make_pair
    from freealign.fusion.late import Detections

    pair = make_pair(12, 3, 3, 0.05, 5)
    tracker = PoseTracker(max_age_s=1.0)
    collab = Detections.create(pair.collab_boxes)
    labels = np.zeros(len(pair.ego_boxes), dtype=np.int64)
    near = pair.T_ego_from_collab @ se2_matrix(0.3, -0.2, 0.01)
    T = tracker.confirm(near, pair.ego_boxes, labels, collab, AlignConfig())
    assert T is not None
    assert pose_error(T, pair.T_ego_from_collab)[0] < 0.1
    far = pair.T_ego_from_collab @ se2_matrix(30.0, 0.0, 0.0)
    assert tracker.confirm(far, pair.ego_boxes, labels, collab, AlignConfig()) is None
    assert tracker.confirm(near, pair.ego_boxes[:2], labels[:2], collab, AlignConfig()) is None


def test_a_carried_pose_is_confirmed_by_boxes_seen_twice_as_by_the_boxes() -> None:
    """Both agents send their first boxes twice, the copies (appended) the more confident:
    the confirmation is the one without copies."""
    from freealign import AlignConfig
    from freealign.evaluation.planted import make_pair
    from freealign.fusion.late import Detections

    pair = make_pair(12, 3, 3, 0.05, 6)
    n, m = len(pair.ego_boxes), len(pair.collab_boxes)
    labels = np.zeros(n, dtype=np.int64)
    near = pair.T_ego_from_collab @ se2_matrix(0.3, -0.2, 0.01)
    tracker = PoseTracker(max_age_s=1.0)
    plain = tracker.confirm(near, pair.ego_boxes, labels, Detections.create(pair.collab_boxes),
                            AlignConfig())
    ego = np.vstack([pair.ego_boxes, pair.ego_boxes[:6]])
    collab = Detections.create(np.vstack([pair.collab_boxes, pair.collab_boxes[:6]]),
                               scores=np.r_[np.full(m, 0.5), np.full(6, 0.9)])
    twice = tracker.confirm(near, ego, np.zeros(n + 6, dtype=np.int64), collab, AlignConfig(),
                            ego_scores=np.r_[np.full(n, 0.5), np.full(6, 0.9)])
    assert plain is not None and twice is not None
    np.testing.assert_allclose(twice, plain, atol=1e-9)


def test_fuse_frame_on_embedded_v2xsim() -> None:
    frame = next(iter(load_v2xsim(demo_path())))
    ego_id = sorted(frame.agents)[1]
    ff = fuse_frame(frame, ego_id, noise_std=0.0, rng=0)
    assert set(ff.fused) == {"single", "late_gnss", "late_freealign", "late_true_pose"}
    n_ok = sum(ff.accepted.values())
    assert ff.fused["late_freealign"].n_fused == n_ok
    assert ff.fused["late_freealign"].n_dropped == len(ff.accepted) - n_ok
    np.testing.assert_allclose(ff.fused["late_gnss"].detections.boxes,
                               ff.fused["late_true_pose"].detections.boxes, atol=1e-9)
    with pytest.raises(ValueError, match="ego_id"):
        fuse_frame(frame, "nobody")


def test_bad_config() -> None:
    with pytest.raises(ValueError, match="buffer_size"):
        ExperimentConfig(latency_frames=5, buffer_size=5)
    with pytest.raises(ValueError, match="attack"):
        ExperimentConfig(attack="jam")
    with pytest.raises(ValueError, match="noise_std"):
        ExperimentConfig(noise_std=-1.0)
    with pytest.raises(ValueError, match="only"):
        ExperimentConfig(only=("best",))
