"""Short tracks over an agent's own recent frames: which box is which over time, and velocities.

An agent's buffered frames (newest first, ``period_s`` apart or at given times) are brought into one frame with
its odometry (``T_now_from_k``), so that a static object stays put and a moving one moves with
its ground velocity. Boxes of consecutive frames are associated one to one (Hungarian
assignment on centre distance, gated, labels respected when given), each track predicted with
its velocity so far; the velocity of a box is the least-squares slope of its track's centres
over time.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from freealign._validation import (
    as_boxes,
    as_finite_array,
    as_per_box,
    check_positive,
    check_sequence,
)
from freealign.geometry import SE2
from freealign.kernel import active as active_kernel
from freealign.kernel import compiled as compiled_kernels
from freealign.kernel import compiled_labels

__all__ = ["Motion", "associate_frames", "estimate_motion", "estimate_velocities", "frame_times"]


def associate_frames(
    centres_a: ArrayLike, centres_b: ArrayLike, *, gate_m: float,
    labels_a: ArrayLike | None = None, labels_b: ArrayLike | None = None,
) -> NDArray[np.int64]:
    """One-to-one association of two sets of BEV centres in the same frame.

    Args:
        centres_a: ``(N, 2)`` centres (m).
        centres_b: ``(M, 2)`` centres (m).
        gate_m: pairs farther apart than this never associate (m).
        labels_a, labels_b: optional ``(N,)`` / ``(M,)`` classes; different classes never
            associate (used only when both are given).

    Returns:
        ``(K, 2)`` int (index into a, index into b), the assignment minimising the total
        distance among gated pairs, sorted by the index into a.
    """
    check_positive("gate_m", gate_m)
    a = as_finite_array(centres_a, "centres_a").reshape(-1, 2)
    b = as_finite_array(centres_b, "centres_b").reshape(-1, 2)
    both = labels_a is not None and labels_b is not None
    la = as_per_box(labels_a, len(a), "labels_a", int) if both else None
    lb = as_per_box(labels_b, len(b), "labels_b", int) if both else None
    return associate_checked(a, b, gate_m, la, lb)


def associate_checked(a: NDArray[np.float64], b: NDArray[np.float64], gate_m: float,
                      labels_a: NDArray[np.int64] | None, labels_b: NDArray[np.int64] | None
                      ) -> NDArray[np.int64]:
    """:func:`associate_frames` on inputs already checked (``(N, 2)`` / ``(M, 2)`` float
    centres, ``gate_m > 0``, labels ``(N,)`` / ``(M,)`` int or None): the hot loops of the
    temporal search call it on their own arrays."""
    if len(a) == 0 or len(b) == 0:
        return np.zeros((0, 2), dtype=np.int64)
    if active_kernel() == "numba":
        return compiled_kernels().associate_centres(
            np.ascontiguousarray(a, dtype=np.float64), np.ascontiguousarray(b, dtype=np.float64),
            float(gate_m), *compiled_labels(labels_a, labels_b))
    cost = np.linalg.norm(a[:, None, :] - b[None, :, :], axis=-1)
    allowed = cost <= gate_m
    if labels_a is not None and labels_b is not None:
        allowed &= labels_a[:, None] == labels_b[None, :]
    if not allowed.any():
        return np.zeros((0, 2), dtype=np.int64)
    # imported here: scipy.optimize alone took 0.34 s of `import freealign`
    from scipy.optimize import linear_sum_assignment

    big = gate_m * (len(a) + len(b) + 1) + 1.0
    rows, cols = linear_sum_assignment(np.where(allowed, cost, big))
    keep = allowed[rows, cols]
    return np.stack([rows[keep], cols[keep]], axis=1).astype(np.int64)


def frame_times(n_frames: int, period_s: float | None, times_s: ArrayLike | None
                ) -> NDArray[np.float64]:
    """``(L,)`` times (s) of ``L`` buffered frames, newest first: ``times_s`` when given (each
    frame's own timestamp, strictly decreasing), else ``-k * period_s``."""
    if (period_s is None) == (times_s is None):
        raise ValueError("give exactly one of period_s (evenly spaced frames) and times_s "
                         "(each frame's timestamp)")
    if times_s is None:
        check_positive("period_s", period_s)
        return -np.arange(n_frames) * float(period_s)
    t = as_finite_array(times_s, "times_s").reshape(-1)
    if len(t) != n_frames:
        raise ValueError(f"times_s: expected {n_frames} timestamps (one per frame), got "
                         f"{len(t)}")
    if (np.diff(t) >= 0).any():
        raise ValueError(f"times_s: expected strictly decreasing timestamps (newest first), "
                         f"got {t.tolist()}")
    return t


def _check_history(history: Sequence[ArrayLike], odometry: Sequence[ArrayLike],
                   labels_history: Sequence[ArrayLike | None] | None
                   ) -> tuple[list[NDArray], list[NDArray], list]:
    check_sequence(history, "history")
    check_sequence(odometry, "odometry")
    if not len(history):
        raise ValueError("history: expected at least the current frame, got none")
    if len(odometry) != len(history):
        raise ValueError(f"odometry: expected {len(history)} transforms (one per frame), got "
                         f"{len(odometry)}")
    boxes = [as_boxes(b, f"history[{k}]") for k, b in enumerate(history)]
    poses = [SE2.from_matrix(as_finite_array(T, f"odometry[{k}]")).as_matrix()
             for k, T in enumerate(odometry)]
    if labels_history is None:
        labels = [None] * len(boxes)
    else:
        if len(labels_history) != len(boxes):
            raise ValueError(f"labels_history: expected {len(boxes)} entries, got "
                             f"{len(labels_history)}")
        labels = [None if lab is None else as_per_box(lab, len(b), f"labels_history[{k}]", int)
                  for k, (b, lab) in enumerate(zip(boxes, labels_history))]
    return boxes, poses, labels


def _check_frame(frame: int, n_frames: int) -> int:
    if isinstance(frame, bool) or not isinstance(frame, (int, np.integer)) or not (
            0 <= frame < n_frames):
        raise ValueError(f"frame: expected an integer in [0, {n_frames}), got {frame!r}")
    return int(frame)


@dataclass(frozen=True)
class TrackFrames:
    """An agent's buffered frames as the tracks read them, derived once however many frames'
    tracks are asked for (:func:`track_frames_checked`).

    Attributes:
        centres: ``L`` arrays ``(N_k, 2)``: each frame's BEV centres in the common frame (m).
        labels: ``L`` int arrays ``(N_k,)`` or None.
        inverses: ``(L, 3, 3)`` each frame's ``T_k_from_common`` (the odometry inverted).
        stacked: ``(sum N_k, 2)`` the centres of all frames, frame after frame.
        offsets, counts: ``(L,)`` int: frame k's rows of ``stacked`` start at ``offsets[k]``.
        stacked_labels: ``(sum N_k,)`` int, zero for a frame without labels.
        labelled: ``(L,)`` bool: the frames with labels.
    """

    centres: list[NDArray[np.float64]]
    labels: list[NDArray[np.int64] | None]
    inverses: NDArray[np.float64]
    stacked: NDArray[np.float64]
    offsets: NDArray[np.int64]
    counts: NDArray[np.int64]
    stacked_labels: NDArray[np.int64]
    labelled: NDArray[np.bool_]


def track_frames_checked(boxes: list[NDArray[np.float64]], poses: list[NDArray[np.float64]],
                         labels: list[NDArray[np.int64] | None]) -> TrackFrames:
    """The :class:`TrackFrames` of checked inputs: ``L`` box arrays ``(N_k, 7)``, their
    ``(3, 3)`` SE(2) odometry ``T_common_from_k`` and ``(N_k,)`` int labels or None."""
    centres = [b[:, :2] @ T[:2, :2].T + T[:2, 2] for b, T in zip(boxes, poses)]
    counts = np.array([len(c) for c in centres], dtype=np.int64)
    return TrackFrames(
        centres=centres, labels=labels,
        # one batched inversion (each matrix inverted as alone)
        inverses=np.linalg.inv(np.stack(poses)),
        stacked=np.concatenate(centres).reshape(-1, 2),
        offsets=np.concatenate([[0], np.cumsum(counts[:-1])]).astype(np.int64), counts=counts,
        stacked_labels=np.concatenate(
            [np.zeros(n, dtype=np.int64) if lab is None else np.asarray(lab, dtype=np.int64)
             for n, lab in zip(counts, labels)]),
        labelled=np.array([lab is not None for lab in labels]))


def _tracks(centres: list[NDArray], labels: list, times: NDArray, gate_m: float, ref: int
            ) -> NDArray[np.int64]:
    """Each box of frame ``ref``'s track ``(N, L)`` (index into each frame, -1 where none),
    from the frames' centres in the common frame (the reference, which
    :func:`freealign._numba.frame_tracks` repeats)."""
    n_ref, n_frames = len(centres[ref]), len(centres)
    index = np.full((n_ref, n_frames), -1, dtype=np.int64)
    index[:, ref] = np.arange(n_ref)
    velocity = np.zeros((n_ref, 2))
    for direction in (range(ref + 1, n_frames), range(ref - 1, -1, -1)):
        alive = np.arange(n_ref)
        previous = ref
        for k in direction:
            alive = alive[index[alive, previous] >= 0]
            if len(alive) == 0 or len(centres[k]) == 0:
                break
            last = centres[previous][index[alive, previous]]
            predicted = last + np.nan_to_num(velocity[alive]) * (times[k] - times[previous])
            lab_a = None if labels[ref] is None else labels[ref][alive]
            pairs = associate_checked(predicted, centres[k], gate_m, lab_a, labels[k])
            index[alive[pairs[:, 0]], k] = pairs[:, 1]
            linked = alive[pairs[:, 0]]
            velocity[linked] = _slopes(index[linked], centres, times)
            previous = k
    return index


def _line(track: NDArray[np.int64], centres: list[NDArray], times: NDArray
          ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]] | None:
    """Least-squares line through one track's centres: its times ``(K,)``, centres ``(K, 2)``
    and velocity ``(2,)`` (m/s, forward in time); None for a track of one box."""
    ks = np.flatnonzero(track >= 0)
    if len(ks) < 2:
        return None
    t = times[ks]
    p = np.stack([centres[k][track[k]] for k in ks])
    tc = t - t.mean()
    return t, p, (tc[:, None] * (p - p.mean(axis=0))).sum(axis=0) / (tc**2).sum()


