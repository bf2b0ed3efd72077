"""ROS 2 bags (rosbag2, SQLite or MCAP) through the ``rosbags`` package (``pip install
'freealign[ros]'``): detections as ``vision_msgs/msg/Detection3DArray``, odometry as
``nav_msgs/msg/Odometry`` (docs/streams.md).

``vision_msgs`` is not in rosbags' built-in type stores, so :func:`make_typestore` registers
the definitions of :data:`VISION_MSGS_DEFINITIONS` (vision_msgs 4, the layout of ROS 2 Humble
and later) in rosbags' Humble store. A bag that stores its own message definitions (rosbag2
since Iron) is checked against them: a bag recorded with another layout (vision_msgs 2/3 of
Foxy/Galactic, whose ``Detection3D`` has ``source_cloud`` and tracking fields) raises
``ValueError`` instead of being misread.

Conventions (REP 103, as docs/design.md section 2): each message's boxes are in its
``header.frame_id`` (right-handed, x forward, z up). A ``Detection3D``'s ``bbox.center`` is
the box centre and orientation, ``bbox.size`` its extent along the box's own x, y, z: the
row ``[x, y, z, size.x, size.y, size.z, yaw]``, yaw the heading of the box's x axis projected
onto the ground plane. The message's time is ``header.stamp``, or the time it was recorded
where the stamp is zero.
"""

from __future__ import annotations

import re
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from freealign._extras import require
from freealign._validation import as_boxes, as_finite_array
from freealign.datasets.labels import OTHER, dair_label
from freealign.geometry import se2_inverse, se2_matrix, wrap_angle

__all__ = [
    "DETECTIONS_TYPE",
    "ODOMETRY_TYPE",
    "VISION_MSGS_DEFINITIONS",
    "Detections",
    "Odometry",
    "bag_topics",
    "class_label",
    "detection_array_message",
    "make_typestore",
    "motion_between",
    "odometry_message",
    "pair_by_time",
    "pose_at",
    "read_detections",
    "read_odometry",
]

DETECTIONS_TYPE = "vision_msgs/msg/Detection3DArray"
ODOMETRY_TYPE = "nav_msgs/msg/Odometry"

VISION_MSGS_DEFINITIONS: dict[str, str] = {
    "vision_msgs/msg/ObjectHypothesis": "string class_id\nfloat64 score\n",
    "vision_msgs/msg/ObjectHypothesisWithPose": (
        "vision_msgs/ObjectHypothesis hypothesis\ngeometry_msgs/PoseWithCovariance pose\n"),
    "vision_msgs/msg/BoundingBox3D": "geometry_msgs/Pose center\ngeometry_msgs/Vector3 size\n",
    "vision_msgs/msg/Detection3D": (
        "std_msgs/Header header\nvision_msgs/ObjectHypothesisWithPose[] results\n"
        "vision_msgs/BoundingBox3D bbox\nstring id\n"),
    "vision_msgs/msg/Detection3DArray": (
        "std_msgs/Header header\nvision_msgs/Detection3D[] detections\n"),
}
"""The vision_msgs 4 (ROS 2 Humble and later) messages freealign reads, as ``.msg`` text:
type name -> fields, in the order of their CDR serialisation."""


def _rosbags() -> Any:
    require("reading ROS 2 bags", "ros")
    import rosbags.rosbag2
    import rosbags.typesys

    return rosbags


def make_typestore() -> Any:
    """rosbags' ROS 2 Humble type store with :data:`VISION_MSGS_DEFINITIONS` registered.

    Raises:
        MissingExtraError: rosbags is not installed.
    """
    rosbags = _rosbags()
    typesys = rosbags.typesys
    store = typesys.get_typestore(typesys.Stores.ROS2_HUMBLE)
    types: dict[str, Any] = {}
    for name, text in VISION_MSGS_DEFINITIONS.items():
        if name not in store.types:
            types.update(typesys.get_types_from_msg(text, name))
    store.register(types)
    return store


@dataclass(frozen=True)
class Detections:
    """One ``Detection3DArray`` message.

    Attributes:
        stamp_s: ``header.stamp`` (s), or the recording time where the stamp is zero.
        frame_id: ``header.frame_id``: the frame the boxes are in.
        boxes: ``(N, 7)`` ``[x, y, z, l, w, h, yaw]`` (m, rad).
        labels: ``(N,)`` classes (:func:`class_label` of each detection's best hypothesis), or
            None where no detection of the message has a hypothesis.
        scores: ``(N,)`` the best hypothesis's score (1.0 where a detection has none).
    """

    stamp_s: float
    frame_id: str
    boxes: NDArray[np.float64]
    labels: NDArray[np.int64] | None
    scores: NDArray[np.float64]


