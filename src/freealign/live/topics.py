"""Key expressions of the live runtime and the JSON payloads a node publishes (version 1).

Every agent ``<agent>`` (an id of letters, digits, ``_`` and ``-``) uses three keys:

* ``freealign/<agent>/detections``: its own detections, in the binary message format of
  :mod:`freealign.live.message`;
* ``freealign/<agent>/poses``: one JSON object per link update (:func:`pose_record`);
* ``freealign/<agent>/fused``: one JSON object per own frame (:func:`fused_record`).

JSON payloads are UTF-8, plain numbers and lists, nan / inf as ``null``; every one carries
``"version": 1`` and ``"agent"`` (the publisher). Times are seconds on the named clock: the
``capture_time_s`` of a collaborator's message is on the collaborator's clock, everything else
on the publishing agent's own clock. Boxes are ``(N, 7)`` rows ``x, y, z [m], l, w, h [m],
yaw [rad]`` in the publishing agent's current frame (right-handed, x forward, z up).
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Mapping
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

__all__ = [
    "PAYLOAD_VERSION",
    "check_agent_id",
    "decode_json",
    "detections_key",
    "encode_json",
    "fused_key",
    "fused_record",
    "key_agent",
    "pose_record",
    "poses_key",
]

PAYLOAD_VERSION = 1
"""The version of the JSON payloads this module writes and reads."""

_AGENT_ID = re.compile(r"^[A-Za-z0-9_-]{1,64}$")
_KEY = re.compile(r"^freealign/([A-Za-z0-9_-]{1,64})/(detections|poses|fused)$")
_KINDS = ("detections", "poses", "fused")


def check_agent_id(agent: object) -> str:
    """``agent`` if it is a valid agent id (1-64 of ``A-Z a-z 0-9 _ -``).

    Raises:
        ValueError: anything else (a key expression must not hold ``/``, ``*`` or ``$``).
    """
    if not isinstance(agent, str) or not _AGENT_ID.match(agent):
        raise ValueError(f"agent: expected 1-64 of letters, digits, '_' and '-', got {agent!r}")
    return agent


def detections_key(agent: str) -> str:
    """``freealign/<agent>/detections``; ``agent="*"`` gives the subscription to all agents."""
    return _key(agent, "detections")


def poses_key(agent: str) -> str:
    """``freealign/<agent>/poses``; ``agent="*"`` gives the subscription to all agents."""
    return _key(agent, "poses")


def fused_key(agent: str) -> str:
    """``freealign/<agent>/fused``; ``agent="*"`` gives the subscription to all agents."""
    return _key(agent, "fused")


def _key(agent: str, kind: str) -> str:
    return f"freealign/{agent if agent == '*' else check_agent_id(agent)}/{kind}"


def key_agent(key: str) -> tuple[str, str]:
    """``(agent, kind)`` of a key written by :func:`detections_key` and its siblings.

    Raises:
        ValueError: a key that is not ``freealign/<agent>/<detections|poses|fused>``.
    """
    match = _KEY.match(str(key))
    if match is None:
        raise ValueError(f"key: expected freealign/<agent>/<{'|'.join(_KINDS)}>, got {key!r}")
    return match.group(1), match.group(2)


def _plain(value: Any) -> Any:
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, np.ndarray):
        return _plain(value.tolist())
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    return value


def encode_json(record: Mapping[str, Any]) -> bytes:
    """UTF-8 JSON of a payload, numpy values made plain and nan / inf written as ``null``."""
    return json.dumps(_plain(record), separators=(",", ":"), allow_nan=False).encode("utf-8")


def decode_json(payload: bytes | bytearray | memoryview, kind: str) -> dict[str, Any]:
    """A payload of ``freealign/<agent>/<kind>`` (``kind`` ``"poses"`` or ``"fused"``).

    Raises:
        ValueError: not UTF-8 JSON, not an object, another version, or a missing key.
    """
    required = {"poses": _POSE_KEYS, "fused": _FUSED_KEYS}
    if kind not in required:
        raise ValueError(f"kind: expected 'poses' or 'fused', got {kind!r}")
    try:
        record = json.loads(bytes(payload).decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as error:
        raise ValueError(f"{kind} payload: not UTF-8 JSON ({error})") from None
    if not isinstance(record, dict):  # a malformed payload is a bad value, not a bad type
        raise ValueError(  # noqa: TRY004
            f"{kind} payload: expected a JSON object, got {type(record).__name__}")
    if record.get("version") != PAYLOAD_VERSION:
        raise ValueError(f"{kind} payload: version {record.get('version')!r}, "
                         f"this reader knows {PAYLOAD_VERSION}")
    missing = [key for key in required[kind] if key not in record]
    if missing:
        raise ValueError(f"{kind} payload: missing {', '.join(missing)}")
    return record


_POSE_KEYS = ("version", "agent", "collaborator", "seq", "success", "reason_code", "reason",
              "transform_4x4", "covariance", "evidence", "frames_tracked", "lag_frames",
              "clock_offset_s", "capture_time_s", "received_s", "published_s")
_FUSED_KEYS = ("version", "agent", "seq", "capture_time_s", "own", "fused", "collaborators")


def pose_record(*, agent: str, collaborator: str, seq: int, success: bool, reason_code: str,
                reason: str, transform_4x4: ArrayLike | None, covariance: ArrayLike | None,
                evidence: float | None, frames_tracked: int, lag_frames: int | None,
                clock_offset_s: float | None, capture_time_s: float, received_s: float,
                published_s: float) -> dict[str, Any]:
    """The payload of ``freealign/<agent>/poses`` for one update of the link to ``collaborator``.

    Args:
        agent: the publishing (ego) agent.
        collaborator: the other end of the link.
        seq: the sequence number of the collaborator's message the update used.
        success: the link's verdict: True when the pose may be fused.
        reason_code: a :class:`freealign.ReasonCode` value (``"ok"`` when accepted).
        reason: the reason in words.
        transform_4x4: ``(4, 4)`` ``T_ego_from_collab`` (None when rejected).
        covariance: ``(3, 3)`` over ``x [m], y [m], yaw [rad]`` (None when unknown).
        evidence: the test's evidence, nats (None when no hypothesis).
        frames_tracked: frames the link's best hypothesis has been carried.
        lag_frames: the message's age in ego frames the tracker paired it with (None unknown).
        clock_offset_s: collaborator clock minus ego clock, s (None while unknown).
        capture_time_s: the message's capture time, s, on the collaborator's clock.
        received_s: when the message reached the node, s, ego clock.
        published_s: when this pose was published, s, ego clock.

    Raises:
        ValueError: an invalid agent id or a transform / covariance of the wrong shape.
    """
    for name, value, shape in (("transform_4x4", transform_4x4, (4, 4)),
                               ("covariance", covariance, (3, 3))):
        if value is not None and np.shape(value) != shape:
            raise ValueError(f"{name}: expected shape {shape}, got {np.shape(value)}")
    return {"version": PAYLOAD_VERSION, "agent": check_agent_id(agent),
            "collaborator": check_agent_id(collaborator), "seq": int(seq),
            "success": bool(success), "reason_code": str(reason_code), "reason": str(reason),
            "transform_4x4": None if transform_4x4 is None else np.asarray(transform_4x4),
            "covariance": None if covariance is None else np.asarray(covariance),
            "evidence": evidence, "frames_tracked": int(frames_tracked),
            "lag_frames": lag_frames, "clock_offset_s": clock_offset_s,
            "capture_time_s": float(capture_time_s), "received_s": float(received_s),
            "published_s": float(published_s)}


def _boxes(value: ArrayLike, name: str) -> np.ndarray:
    boxes = np.asarray(value, dtype=np.float64).reshape(-1, 7) if np.size(value) else (
        np.zeros((0, 7)))
    if boxes.ndim != 2 or boxes.shape[1] != 7:
        raise ValueError(f"{name}: expected (N, 7) boxes, got shape {np.shape(value)}")
    return boxes


def fused_record(*, agent: str, seq: int, capture_time_s: float, own_boxes: ArrayLike,
                 own_scores: ArrayLike, fused_boxes: ArrayLike, fused_scores: ArrayLike,
                 collaborators: Mapping[str, ArrayLike]) -> dict[str, Any]:
    """The payload of ``freealign/<agent>/fused`` for one of the agent's own frames.

    Args:
        agent: the publishing agent.
        seq: the sequence number of its own frame.
        capture_time_s: the frame's capture time, s, own clock.
        own_boxes: ``(N, 7)`` its own detections; ``own_scores`` ``(N,)``.
        fused_boxes: ``(M, 7)`` the fused detections; ``fused_scores`` ``(M,)``.
        collaborators: collaborator id -> ``(K, 7)`` its boxes moved into this agent's frame
            by the link's accepted pose (accepted links only).

    Raises:
        ValueError: boxes that are not ``(N, 7)``, scores of another length, a bad id.
    """
    own, fused = _boxes(own_boxes, "own_boxes"), _boxes(fused_boxes, "fused_boxes")
    own_s = np.asarray(own_scores, dtype=np.float64).reshape(-1)
    fused_s = np.asarray(fused_scores, dtype=np.float64).reshape(-1)
    if len(own_s) != len(own) or len(fused_s) != len(fused):
        raise ValueError(f"scores: {len(own_s)} / {len(fused_s)} for {len(own)} / "
                         f"{len(fused)} boxes (own / fused)")
    return {"version": PAYLOAD_VERSION, "agent": check_agent_id(agent), "seq": int(seq),
            "capture_time_s": float(capture_time_s),
            "own": {"boxes": own, "scores": own_s},
            "fused": {"boxes": fused, "scores": fused_s},
            "collaborators": {check_agent_id(k): _boxes(v, f"collaborators[{k!r}]")
                              for k, v in collaborators.items()}}