def _slopes(index: NDArray[np.int64], centres: list[NDArray], times: NDArray
            ) -> NDArray[np.float64]:
    """Least-squares velocities ``(T, 2)`` (m/s) of tracks ``(T, L)``, NaN for one box (the
    reference's; :func:`freealign._numba.frame_tracks` computes them with its tracks)."""
    out = np.full((len(index), 2), np.nan)
    for row, track in enumerate(index):
        line = _line(track, centres, times)
        if line is not None:
            out[row] = line[2]
    return out


@dataclass(frozen=True)
class Motion:
    """Each box's short-track estimate, in the axes and at the time of its own frame.

    Attributes:
        positions: ``(N, 2)`` centres (m) on the track's least-squares line at the frame's
            time (the detections smoothed over the track; the detection itself without one).
        velocities: ``(N, 2)`` ground velocities (m/s); NaN where the box has no track.
        track_index: ``(N, L)`` int: column k holds the index into ``history[k]`` of each
            box's track, -1 where the track has no box in frame k. Tracks start at the box's
            frame and extend one frame at a time into the past, then into the future, each
            step associating within the gate of the position predicted with the velocity so
            far; a track ends, in each direction, at its first missed frame.
        track_rmse_m: ``(N,)`` RMS distance (m) of the track's centres from its line: large
            for a track that jumped between objects; NaN for tracks of fewer than 3 boxes.
    """

    positions: NDArray[np.float64]
    velocities: NDArray[np.float64]
    track_index: NDArray[np.int64]
    track_rmse_m: NDArray[np.float64]

    @property
    def track_length(self) -> NDArray[np.int64]:
        """``(N,)`` how many buffered frames each track spans (1 = no track)."""
        return (self.track_index >= 0).sum(axis=1)