@dataclass(frozen=True)
class Odometry:
    """The poses of one ``nav_msgs/Odometry`` topic, in time order.

    Attributes:
        stamps_s: ``(K,)`` ``header.stamp`` (s), increasing.
        poses: ``(K, 3, 3)`` SE(2) ``T_odom_from_child``: ``pose.pose`` projected onto the
            ground plane (x, y and the heading of the child frame's x axis).
        frame_id: ``header.frame_id`` of the first message (the odometry frame).
        child_frame_id: ``child_frame_id`` of the first message (the moving frame).
    """

    stamps_s: NDArray[np.float64]
    poses: NDArray[np.float64]
    frame_id: str
    child_frame_id: str


def class_label(class_id: str) -> int:
    """The integer class of a hypothesis's ``class_id``: the integer itself where it is one
    (``"1"``), else the class name's label (:func:`freealign.datasets.labels.dair_label`: car,
    van, truck, bus -> car; pedestrian; cyclist...; any other name -> other)."""
    text = class_id.strip()
    if re.fullmatch(r"[+-]?\d+", text):
        return int(text)
    return dair_label(text)


def _yaw(q: Any) -> float:
    """Heading of the rotated x axis, projected onto the ground plane (rad)."""
    x, y, z, w = float(q.x), float(q.y), float(q.z), float(q.w)
    return float(np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z)))


def _stamp_s(header: Any, recorded_ns: int) -> float:
    sec, nanosec = int(header.stamp.sec), int(header.stamp.nanosec)
    if sec == 0 and nanosec == 0:
        return recorded_ns * 1e-9
    return sec + nanosec * 1e-9


def _fields(text: str) -> list[str]:
    """Field names of one ``.msg`` section (constants and comments left out)."""
    names = []
    for line in text.splitlines():
        body = line.split("#", 1)[0].strip()
        parts = body.split()
        if len(parts) < 2 or "=" in parts[1] or (len(parts) > 2 and parts[2].startswith("=")):
            continue  # not a field, or a constant
        names.append(parts[1])
    return names


def _stored_definitions(text: str, msgtype: str) -> dict[str, str]:
    """The sections of a bag's concatenated message definition, by full type name."""
    sections: dict[str, str] = {}
    name, lines = msgtype, []
    for line in text.splitlines():
        if re.fullmatch(r"=+", line.strip()):
            sections[name] = "\n".join(lines)
            name, lines = "", []
        elif line.startswith("MSG: ") and not lines:
            pkg, _, typ = line[5:].strip().partition("/")
            name = f"{pkg}/msg/{typ.rpartition('/')[2]}"
        else:
            lines.append(line)
    sections[name] = "\n".join(lines)
    return sections


def _check_definition(connection: Any, where: str) -> None:
    msgdef = getattr(connection, "msgdef", None)
    text = getattr(msgdef, "data", "") or ""
    if not text.strip():
        return
    for name, section in _stored_definitions(text, connection.msgtype).items():
        ours = VISION_MSGS_DEFINITIONS.get(name)
        if ours is not None and _fields(section) != _fields(ours):
            raise ValueError(
                f"{where}: the bag's {name} has fields {_fields(section)}, expected "
                f"{_fields(ours)} (vision_msgs 4, ROS 2 Humble and later)")


def _open(bag: str | Path) -> Any:
    rosbags = _rosbags()
    path = Path(bag)
    if not path.exists():
        raise ValueError(f"{path}: no such bag (a rosbag2 folder)")
    try:
        reader = rosbags.rosbag2.Reader(path)
        reader.open()
    except (rosbags.rosbag2.ReaderError, FileNotFoundError) as exc:
        raise ValueError(f"{path}: not a readable rosbag2 bag ({exc})") from exc
    return reader


def bag_topics(bag: str | Path) -> dict[str, str]:
    """Topic -> message type of every connection of ``bag``."""
    reader = _open(bag)
    try:
        return {c.topic: c.msgtype for c in reader.connections}
    finally:
        reader.close()


def _messages(bag: str | Path, topic: str, msgtype: str) -> Iterator[tuple[Any, int]]:
    """``(message, recorded time ns)`` of ``topic``, in recording order."""
    store = make_typestore()
    reader = _open(bag)
    try:
        connections = [c for c in reader.connections if c.topic == topic]
        if not connections:
            topics = ", ".join(f"{c.topic} ({c.msgtype})" for c in reader.connections)
            raise ValueError(f"{bag}: no topic {topic!r}; the bag has {topics or 'no topics'}")
        for c in connections:
            if c.msgtype != msgtype:
                raise ValueError(f"{bag}: topic {topic} carries {c.msgtype}, expected {msgtype}")
            _check_definition(c, f"{bag}: {topic}")
        for connection, recorded_ns, raw in reader.messages(connections=connections):
            yield store.deserialize_cdr(raw, connection.msgtype), int(recorded_ns)
    finally:
        reader.close()


