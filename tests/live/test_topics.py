"""The live runtime's key expressions and JSON payloads (freealign.live.topics)."""

import numpy as np
import pytest

from freealign.live import topics


def _pose(**overrides):
    fields = {"agent": "ego-1", "collaborator": "rsu_2", "seq": 7, "success": True,
              "reason_code": "ok", "reason": "ok", "transform_4x4": np.eye(4),
              "covariance": np.diag([0.01, 0.01, 1e-4]), "evidence": float("nan"),
              "frames_tracked": 3, "lag_frames": 1, "clock_offset_s": None,
              "capture_time_s": 10.0, "received_s": 10.2, "published_s": 10.21}
    return topics.pose_record(**(fields | overrides))


def test_keys_round_trip_and_reject_bad_ids():
    assert topics.poses_key("ego-1") == "freealign/ego-1/poses"
    assert topics.detections_key("*") == "freealign/*/detections"
    assert topics.key_agent(topics.fused_key("a_b")) == ("a_b", "fused")
    for bad in ("", "a/b", "a*", "x" * 65, 3):
        with pytest.raises(ValueError, match="agent"):
            topics.poses_key(bad)
    with pytest.raises(ValueError, match="key"):
        topics.key_agent("freealign/a/b/poses")


def test_pose_payload_round_trip_writes_nan_as_null():
    record = topics.decode_json(topics.encode_json(_pose()), "poses")
    assert record["evidence"] is None and record["clock_offset_s"] is None
    np.testing.assert_array_equal(record["transform_4x4"], np.eye(4))
    assert record["covariance"][2][2] == pytest.approx(1e-4)
    assert (record["agent"], record["collaborator"], record["seq"]) == ("ego-1", "rsu_2", 7)


def test_fused_payload_checks_shapes():
    record = topics.fused_record(agent="a", seq=1, capture_time_s=0.5,
                                 own_boxes=np.ones((2, 7)), own_scores=[0.9, 0.8],
                                 fused_boxes=np.zeros((0, 7)), fused_scores=[],
                                 collaborators={"b": np.ones((1, 7))})
    decoded = topics.decode_json(topics.encode_json(record), "fused")
    assert decoded["own"]["boxes"] == np.ones((2, 7)).tolist()
    assert decoded["fused"]["boxes"] == [] and decoded["collaborators"]["b"][0][6] == 1.0
    with pytest.raises(ValueError, match="scores"):
        topics.fused_record(agent="a", seq=1, capture_time_s=0.5, own_boxes=np.ones((2, 7)),
                            own_scores=[1.0], fused_boxes=[], fused_scores=[],
                            collaborators={})
    with pytest.raises(ValueError, match="transform_4x4"):
        _pose(transform_4x4=np.eye(3))


@pytest.mark.parametrize("payload, match", [
    (b"\xff", "UTF-8"), (b"[1]", "object"), (b'{"version": 2}', "version"),
    (b'{"version": 1, "agent": "a"}', "missing")])
def test_decode_rejects_malformed_payloads(payload, match):
    with pytest.raises(ValueError, match=match):
        topics.decode_json(payload, "poses")