def estimate_motion(
    history: Sequence[ArrayLike],
    odometry: Sequence[ArrayLike],
    *,
    period_s: float | None = None,
    times_s: ArrayLike | None = None,
    gate_m: float = 2.0,
    labels_history: Sequence[ArrayLike | None] | None = None,
    frame: int = 0,
) -> Motion:
    """Smoothed position and ground velocity of each box of one buffered frame from its short
    track (arguments as :func:`estimate_velocities`)."""
    check_positive("gate_m", gate_m)
    boxes, poses, labels = _check_history(history, odometry, labels_history)
    times = frame_times(len(boxes), period_s, times_s)
    return motion_checked(track_frames_checked(boxes, poses, labels), times, gate_m,
                          _check_frame(frame, len(boxes)))


def motion_checked(frames: TrackFrames, times: NDArray[np.float64], gate_m: float, ref: int
                   ) -> Motion:
    """:func:`estimate_motion` on inputs already checked (:func:`track_frames_checked`, ``(L,)``
    strictly decreasing times in s, ``gate_m > 0``, ``ref`` a frame index): for the temporal
    search, whose buffer was checked when it was built, and which asks for the tracks of
    several of its frames."""
    if active_kernel() == "numba":
        # the tracks and their lines in one call, on numpy's centres in the common frame (a
        # box exactly at the gate links alike on both paths)
        velocity, position, rmse, index = compiled_kernels().frame_motion(
            frames.stacked, frames.offsets, frames.counts, frames.stacked_labels,
            frames.labelled, np.asarray(times, dtype=np.float64), float(gate_m), int(ref))
    else:
        index = _tracks(frames.centres, frames.labels, times, gate_m, ref)
        velocity, position, rmse = _lines(index, frames.centres, times, times[ref])
    T_frame_from_common = frames.inverses[ref]
    R = T_frame_from_common[:2, :2]
    return Motion(positions=position @ R.T + T_frame_from_common[:2, 2],
                  velocities=velocity @ R.T, track_index=index, track_rmse_m=rmse)


