"""ROS 2 bags (freealign.streams.rosbag) on bags the tests write with rosbags: vision_msgs
registered from the embedded definitions, boxes / labels / scores / stamps read back as
written, odometry poses, interpolation and motion, pairing by time, the layout check."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("rosbags", reason="needs the [ros] extra (rosbags)")

from planted_bags import (
    COLLAB_DELAY_S,
    N_FRAMES,
    PERIOD_S,
    START_S,
    T_world_from_ego,
    write_link_bag,
)

from freealign.geometry import se2_inverse, se2_matrix
from freealign.streams.rosbag import (
    VISION_MSGS_DEFINITIONS,
    Odometry,
    bag_topics,
    class_label,
    detection_array_message,
    make_typestore,
    motion_between,
    pair_by_time,
    pose_at,
    read_detections,
    read_odometry,
)


@pytest.fixture(scope="module")
def bag(tmp_path_factory):
    return write_link_bag(tmp_path_factory.mktemp("bags") / "link")


def test_typestore_knows_vision_msgs():
    store = make_typestore()
    for name in VISION_MSGS_DEFINITIONS:
        assert name in store.types
    assert "nav_msgs/msg/Odometry" in store.types


def test_message_round_trip_through_cdr():
    store = make_typestore()
    boxes = np.array([[1.0, 2.0, -0.5, 4.5, 1.9, 1.6, 0.7], [-8.0, 3.0, 0.0, 0.8, 0.6, 1.7, -2.5]])
    msg = detection_array_message(store, 12.25, "lidar", boxes, labels=[1, 3], scores=[0.8, 0.4])
    raw = store.serialize_cdr(msg, "vision_msgs/msg/Detection3DArray")
    back = store.deserialize_cdr(raw, "vision_msgs/msg/Detection3DArray")
    assert back.header.stamp.sec == 12 and back.header.stamp.nanosec == 250_000_000
    assert [d.results[0].hypothesis.class_id for d in back.detections] == ["1", "3"]
    q = back.detections[0].bbox.center.orientation
    assert (q.z, q.w) == pytest.approx((np.sin(0.35), np.cos(0.35)))


def test_topics_and_detections_read_back(bag):
    topics = bag_topics(bag)
    assert topics == {"/ego/detections": "vision_msgs/msg/Detection3DArray",
                      "/collab/detections": "vision_msgs/msg/Detection3DArray",
                      "/ego/odom": "nav_msgs/msg/Odometry",
                      "/collab/odom": "nav_msgs/msg/Odometry"}
    ego = read_detections(bag, "/ego/detections")
    collab = read_detections(bag, "/collab/detections")
    assert len(ego) == len(collab) == N_FRAMES
    np.testing.assert_allclose([d.stamp_s for d in ego], START_S + PERIOD_S * np.arange(N_FRAMES),
                               atol=1e-6)
    np.testing.assert_allclose([d.stamp_s for d in collab],
                               START_S + COLLAB_DELAY_S + PERIOD_S * np.arange(N_FRAMES),
                               atol=1e-6)
    first = ego[0]
    assert first.frame_id == "ego/lidar" and first.boxes.shape[1] == 7
    assert np.all(first.labels == 1) and np.all(first.scores == pytest.approx(0.9))
    assert collab[0].labels is None and np.all(collab[0].scores == 1.0)
    assert np.all(np.abs(first.boxes[:, 6]) <= np.pi)


def test_odometry_poses_interpolation_and_motion(bag):
    odom = read_odometry(bag, "/ego/odom")
    assert odom.frame_id == "ego/odom" and odom.child_frame_id == "ego/lidar"
    assert np.all(np.diff(odom.stamps_s) > 0)
    t0, t1 = START_S + 0.1, START_S + 0.37
    motion = motion_between(odom, t0, t1)
    # the ego drives straight at 5 m/s: 0.27 s is 1.35 m ahead, no turn
    np.testing.assert_allclose(motion, se2_matrix(1.35, 0.0, 0.0), atol=1e-6)
    expected = se2_inverse(T_world_from_ego(t0)) @ T_world_from_ego(t1)
    np.testing.assert_allclose(motion, expected, atol=1e-6)
    assert pose_at(odom, odom.stamps_s[0] - 1.0) is None
    assert motion_between(odom, t0, odom.stamps_s[-1] + 1.0) is None


def test_interpolation_by_hand_across_the_half_turn():
    odom = Odometry(stamps_s=np.array([0.0, 1.0]),
                    poses=np.array([se2_matrix(0, 0, np.radians(170)),
                                    se2_matrix(2, 4, np.radians(-170))]),
                    frame_id="odom", child_frame_id="base")
    T = pose_at(odom, 0.25)
    np.testing.assert_allclose(T, se2_matrix(0.5, 1.0, np.radians(175)), atol=1e-12)


def test_pair_by_time_takes_the_nearest_within_the_gap():
    pairs = pair_by_time([0.0, 0.1, 0.2, 0.5], [0.01, 0.12, 0.17, 0.58], 0.05)
    assert pairs == [(0, 0), (1, 1), (2, 2)]
    assert pair_by_time([0.0], [], 0.05) == []
    with pytest.raises(ValueError, match="max_dt_s"):
        pair_by_time([0.0], [0.0], -1.0)


def test_class_labels():
    assert class_label("1") == 1 and class_label(" 4 ") == 4
    assert class_label("Car") == 1 and class_label("pedestrian") == 3
    assert class_label("traffic_cone") == 2


def test_missing_topic_wrong_type_and_no_bag(bag, tmp_path):
    with pytest.raises(ValueError, match="no topic '/nope'.*the bag has /ego/detections"):
        read_detections(bag, "/nope")
    with pytest.raises(ValueError, match="carries nav_msgs/msg/Odometry"):
        read_detections(bag, "/ego/odom")
    with pytest.raises(ValueError, match="no such bag"):
        read_detections(tmp_path / "absent", "/ego/detections")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="not a readable rosbag2 bag"):
        bag_topics(tmp_path / "empty")


def test_a_bag_of_another_vision_msgs_layout_is_refused(tmp_path):
    foxy = ("std_msgs/Header header\nvision_msgs/Detection3D[] detections\n"
            "================================================================================\n"
            "MSG: vision_msgs/Detection3D\nstd_msgs/Header header\n"
            "vision_msgs/ObjectHypothesisWithPose[] results\nvision_msgs/BoundingBox3D bbox\n"
            "sensor_msgs/PointCloud2 source_cloud\nbool is_tracking\nstring tracking_id\n")
    bag = write_link_bag(tmp_path / "foxy", odometry=False, msgdef=foxy)
    with pytest.raises(ValueError, match="vision_msgs/msg/Detection3D has fields"):
        read_detections(bag, "/ego/detections")


def test_without_rosbags_the_extra_is_named(hide_modules, bag):
    from freealign._extras import MissingExtraError

    hide_modules("rosbags")
    with pytest.raises(MissingExtraError, match=r"freealign\[ros\]"):
        read_detections(bag, "/ego/detections")
