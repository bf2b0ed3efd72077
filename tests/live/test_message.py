"""The binary detections message (freealign.live.message): round trip, size limit, validation."""

import struct

import numpy as np
import pytest

from freealign.geometry import se2_matrix
from freealign.live import message as m


def _message(n=5, gnss=True, **overrides):
    rng = np.random.default_rng(3)
    boxes = np.column_stack([rng.uniform(-50, 50, (n, 3)), rng.uniform(1, 5, (n, 3)),
                             rng.uniform(-np.pi, np.pi, n)])
    fields = {"agent": "car_1", "seq": 41, "capture_time_s": 1234.5678,
              "boxes": boxes, "labels": np.arange(n) % 3, "scores": rng.uniform(0, 1, n),
              "motion": se2_matrix(1.2, -0.1, 0.02), "odometry_pose": se2_matrix(30, 4, 1.0),
              "gnss_pose": se2_matrix(100.0, -20.0, -2.0) if gnss else None}
    return m.DetectionMessage(**(fields | overrides))


@pytest.mark.parametrize("gnss", [True, False])
def test_round_trip_keeps_every_field(gnss):
    msg = _message(gnss=gnss)
    data = m.encode_message(msg)
    assert data[:4] == m.MAGIC and data[4] == m.MESSAGE_VERSION
    assert len(data) == 76 + 24 * gnss + len("car_1") + 5 * 36
    back = m.decode_message(data)
    assert (back.agent, back.seq, back.capture_time_s) == ("car_1", 41, 1234.5678)
    np.testing.assert_allclose(back.boxes, msg.boxes, atol=1e-4)
    np.testing.assert_array_equal(back.labels, msg.labels)
    np.testing.assert_allclose(back.scores, msg.scores, atol=1e-6)
    np.testing.assert_allclose(back.motion, msg.motion, atol=1e-12)
    np.testing.assert_allclose(back.odometry_pose, msg.odometry_pose, atol=1e-12)
    if gnss:
        np.testing.assert_allclose(back.gnss_pose, msg.gnss_pose, atol=1e-12)
    else:
        assert back.gnss_pose is None


def test_empty_message_and_the_largest_one_fit():
    empty = m.decode_message(m.encode_message(_message(n=0, gnss=False)))
    assert empty.boxes.shape == (0, 7) and empty.labels.shape == (0,)
    largest = m.encode_message(_message(n=m.MAX_BOXES))
    assert len(largest) <= m.MAX_MESSAGE_BYTES
    assert len(m.decode_message(largest).boxes) == m.MAX_BOXES


def _kind(data: bytes) -> str:
    with pytest.raises(m.MessageError) as info:
        m.decode_message(data)
    assert isinstance(info.value, ValueError)
    return info.value.kind


def test_malformed_payloads_are_rejected_by_cause():
    good = m.encode_message(_message())
    assert _kind(b"") == "truncated"
    assert _kind(good[:-1]) == "truncated"
    assert _kind(good + b"\0") == "truncated"
    assert _kind(b"XXXX" + good[4:]) == "magic"
    assert _kind(good[:4] + bytes([2]) + good[5:]) == "version"
    assert _kind(good[:5] + bytes([0x81]) + good[6:]) == "value"
    assert _kind(b"\0" * (m.MAX_MESSAGE_BYTES + 1)) == "oversized"
    many = bytearray(good)
    struct.pack_into("<I", many, 24, m.MAX_BOXES + 1)
    assert _kind(bytes(many)) == "oversized"
    bad_agent = bytearray(good)
    bad_agent[100:101] = b"/"
    assert _kind(bytes(bad_agent)) == "agent"


def test_nan_and_out_of_range_values_are_rejected():
    good = bytearray(m.encode_message(_message()))
    boxes_at = 100 + len("car_1")
    for offset, kind in ((16, "not_finite"), (28, "not_finite"), (76, "not_finite"),
                         (boxes_at, "not_finite")):
        data = bytearray(good)
        struct.pack_into("<d" if offset < boxes_at else "<f", data, offset, float("nan"))
        assert _kind(bytes(data)) == kind, offset
    size = bytearray(good)
    struct.pack_into("<f", size, boxes_at + 12, -1.0)  # l of box 0
    assert _kind(bytes(size)) == "value"
    score = bytearray(good)
    struct.pack_into("<f", score, len(good) - 4, 1.5)
    assert _kind(bytes(score)) == "value"
    label = bytearray(good)
    struct.pack_into("<i", label, boxes_at + 5 * 28, -3)
    assert _kind(bytes(label)) == "value"


def test_random_corruption_never_raises_anything_but_message_error():
    good = m.encode_message(_message())
    rng = np.random.default_rng(0)
    for _ in range(300):
        data = bytearray(good)
        for k in rng.integers(0, len(data), int(rng.integers(1, 6))):
            data[k] = int(rng.integers(0, 256))
        try:
            m.decode_message(bytes(data))
        except m.MessageError:
            pass


@pytest.mark.parametrize(("field", "value", "match"), [
    ("agent", "a/b", "agent"), ("seq", -1, "seq"), ("seq", 1.5, "seq"),
    ("capture_time_s", float("nan"), "capture_time_s"),
    ("boxes", np.zeros((2, 6)), "boxes"), ("boxes", np.full((1, 7), np.nan), "boxes"),
    ("boxes", np.zeros((m.MAX_BOXES + 1, 7)), "boxes"),
    ("labels", np.zeros(4, dtype=int), "labels"), ("labels", np.zeros(5), "labels"),
    ("scores", np.full(5, 2.0), "scores"), ("motion", np.eye(4), "motion"),
    ("odometry_pose", 2 * np.eye(3), "odometry_pose"), ("gnss_pose", np.ones((3, 3)),
                                                        "gnss_pose"),
])
def test_bad_fields_raise_value_error_naming_them(field, value, match):
    with pytest.raises(ValueError, match=match):
        _message(**{field: value})


def test_encode_rejects_other_objects():
    with pytest.raises(ValueError, match="message"):
        m.encode_message({"agent": "a"})