def _lines(index: NDArray[np.int64], centres: list[NDArray], times: NDArray, at: float
           ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Least-squares lines of tracks ``(T, L)``: velocities ``(T, 2)`` (m/s, NaN for a track of
    one box), positions ``(T, 2)`` at time ``at`` (the box itself for a track of one) and the
    RMS distance of the track's centres from the line ``(T,)`` (NaN below 3 boxes); the
    reference of :func:`freealign._numba.track_lines`."""
    velocity = np.full((len(index), 2), np.nan)
    position = np.zeros((len(index), 2))
    rmse = np.full(len(index), np.nan)
    for row, track in enumerate(index):
        line = _line(track, centres, times)
        if line is None:
            k = int(np.flatnonzero(track >= 0)[0])
            position[row] = centres[k][track[k]]
            continue
        t, p, v = line
        on_line = p.mean(axis=0) + (t - t.mean())[:, None] * v
        velocity[row] = v
        position[row] = p.mean(axis=0) + v * (at - t.mean())
        if len(t) >= 3:
            rmse[row] = float(np.sqrt(((p - on_line) ** 2).sum(axis=1).mean()))
    return velocity, position, rmse


def estimate_velocities(
    history: Sequence[ArrayLike],
    odometry: Sequence[ArrayLike],
    *,
    period_s: float | None = None,
    times_s: ArrayLike | None = None,
    gate_m: float = 2.0,
    labels_history: Sequence[ArrayLike | None] | None = None,
    frame: int = 0,
) -> NDArray[np.float64]:
    """Ground velocity of each box of one buffered frame (the current one by default) from its
    short track.

    Args:
        history: ``L`` box arrays ``(N_k, 7)``, newest first (index 0 = the current frame),
            each in the agent's frame at its own time.
        odometry: ``L`` transforms ``T_now_from_k`` (``(3, 3)`` or ``(4, 4)``), index 0 the
            identity.
        period_s: time between frames (s), for evenly spaced frames.
        times_s: instead of ``period_s``, each frame's time (s, newest first).
        gate_m: association gate around each track's predicted position (m); a vehicle at
            ``v`` m/s moves ``v * period_s`` m per frame, so the first step needs
            ``gate_m >= v_max * period_s``.
        labels_history: optional per-frame ``(N_k,)`` classes.
        frame: whose boxes: index into ``history``.

    Returns:
        ``(N_frame, 2)`` velocities (m/s) in the axes of ``history[frame]``, relative to the
        ground (the agent's own motion removed); NaN where the box has no track in any other
        frame.

    Raises:
        ValueError: empty history, odometry of the wrong length, bad boxes or labels.
    """
    return estimate_motion(history, odometry, period_s=period_s, times_s=times_s,
                           gate_m=gate_m, labels_history=labels_history,
                           frame=frame).velocities
