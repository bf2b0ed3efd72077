"""The binary detections message of the live runtime (version 1), its encoder and validator.

One message per agent and sensor frame, published on ``freealign/<agent>/detections``
(:func:`freealign.live.topics.detections_key`). Little-endian, fixed header then arrays:

==========  ==============  ================================================================
offset      type            field
==========  ==============  ================================================================
0           4 bytes         magic ``b"FADT"``
4           uint8           version (:data:`MESSAGE_VERSION`, 1)
5           uint8           flags: bit 0 set when the GNSS pose is present; other bits 0
6           uint8           ``A``: length of the agent id in bytes (1-64)
7           uint8           reserved, 0
8           uint64          sequence number (the sender's frame counter, +1 per frame)
16          float64         capture time (s) on the sender's own clock
24          uint32          ``N``: number of boxes (<= :data:`MAX_BOXES`)
28          3 x float64     motion ``x [m], y [m], yaw [rad]``: ``T_prev_from_now``, the
                            sender's own motion since its previous message (sequence number
                            minus 1; the identity on its first)
52          3 x float64     odometry pose ``x, y, yaw``: ``T_odom_from_now``, the sender's
                            pose in its own odometry origin (fixed for the sender, unknown to
                            the others; only differences of it are used)
76          3 x float64     GNSS pose ``x, y, yaw``, ``T_global_from_now`` (only with flag 0)
76 or 100   ``A`` bytes     agent id, ASCII ``A-Z a-z 0-9 _ -``
...         N x 7 float32   boxes ``x, y, z [m], l, w, h [m], yaw [rad]``, in the sender's
                            frame at the capture time (right-handed, x forward, z up)
...         N x int32       labels (class ids, :mod:`freealign.datasets.labels`; >= 0)
...         N x float32     scores in ``[0, 1]``
==========  ==============  ================================================================

The length must be exactly what the header announces and at most :data:`MAX_MESSAGE_BYTES`;
every number must be finite, sizes positive, scores within ``[0, 1]``. :func:`decode_message`
raises :class:`MessageError` (a :class:`ValueError`) with a short ``kind`` for anything else, so
that a receiver can count its drops by cause. Both odometry fields are sent: the motion is
what a sender knows between two frames, the pose lets a receiver that missed messages (loss)
still get the motion between the two it has (``inv(pose_prev) @ pose_now``).

Mapping to ROS 2 (docs/live.md): the boxes, labels and scores are a
``vision_msgs/Detection3DArray`` (``header.stamp`` = capture time, ``header.frame_id`` = the
agent's base frame; one ``Detection3D`` per box with ``bbox.center`` = ``x, y, z`` and the yaw
as a quaternion about z, ``bbox.size`` = ``l, w, h``, one ``ObjectHypothesisWithPose`` of
``class_id`` = label and ``score``); the odometry pose and the GNSS pose are each a
``geometry_msgs/TransformStamped`` (``odom`` -> base frame, ``map`` -> base frame, z = 0, the
yaw as a quaternion); the sequence number has no ROS 2 header field (``std_msgs/Header``
dropped ``seq``): a bridge writes it, as text, into each ``Detection3D``'s ``id``.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from freealign.geometry import se2_matrix
from freealign.live.topics import check_agent_id

__all__ = [
    "MAGIC",
    "MAX_BOXES",
    "MAX_MESSAGE_BYTES",
    "MESSAGE_VERSION",
    "DetectionMessage",
    "MessageError",
    "decode_message",
    "encode_message",
]

MAGIC = b"FADT"
"""The first four bytes of every detections message."""

MESSAGE_VERSION = 1
"""The version of the binary format this module writes and reads."""

MAX_BOXES = 1024
"""The most boxes one message may carry."""

MAX_MESSAGE_BYTES = 65536
"""The largest message accepted (bytes); :data:`MAX_BOXES` boxes with a GNSS pose fit."""

_HEADER = struct.Struct("<4sBBBBQdI3d3d")
_GNSS = struct.Struct("<3d")
_FLAG_GNSS = 0x01
_BOX_BYTES = 7 * 4 + 4 + 4
_MAX_COORDINATE_M = 1e5
_MAX_SIZE_M = 100.0
_MAX_SEQ = 2**63 - 1


class MessageError(ValueError):
    """A detections message that is not valid.

    Attributes:
        kind: the cause, one word: ``"oversized"``, ``"truncated"``, ``"magic"``,
            ``"version"``, ``"agent"``, ``"not_finite"`` or ``"value"``.
    """

    def __init__(self, kind: str, message: str) -> None:
        super().__init__(message)
        self.kind = kind


def _se2_params(T: NDArray[np.float64]) -> tuple[float, float, float]:
    return float(T[0, 2]), float(T[1, 2]), float(math.atan2(T[1, 0], T[0, 0]))


def _check_pose(value: ArrayLike | None, name: str) -> NDArray[np.float64]:
    T = np.asarray(np.eye(3) if value is None else value, dtype=np.float64)
    if T.shape != (3, 3) or not np.isfinite(T).all():
        raise ValueError(f"{name}: expected a finite (3, 3) SE(2) matrix, got shape {T.shape}")
    R = T[:2, :2]
    if not np.allclose(R @ R.T, np.eye(2), atol=1e-6) or np.linalg.det(R) < 0 or (
            not np.allclose(T[2], [0.0, 0.0, 1.0])):
        raise ValueError(f"{name}: expected a rigid SE(2) matrix, got {T.tolist()}")
    return T


@dataclass(frozen=True)
class DetectionMessage:
    """One agent's detections of one sensor frame (the fields of the binary format).

    Attributes:
        agent: the sender's id (:func:`freealign.live.topics.check_agent_id`).
        seq: its sequence number (>= 0, +1 per frame).
        capture_time_s: the capture time (s) on the sender's own clock.
        boxes: ``(N, 7)`` ``x, y, z [m], l, w, h [m], yaw [rad]`` in the sender's frame.
        labels: ``(N,)`` int64 class ids (>= 0).
        scores: ``(N,)`` float64 in ``[0, 1]``.
        motion: ``(3, 3)`` SE(2) ``T_prev_from_now`` since the sender's previous message.
        odometry_pose: ``(3, 3)`` SE(2) ``T_odom_from_now`` in the sender's odometry origin.
        gnss_pose: ``(3, 3)`` SE(2) ``T_global_from_now`` reported by its GNSS, or None.

    Raises:
        ValueError: a field of the wrong shape, type or range (the message names it).
    """

    agent: str
    seq: int
    capture_time_s: float
    boxes: NDArray[np.float64]
    labels: NDArray[np.int64]
    scores: NDArray[np.float64]
    motion: NDArray[np.float64] = field(default_factory=lambda: np.eye(3))
    odometry_pose: NDArray[np.float64] = field(default_factory=lambda: np.eye(3))
    gnss_pose: NDArray[np.float64] | None = None

    def __post_init__(self) -> None:
        check_agent_id(self.agent)
        if isinstance(self.seq, bool) or not isinstance(self.seq, (int, np.integer)) or (
                not 0 <= int(self.seq) <= _MAX_SEQ):
            raise ValueError(f"seq: expected an integer in [0, 2**63), got {self.seq!r}")
        if not isinstance(self.capture_time_s, (int, float, np.floating)) or (
                not math.isfinite(self.capture_time_s)):
            raise ValueError(f"capture_time_s: expected a finite number (s), got "
                             f"{self.capture_time_s!r}")
        boxes = np.asarray(self.boxes, dtype=np.float64)
        if boxes.size == 0:
            boxes = np.zeros((0, 7))
        if boxes.ndim != 2 or boxes.shape[1] != 7:
            raise ValueError(f"boxes: expected shape (N, 7), got {np.shape(self.boxes)}")
        if len(boxes) > MAX_BOXES:
            raise ValueError(f"boxes: expected at most MAX_BOXES={MAX_BOXES}, got {len(boxes)}")
        _check_box_values(boxes, "boxes", ValueError)
        n = len(boxes)
        labels = np.asarray(self.labels).reshape(-1) if np.size(self.labels) else np.zeros(
            0, dtype=np.int64)
        if len(labels) != n or (n and labels.dtype.kind not in "iu"):
            raise ValueError(f"labels: expected {n} integer class ids, got {np.shape(self.labels)}"
                             f" of {labels.dtype}")
        if n and (labels.min() < 0 or labels.max() > np.iinfo(np.int32).max):
            raise ValueError("labels: expected class ids in [0, 2**31)")
        scores = np.asarray(self.scores, dtype=np.float64).reshape(-1) if np.size(
            self.scores) else np.zeros(0)
        if len(scores) != n:
            raise ValueError(f"scores: expected {n} values, got {np.shape(self.scores)}")
        if not (np.isfinite(scores).all() and (scores >= 0).all() and (scores <= 1).all()):
            raise ValueError("scores: expected finite values in [0, 1]")
        object.__setattr__(self, "seq", int(self.seq))
        object.__setattr__(self, "capture_time_s", float(self.capture_time_s))
        object.__setattr__(self, "boxes", boxes)
        object.__setattr__(self, "labels", labels.astype(np.int64))
        object.__setattr__(self, "scores", scores)
        object.__setattr__(self, "motion", _check_pose(self.motion, "motion"))
        object.__setattr__(self, "odometry_pose", _check_pose(self.odometry_pose,
                                                              "odometry_pose"))
        if self.gnss_pose is not None:
            object.__setattr__(self, "gnss_pose", _check_pose(self.gnss_pose, "gnss_pose"))


def _check_box_values(boxes: NDArray[np.float64], name: str, error: type) -> None:
    def fail(kind: str, text: str) -> None:
        raise (MessageError(kind, text) if error is MessageError else ValueError(text))

    if not np.isfinite(boxes).all():
        fail("not_finite", f"{name}: expected finite values, got NaN or inf")
    if (np.abs(boxes[:, :3]) > _MAX_COORDINATE_M).any():
        fail("value", f"{name}: centres beyond {_MAX_COORDINATE_M:g} m")
    sizes = boxes[:, 3:6]
    if ((sizes <= 0) | (sizes > _MAX_SIZE_M)).any():
        fail("value", f"{name}: sizes l, w, h must lie in (0, {_MAX_SIZE_M:g}] m")


def encode_message(message: DetectionMessage) -> bytes:
    """The binary form of ``message`` (module docstring), at most :data:`MAX_MESSAGE_BYTES`.

    Boxes and scores travel as float32 (about 1 mm at 1 km), labels as int32.

    Raises:
        ValueError: ``message`` is not a :class:`DetectionMessage`.
    """
    if not isinstance(message, DetectionMessage):
        raise ValueError(  # noqa: TRY004 (bad input is ValueError)
            f"message: expected a DetectionMessage, got {type(message).__name__}")
    agent = message.agent.encode("ascii")
    flags = _FLAG_GNSS if message.gnss_pose is not None else 0
    parts = [_HEADER.pack(MAGIC, MESSAGE_VERSION, flags, len(agent), 0, message.seq,
                          message.capture_time_s, len(message.boxes),
                          *_se2_params(message.motion), *_se2_params(message.odometry_pose))]
    if message.gnss_pose is not None:
        parts.append(_GNSS.pack(*_se2_params(message.gnss_pose)))
    parts += [agent, message.boxes.astype("<f4").tobytes(),
              message.labels.astype("<i4").tobytes(), message.scores.astype("<f4").tobytes()]
    return b"".join(parts)


def decode_message(payload: bytes | bytearray | memoryview) -> DetectionMessage:
    """The :class:`DetectionMessage` of a binary payload, validated (module docstring).

    Raises:
        MessageError: oversized, truncated or too long, bad magic, another version, unknown
            flags, a bad agent id, a NaN / inf anywhere, or a value out of range (``kind``
            says which).
    """
    data = bytes(payload)
    if len(data) > MAX_MESSAGE_BYTES:
        raise MessageError("oversized", f"payload: {len(data)} bytes > MAX_MESSAGE_BYTES="
                                        f"{MAX_MESSAGE_BYTES}")
    if len(data) < _HEADER.size:
        raise MessageError("truncated", f"payload: {len(data)} bytes, shorter than the "
                                        f"{_HEADER.size}-byte header")
    (magic, version, flags, n_agent, reserved, seq, capture, n, *poses) = _HEADER.unpack_from(
        data, 0)
    if magic != MAGIC:
        raise MessageError("magic", f"payload: magic {magic!r}, expected {MAGIC!r}")
    if version != MESSAGE_VERSION:
        raise MessageError("version", f"payload: version {version}, this reader knows "
                                      f"{MESSAGE_VERSION}")
    if flags & ~_FLAG_GNSS or reserved:
        raise MessageError("value", f"payload: unknown flags {flags:#04x} / reserved "
                                    f"{reserved}")
    if n > MAX_BOXES:
        raise MessageError("oversized", f"payload: {n} boxes > MAX_BOXES={MAX_BOXES}")
    offset = _HEADER.size
    gnss = None
    if flags & _FLAG_GNSS:
        if len(data) < offset + _GNSS.size:
            raise MessageError("truncated", "payload: cut short in the GNSS pose")
        gnss = _GNSS.unpack_from(data, offset)
        offset += _GNSS.size
    expected = offset + n_agent + n * _BOX_BYTES
    if len(data) != expected:
        raise MessageError("truncated", f"payload: {len(data)} bytes, the header announces "
                                        f"{expected}")
    try:
        agent = check_agent_id(data[offset:offset + n_agent].decode("ascii"))
    except (UnicodeDecodeError, ValueError) as error:
        raise MessageError("agent", f"payload: bad agent id ({error})") from None
    offset += n_agent
    with np.errstate(invalid="ignore"):  # a signalling NaN is caught below, not warned about
        boxes = np.frombuffer(data, "<f4", 7 * n, offset).reshape(n, 7).astype(np.float64)
        offset += 28 * n
        labels = np.frombuffer(data, "<i4", n, offset).astype(np.int64)
        scores = np.frombuffer(data, "<f4", n, offset + 4 * n).astype(np.float64)
    numbers = np.array([capture, *poses, *(gnss or ())], dtype=np.float64)
    if not (np.isfinite(numbers).all() and np.isfinite(scores).all()):
        raise MessageError("not_finite", "payload: NaN or inf in the header or scores")
    _check_box_values(boxes, "boxes", MessageError)
    if n and labels.min() < 0:
        raise MessageError("value", "payload: negative label")
    if ((scores < 0) | (scores > 1)).any():
        raise MessageError("value", "payload: score outside [0, 1]")
    if seq > _MAX_SEQ:
        raise MessageError("value", f"payload: sequence number {seq} >= 2**63")
    return DetectionMessage(
        agent=agent, seq=seq, capture_time_s=capture, boxes=boxes, labels=labels,
        scores=scores, motion=se2_matrix(*poses[:3]), odometry_pose=se2_matrix(*poses[3:]),
        gnss_pose=None if gnss is None else se2_matrix(*gnss))
