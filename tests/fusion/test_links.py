"""A LinkTracker per link from odometry poses, and ``late_freealign`` on planted streams."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from freealign.fusion.late import Detections
from freealign.fusion.links import LinkStreams, odometry_motion
from freealign.fusion.systems import (
    CollabInput,
    EgoCase,
    ExperimentConfig,
    link_key,
    link_results,
    run_case,
)
from freealign.geometry import pose_error, se2_inverse, se2_matrix, transform_boxes
from freealign.temporal.link import LinkTracker

PERIOD_S = 0.1


def _world(n: int = 16, seed: int = 0) -> np.ndarray:
    """``(n, 7)`` parked cars in the world frame, at least 6 m apart."""
    gen = np.random.default_rng(seed)
    centres: list[np.ndarray] = []
    while len(centres) < n:
        c = gen.uniform(-35.0, 35.0, 2)
        if all(np.hypot(*(c - d)) > 6.0 for d in centres):
            centres.append(c)
    yaw = gen.uniform(-np.pi, np.pi, n)
    return np.column_stack([np.array(centres), np.full(n, 0.8), np.full(n, 4.5),
                            np.full(n, 1.9), np.full(n, 1.6), yaw])


def _seen(world: np.ndarray, pose: np.ndarray, gen: np.random.Generator) -> np.ndarray:
    """The world's boxes in the frame of an agent at ``pose`` (``T_world_from_agent``), with
    5 cm of centre noise."""
    boxes = transform_boxes(se2_inverse(pose), world)
    boxes[:, :2] += gen.normal(0.0, 0.05, (len(boxes), 2))
    return boxes


def _ego_pose(t: int) -> np.ndarray:
    return se2_matrix(1.2 * t, 0.3 * t, 0.04 * t)


def _collab_pose(t: int) -> np.ndarray:
    return se2_matrix(12.0 - 0.9 * t, 6.0 + 0.5 * t, 2.2 - 0.05 * t)


def test_odometry_motion_hand_computed() -> None:
    # facing +y (yaw 90 deg), the agent moves 2 m towards -x: 2 m to its left, no turn
    motion = odometry_motion(se2_matrix(0.0, 0.0, np.pi / 2), se2_matrix(-2.0, 0.0, np.pi / 2))
    np.testing.assert_allclose(motion, se2_matrix(0.0, 2.0, 0.0), atol=1e-12)
    # facing +x at (10, 0), it moves to (10, 5) and turns left by 90 deg
    motion = odometry_motion(se2_matrix(10.0, 0.0, 0.0), se2_matrix(10.0, 5.0, np.pi / 2))
    np.testing.assert_allclose(motion, se2_matrix(0.0, 5.0, np.pi / 2), atol=1e-12)
    # (4, 4) poses are projected onto the ground
    four = np.eye(4)
    four[:2, 3] = [3.0, -1.0]
    np.testing.assert_allclose(odometry_motion(np.eye(4), four), se2_matrix(3.0, -1.0, 0.0))
    with pytest.raises(ValueError, match="pose_now"):
        odometry_motion(np.eye(3), np.diag([2.0, 1.0, 1.0]))
    with pytest.raises(ValueError, match="pose_prev"):
        odometry_motion(np.eye(2), np.eye(3))


def test_streams_feed_the_tracker_the_motions_since_the_links_previous_frame(
        monkeypatch) -> None:
    seen: list[tuple] = []
    original = LinkTracker.update

    def spy(self, ego_boxes, collab_boxes, **kw):
        seen.append((kw["ego_motion"], kw["collab_motion"], kw["timestamp_s"]))
        return original(self, ego_boxes, collab_boxes, **kw)

    monkeypatch.setattr(LinkTracker, "update", spy)
    streams = LinkStreams()
    world, gen = _world(), np.random.default_rng(1)
    for t in (0, 1, 3):  # the link misses frame 2: the motion spans both steps
        streams.update("link", _seen(world, _ego_pose(t), gen),
                       _seen(world, _collab_pose(t), gen), ego_pose=_ego_pose(t),
                       collab_pose=_collab_pose(t), timestamp_s=t * PERIOD_S)
    assert seen[0][:2] == (None, None)  # first sight: no motion
    # T_prev_from_now = inv(pose_prev) @ pose_now, not its inverse
    np.testing.assert_allclose(seen[1][0], se2_inverse(_ego_pose(0)) @ _ego_pose(1),
                               atol=1e-12)
    step = se2_inverse(_ego_pose(1)) @ _ego_pose(3)
    np.testing.assert_allclose(seen[2][0], step, atol=1e-12)
    assert not np.allclose(seen[2][0], se2_inverse(step))
    np.testing.assert_allclose(seen[2][1], se2_inverse(_collab_pose(1)) @ _collab_pose(3),
                               atol=1e-12)
    assert seen[2][2] == pytest.approx(0.3)
    with pytest.raises(ValueError, match="ego_pose"):
        streams.update("link", world, world, ego_pose=np.eye(2), collab_pose=np.eye(3),
                       timestamp_s=0.4)
    with pytest.raises(ValueError, match="timestamp_s"):
        streams.update("link", world, world, ego_pose=np.eye(3), collab_pose=np.eye(3),
                       timestamp_s=float("nan"))
    with pytest.raises(ValueError, match="config"):
        LinkStreams(config=3)


def test_the_carried_pose_follows_both_agents_odometry() -> None:
    """After a few frames of a static scene, a frame with 2 boxes each (no search: the pose is
    only carried) still reports the true pose: it was carried as
    inv(ego_motion) @ T @ collab_motion. Motions fed inverted would carry it metres away."""
    streams = LinkStreams()
    world, gen = _world(), np.random.default_rng(2)
    for t in range(4):
        res = streams.update("link", _seen(world, _ego_pose(t), gen),
                             _seen(world, _collab_pose(t), gen), ego_pose=_ego_pose(t),
                             collab_pose=_collab_pose(t), timestamp_s=t * PERIOD_S)
    assert res.success
    t = 4
    E, C = _ego_pose(t), _collab_pose(t)
    res = streams.update("link", _seen(world, E, gen)[:2], _seen(world, C, gen)[:2],
                         ego_pose=E, collab_pose=C, timestamp_s=t * PERIOD_S)
    err_m, err_deg = pose_error(res.estimate, se2_inverse(E) @ C)
    assert err_m < 0.2 and err_deg < 0.5


def test_a_late_message_is_paired_with_the_buffered_ego_frame() -> None:
    """Messages 2 frames old: the buffered tracker reports T_egoNow_from_collabCapture."""
    streams = LinkStreams()
    world, gen = _world(), np.random.default_rng(6)
    lag, buffer = 2, 4
    accepted = []
    for t in range(buffer, buffer + 6):
        history = [_seen(world, _ego_pose(t - k), gen) for k in range(buffer)]
        odometry = [se2_inverse(_ego_pose(t)) @ _ego_pose(t - k) for k in range(buffer)]
        res = streams.update_buffered(
            "link", history, _seen(world, _collab_pose(t - lag), gen), ego_odometry=odometry,
            ego_pose=_ego_pose(t), collab_pose=_collab_pose(t - lag), period_s=PERIOD_S,
            timestamp_s=(t - lag) * PERIOD_S)
        if res.success:
            err_m, err_deg = pose_error(res.transform,
                                        se2_inverse(_ego_pose(t)) @ _collab_pose(t - lag))
            assert err_m < 0.2 and err_deg < 0.5
        accepted.append(res.success)
    assert all(accepted[2:])
    with pytest.raises(ValueError, match="collab_pose"):
        streams.update_buffered("link", history, world, ego_odometry=odometry,
                                ego_pose=np.eye(3), collab_pose=np.zeros((3, 3)),
                                period_s=PERIOD_S, timestamp_s=1.0)


def _case(t: int, world: np.ndarray, gen: np.random.Generator, *, scene: int = 0,
          ego_id: str = "ego", stranger: bool = True) -> EgoCase:
    """A planted case: ``ego`` sees the world, ``friend`` sees the same world, ``stranger``
    (when present) sees other cars only (its link is never right)."""
    E = _ego_pose(t)
    ego = Detections.create(_seen(world, E, gen))
    others = {"friend": (_collab_pose(t), world)}
    if stranger:
        others["stranger"] = (se2_matrix(-20.0, 30.0 + 0.2 * t, -1.0), _world(seed=99))
    collabs = []
    for aid, (P, w) in others.items():
        collabs.append(CollabInput(
            agent_id=aid, detections=Detections.create(_seen(w, P, gen)),
            T_true=se2_inverse(E) @ P, T_reported=se2_inverse(E) @ P, spoofed=False,
            latency_s=0.0, reported_latency_s=0.0, velocities_mps=None, odometry_pose=P))
    return EgoCase(name=f"scene {scene} frame {t} ego {ego_id}", ego_id=ego_id, ego=ego,
                   gt_boxes=ego.boxes, ego_history=[ego.boxes], ego_labels_history=[ego.labels],
                   ego_odometry=[np.eye(3)], period_s=PERIOD_S, collabs=collabs, scene=scene,
                   time_s=t * PERIOD_S, odometry_pose=E)


def test_late_freealign_fuses_an_accepted_link_and_drops_one_never_accepted() -> None:
    config = ExperimentConfig(buffer_size=1, only=("single", "late_freealign",
                                                   "late_freealign_frame"))
    links = LinkStreams(config.link_config)
    world, gen = _world(), np.random.default_rng(3)
    outcomes = [run_case(_case(t, world, gen), config, links=links) for t in range(6)]
    for out in outcomes[2:]:
        assert out.link_accepted == [True, False]
        assert out.link_wrong == [False, False]
        fused = out.fused["late_freealign"]
        assert (fused.n_fused, fused.n_dropped) == (1, 1)
    assert not any(out.link_accepted[1] for out in outcomes)
    assert set(links.keys()) == {(0, "ego", "friend"), (0, "ego", "stranger")}
    assert set(outcomes[-1].fused) == set(config.systems)


def test_the_link_key_separates_scenes_and_agent_pairs() -> None:
    links = LinkStreams()
    world, gen = _world(), np.random.default_rng(4)
    for t in range(3):
        results = link_results(_case(t, world, gen, stranger=False), links)
    key = (0, "ego", "friend")
    case = _case(3, world, gen, stranger=False)
    assert link_key(case, case.collabs[0]) == key
    assert results[0].evidence.window_frames == 3
    carried = links.tracker(key)
    # the same agents in another scene at the same time, and the reversed pair: new links,
    # each starting afresh (one frame in its window) although its time is not later
    (other_scene,) = link_results(_case(2, world, gen, scene=1, stranger=False), links)
    reverse = _case(2, world, gen, ego_id="friend", stranger=False)
    reverse = dataclasses.replace(reverse, collabs=[
        dataclasses.replace(reverse.collabs[0], agent_id="ego")])
    (reversed_pair,) = link_results(reverse, links)
    assert links.keys() == list(links) == [key, (1, "ego", "friend"), (0, "friend", "ego")]
    assert len({id(links.tracker(k)) for k in links}) == 3
    assert links.tracker(key) is carried
    assert other_scene.evidence.window_frames == 1
    assert reversed_pair.evidence.window_frames == 1
    (again,) = link_results(_case(3, world, gen, stranger=False), links)
    assert again.evidence.window_frames == 4


def test_run_case_without_links_starts_every_link_afresh() -> None:
    config = ExperimentConfig(buffer_size=1, only=("late_freealign",))
    world, gen = _world(), np.random.default_rng(5)
    a = run_case(_case(0, world, gen, stranger=False), config)
    b = run_case(_case(0, world, gen, stranger=False), config, links=LinkStreams(
        config.link_config))
    assert a.link_accepted == b.link_accepted


def test_experiment_link_config() -> None:
    from freealign import AlignConfig
    from freealign.temporal.link import LinkConfig

    align = AlignConfig(centre_noise_m=0.2)
    assert ExperimentConfig(align=align).link_config.align == align
    own = LinkConfig(window_frames=3)
    assert ExperimentConfig(align=align, link=own).link_config is own
    with pytest.raises(ValueError, match="link"):
        ExperimentConfig(link=AlignConfig())