def _detections(message: Any, recorded_ns: int) -> Detections:
    rows, labels, scores, labelled = [], [], [], False
    for det in message.detections:
        c, s = det.bbox.center, det.bbox.size
        rows.append([c.position.x, c.position.y, c.position.z, s.x, s.y, s.z,
                     _yaw(c.orientation)])
        best = max(det.results, key=lambda r: r.hypothesis.score, default=None)
        if best is None:
            labels.append(OTHER)
            scores.append(1.0)
        else:
            labelled = True
            labels.append(class_label(best.hypothesis.class_id))
            scores.append(float(best.hypothesis.score))
    stamp = _stamp_s(message.header, recorded_ns)
    boxes = as_boxes(np.array(rows) if rows else np.zeros((0, 7)),
                     f"detections at {stamp:.6f} s")
    return Detections(stamp_s=stamp, frame_id=str(message.header.frame_id), boxes=boxes,
                      labels=np.array(labels, dtype=np.int64) if labelled else None,
                      scores=np.array(scores, dtype=np.float64))


def read_detections(bag: str | Path, topic: str) -> list[Detections]:
    """Every ``Detection3DArray`` of ``topic``, sorted by :attr:`Detections.stamp_s`.

    Raises:
        ValueError: no such bag or topic, another message type, a stored definition of
            another layout, boxes with non-positive sizes.
        MissingExtraError: rosbags is not installed.
    """
    out = [_detections(m, t) for m, t in _messages(bag, topic, DETECTIONS_TYPE)]
    return sorted(out, key=lambda d: d.stamp_s)


def read_odometry(bag: str | Path, topic: str) -> Odometry:
    """The ``nav_msgs/Odometry`` poses of ``topic``, sorted by stamp (equal stamps: the
    first kept).

    Raises:
        ValueError: no such bag or topic, another message type, no message.
        MissingExtraError: rosbags is not installed.
    """
    rows, frame_id, child = [], "", ""
    for message, recorded_ns in _messages(bag, topic, ODOMETRY_TYPE):
        p = message.pose.pose
        if not rows:
            frame_id, child = str(message.header.frame_id), str(message.child_frame_id)
        rows.append((_stamp_s(message.header, recorded_ns), float(p.position.x),
                     float(p.position.y), _yaw(p.orientation)))
    if not rows:
        raise ValueError(f"{bag}: topic {topic} has no message")
    rows.sort(key=lambda r: r[0])
    stamps = np.array([r[0] for r in rows])
    keep = np.concatenate([[True], np.diff(stamps) > 0])
    poses = np.array([se2_matrix(x, y, yaw) for _, x, y, yaw in rows])
    return Odometry(stamps_s=stamps[keep], poses=poses[keep], frame_id=frame_id,
                    child_frame_id=child)


def pose_at(odometry: Odometry, t_s: float) -> NDArray[np.float64] | None:
    """``(3, 3)`` ``T_odom_from_child`` at ``t_s``, interpolated linearly in x, y and yaw
    between the two odometry poses around it; None outside the odometry's time span."""
    stamps = odometry.stamps_s
    if not np.isfinite(t_s) or t_s < stamps[0] or t_s > stamps[-1]:
        return None
    k = int(np.searchsorted(stamps, t_s, side="right")) - 1
    if k >= len(stamps) - 1:
        return odometry.poses[-1].copy()
    a, b = odometry.poses[k], odometry.poses[k + 1]
    f = (t_s - stamps[k]) / (stamps[k + 1] - stamps[k])
    ya, yb = np.arctan2(a[1, 0], a[0, 0]), np.arctan2(b[1, 0], b[0, 0])
    yaw = ya + f * float(wrap_angle(yb - ya))
    xy = (1.0 - f) * a[:2, 2] + f * b[:2, 2]
    return se2_matrix(float(xy[0]), float(xy[1]), float(yaw))


def motion_between(odometry: Odometry, t_prev_s: float, t_now_s: float
                   ) -> NDArray[np.float64] | None:
    """``(3, 3)`` ``T_prev_from_now`` of the odometry's child frame between two times:
    ``inv(pose_at(t_prev)) @ pose_at(t_now)``; None where either time is outside the
    odometry's span."""
    prev, now = pose_at(odometry, t_prev_s), pose_at(odometry, t_now_s)
    if prev is None or now is None:
        return None
    return se2_inverse(prev) @ now


def pair_by_time(ego_stamps_s: ArrayLike, collab_stamps_s: ArrayLike, max_dt_s: float
                 ) -> list[tuple[int, int]]:
    """For each ego stamp in order, the collaborator message nearest in time, where it is at
    most ``max_dt_s`` away: ``(ego index, collaborator index)`` pairs (a collaborator message
    may serve several ego messages)."""
    a = np.atleast_1d(as_finite_array(ego_stamps_s, "ego_stamps_s"))
    b = np.atleast_1d(as_finite_array(collab_stamps_s, "collab_stamps_s"))
    if not (np.isfinite(max_dt_s) and max_dt_s >= 0):
        raise ValueError(f"max_dt_s: expected a finite number >= 0, got {max_dt_s!r}")
    pairs: list[tuple[int, int]] = []
    if len(b) == 0:
        return pairs
    for i, t in enumerate(a):
        j = int(np.argmin(np.abs(b - t)))
        if abs(b[j] - t) <= max_dt_s:
            pairs.append((i, j))
    return pairs


def _time(store: Any, t_s: float) -> Any:
    sec, nanosec = divmod(round(float(t_s) * 1e9), 1_000_000_000)
    return store.types["builtin_interfaces/msg/Time"](sec=int(sec), nanosec=int(nanosec))


def _header(store: Any, t_s: float, frame_id: str) -> Any:
    return store.types["std_msgs/msg/Header"](stamp=_time(store, t_s), frame_id=frame_id)


def _pose(store: Any, x: float, y: float, z: float, yaw: float) -> Any:
    types = store.types
    return types["geometry_msgs/msg/Pose"](
        position=types["geometry_msgs/msg/Point"](x=float(x), y=float(y), z=float(z)),
        orientation=types["geometry_msgs/msg/Quaternion"](
            x=0.0, y=0.0, z=float(np.sin(yaw / 2)), w=float(np.cos(yaw / 2))))


def detection_array_message(store: Any, stamp_s: float, frame_id: str, boxes: ArrayLike,
                            labels: Sequence[int] | None = None,
                            scores: Sequence[float] | None = None) -> Any:
    """A ``vision_msgs/msg/Detection3DArray`` of ``(N, 7)`` boxes (in ``frame_id``) for
    ``store`` (:func:`make_typestore`), one hypothesis per box (``class_id`` the label as
    text) where labels or scores are given, none otherwise."""
    B = as_boxes(boxes, "boxes")
    types = store.types
    covariance = np.zeros(36, dtype=np.float64)
    detections = []
    for k, (x, y, z, length, width, height, yaw) in enumerate(B):
        pose = _pose(store, x, y, z, yaw)
        results = []
        if labels is not None or scores is not None:
            hypothesis = types["vision_msgs/msg/ObjectHypothesis"](
                class_id=str(int(labels[k])) if labels is not None else "",
                score=float(scores[k]) if scores is not None else 1.0)
            results.append(types["vision_msgs/msg/ObjectHypothesisWithPose"](
                hypothesis=hypothesis,
                pose=types["geometry_msgs/msg/PoseWithCovariance"](pose=pose,
                                                                   covariance=covariance)))
        bbox = types["vision_msgs/msg/BoundingBox3D"](
            center=pose,
            size=types["geometry_msgs/msg/Vector3"](x=float(length), y=float(width),
                                                   z=float(height)))
        detections.append(types["vision_msgs/msg/Detection3D"](
            header=_header(store, stamp_s, frame_id), results=results, bbox=bbox, id=str(k)))
    return types[DETECTIONS_TYPE](header=_header(store, stamp_s, frame_id),
                                  detections=detections)


def odometry_message(store: Any, stamp_s: float, frame_id: str, child_frame_id: str,
                     T_odom_from_child: ArrayLike) -> Any:
    """A ``nav_msgs/msg/Odometry`` whose pose is the ``(3, 3)`` SE(2) ``T_odom_from_child``
    (z 0, zero covariances and twist)."""
    T = as_finite_array(T_odom_from_child, "T_odom_from_child")
    if T.shape != (3, 3):
        raise ValueError(f"T_odom_from_child: expected (3, 3), got {T.shape}")
    types = store.types
    zeros = np.zeros(36, dtype=np.float64)
    vector = types["geometry_msgs/msg/Vector3"]
    return types[ODOMETRY_TYPE](
        header=_header(store, stamp_s, frame_id), child_frame_id=child_frame_id,
        pose=types["geometry_msgs/msg/PoseWithCovariance"](
            pose=_pose(store, T[0, 2], T[1, 2], 0.0, float(np.arctan2(T[1, 0], T[0, 0]))),
            covariance=zeros),
        twist=types["geometry_msgs/msg/TwistWithCovariance"](
            twist=types["geometry_msgs/msg/Twist"](linear=vector(x=0.0, y=0.0, z=0.0),
                                                   angular=vector(x=0.0, y=0.0, z=0.0)),
            covariance=zeros.copy()))
