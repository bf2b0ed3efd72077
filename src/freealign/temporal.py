"""Clock offset from the ego's frame buffer (FreeAlign, DESIGN.md section 1 step 5).

The ego keeps its last frames ``t, t - tau, ..., t - l tau`` with odometry. A collaborator's
message was sensed at an unknown time. MASS runs between the message and the newest buffered
frame that aligns (the others are searched in turn only while none does); the pose found is
moved into every buffered frame with the odometry and refined there, and the frame where it
has the most evidence gives the lag (that frame is then aligned in full and must pass the
acceptance test itself). If no buffered frame yields an accepted alignment, the message is
discarded, for safety.

Each buffered frame is aligned in its own frame (the salient-object graph is SE(2)-invariant, so
it is built once per frame) and the result is moved into the current ego frame with the
odometry: ``T_egoNow_from_collab = T_egoNow_from_egoK @ T_egoK_from_collab``.

A scene whose common objects all stand still carries no timing information: every buffered
frame then aligns about equally well, and the result says the lag is not observable
(``lag_observable=False``) instead of guessing; the pose is still usable.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from freealign._validation import as_finite_array
from freealign.acceptance import Evidence
from freealign.align import AlignConfig, AlignResult, align_graphs, check_config, evidence_under
from freealign.geometry import SE2
from freealign.graph import SalientGraph, build_graph

__all__ = ["TemporalAligner", "TemporalResult", "align_temporal"]

LAG_MARGIN_NATS = 3.0
"""The best frame must lead every other buffered frame by this much evidence (nats) for the
lag to count as observable."""


@dataclass(frozen=True)
class TemporalResult:
    """The outcome of :func:`align_temporal`.

    Attributes:
        success: True when some buffered frame gave an alignment that passed every test.
        transform: ``(3, 3)`` ``T_egoNow_from_collab``; the identity when ``success`` is False.
        lag: buffer index of the matched ego frame (0 = now); -1 when rejected.
        clock_offset_s: time of the collaborator's message relative to now (s, ``-lag *
            period_s``, so <= 0); NaN when rejected.
        lag_observable: False when another buffered frame aligns almost as well (static
            common objects): the lag is then a guess, the pose is not.
        matches: ``(K, 2)`` (index into the matched ego frame's boxes, collaborator index).
        score: MASS discrepancy of the chosen subgraph (lower is better).
        reason: ``"ok"``, or why the message was discarded (each frame's reason).
        evidence: the acceptance evidence of the chosen frame.
        lag_evidence: ``(L,)`` evidence (nats) of the alignment moved into each buffered
            frame and refined there (NaN when nothing aligned).
    """

    success: bool
    transform: NDArray[np.float64]
    lag: int
    clock_offset_s: float
    lag_observable: bool
    matches: NDArray[np.int64]
    score: float
    reason: str
    evidence: Evidence | None = None
    lag_evidence: NDArray[np.float64] = field(default_factory=lambda: np.zeros(0))


def _check_odometry(ego_odometry: Sequence[ArrayLike], n: int) -> list[NDArray[np.float64]]:
    if len(ego_odometry) != n:
        raise ValueError(f"ego_odometry: expected {n} transforms (one per buffered frame), "
                         f"got {len(ego_odometry)}")
    out = []
    for k, T in enumerate(ego_odometry):
        M = as_finite_array(T, f"ego_odometry[{k}]")
        M = SE2.from_matrix(M).as_matrix()
        out.append(M)
    if n and not np.allclose(out[0], np.eye(3), atol=1e-6):
        raise ValueError(f"ego_odometry[0]: expected the identity (the current frame), got "
                         f"{out[0].tolist()}")
    return out


def _per_box(values: Sequence[ArrayLike | None] | None, n: int, name: str) -> list:
    if values is None:
        return [None] * n
    if len(values) != n:
        raise ValueError(f"{name}: expected {n} entries (one per buffered frame), got "
                         f"{len(values)}")
    return list(values)


def _search(ego_graphs: list[SalientGraph], gb: SalientGraph, odometry: list[NDArray],
            period_s: float, cfg: AlignConfig) -> TemporalResult:
    """Full alignment on the newest frame that accepts; every other frame is scored by
    re-association from that pose moved into it with the odometry (no search), and the frame
    with the most evidence is aligned in full for its own acceptance."""
    n = len(ego_graphs)
    results: dict[int, AlignResult] = {}
    first = -1
    for k in range(n):
        results[k] = align_graphs(ego_graphs[k], gb, cfg)
        if results[k].success:
            first = k
            break
    if first < 0:
        reasons = "; ".join(f"lag {k}: {r.reason}" for k, r in results.items())
        return TemporalResult(success=False, transform=np.eye(3), lag=-1,
                              clock_offset_s=float("nan"), lag_observable=False,
                              matches=np.zeros((0, 2), dtype=np.int64), score=float("inf"),
                              reason=f"no_frame_aligns: {reasons}",
                              lag_evidence=np.full(n, np.nan))
    T_now = odometry[first] @ results[first].transform
    evidence = np.full(n, -np.inf)
    for k in range(n):
        T_k = np.linalg.inv(odometry[k]) @ T_now
        evidence[k] = evidence_under(ego_graphs[k], gb, T_k, cfg)[2]
    best = int(np.argmax(evidence))
    if best not in results:
        results[best] = align_graphs(ego_graphs[best], gb, cfg)
    if not results[best].success:
        best = first
    others = np.delete(evidence, best)
    observable = bool(len(others) == 0 or evidence[best] - others.max() >= LAG_MARGIN_NATS)
    r = results[best]
    return TemporalResult(success=True, transform=odometry[best] @ r.transform, lag=best,
                          clock_offset_s=-best * period_s, lag_observable=observable,
                          matches=r.matches, score=r.score, reason="ok", evidence=r.evidence,
                          lag_evidence=evidence)


def align_temporal(
    ego_history: Sequence[ArrayLike],
    collab_boxes: ArrayLike,
    ego_odometry: Sequence[ArrayLike],
    *,
    period_s: float = 0.1,
    ego_labels_history: Sequence[ArrayLike | None] | None = None,
    ego_scores_history: Sequence[ArrayLike | None] | None = None,
    collab_labels: ArrayLike | None = None,
    collab_scores: ArrayLike | None = None,
    config: AlignConfig | None = None,
) -> TemporalResult:
    """Align a collaborator's message against the ego's buffered frames; estimate the lag.

    Args:
        ego_history: ``L`` arrays ``(N_k, 7)``, newest first (index 0 = the current frame),
            each in the ego's frame at its own time.
        collab_boxes: ``(M, 7)`` in the collaborator's frame.
        ego_odometry: ``L`` transforms ``T_egoNow_from_egoK`` (``(3, 3)`` or ``(4, 4)``),
            index 0 the identity.
        period_s: time between buffered frames (s).
        ego_labels_history, ego_scores_history: optional per-frame labels / scores.
        collab_labels, collab_scores: optional ``(M,)`` labels / scores.
        config: :class:`~freealign.align.AlignConfig` used for every frame.

    Returns:
        :class:`TemporalResult`.

    Raises:
        ValueError: empty history, odometry of the wrong length or not rigid, index 0 not the
            identity, non-positive period, or any bad box array (as :func:`freealign.align`).
    """
    if not len(ego_history):
        raise ValueError("ego_history: expected at least the current frame, got none")
    if not (np.isfinite(period_s) and period_s > 0):
        raise ValueError(f"period_s: expected a finite number > 0, got {period_s!r}")
    cfg = check_config(config)
    n = len(ego_history)
    odometry = _check_odometry(ego_odometry, n)
    labels = _per_box(ego_labels_history, n, "ego_labels_history")
    scores = _per_box(ego_scores_history, n, "ego_scores_history")
    ego_graphs = [build_graph(b, labels=lab, scores=sc, max_boxes=cfg.max_boxes,
                              name=f"ego_history[{k}]")
                  for k, (b, lab, sc) in enumerate(zip(ego_history, labels, scores))]
    gb = build_graph(collab_boxes, labels=collab_labels, scores=collab_scores,
                     max_boxes=cfg.max_boxes, name="collab_boxes")
    return _search(ego_graphs, gb, odometry, period_s, cfg)


class TemporalAligner:
    """Streaming form of :func:`align_temporal` for use at sensor rate.

    The ego pushes each new frame with its odometry; each frame's graph is built once, when it
    is pushed, and reused for every collaborator message while it stays in the buffer.

    Args:
        buffer_size: frames kept (the current one included), ``l + 1``.
        period_s: time between frames (s).
        config: alignment configuration.
    """

    def __init__(self, *, buffer_size: int = 5, period_s: float = 0.1,
                 config: AlignConfig | None = None):
        if buffer_size < 1:
            raise ValueError(f"buffer_size: expected >= 1, got {buffer_size}")
        if not (np.isfinite(period_s) and period_s > 0):
            raise ValueError(f"period_s: expected a finite number > 0, got {period_s!r}")
        self.config = check_config(config)
        self.period_s = float(period_s)
        self._graphs: deque[SalientGraph] = deque(maxlen=buffer_size)
        self._poses: deque[NDArray[np.float64]] = deque(maxlen=buffer_size)

    def __len__(self) -> int:
        return len(self._graphs)

    def push_ego(self, boxes: ArrayLike, T_prev_from_now: ArrayLike | None = None, *,
                 labels: ArrayLike | None = None, scores: ArrayLike | None = None) -> None:
        """Add the ego's newest frame.

        Args:
            boxes: ``(N, 7)`` in the ego's current frame.
            T_prev_from_now: odometry ``T_egoPrev_from_egoNow`` (``(3, 3)`` or ``(4, 4)``):
                the new frame's pose in the previous frame; ignored (and may be None) for the
                first frame.
            labels, scores: optional ``(N,)``.
        """
        graph = build_graph(boxes, labels=labels, scores=scores,
                            max_boxes=self.config.max_boxes, name="boxes")
        if self._graphs:
            if T_prev_from_now is None:
                raise ValueError("T_prev_from_now: expected the odometry since the previous "
                                 "frame, got None")
            step = SE2.from_matrix(as_finite_array(T_prev_from_now, "T_prev_from_now"))
            # poses are kept as T_first_from_k in the frame of the oldest retained origin
            pose = self._poses[-1] @ step.as_matrix()
        else:
            pose = np.eye(3)
        self._graphs.append(graph)
        self._poses.append(pose)

    def align(self, collab_boxes: ArrayLike, *, labels: ArrayLike | None = None,
              scores: ArrayLike | None = None) -> TemporalResult:
        """Align one collaborator message against the buffer (newest frame = lag 0)."""
        if not self._graphs:
            raise ValueError("no ego frame pushed yet: call push_ego first")
        gb = build_graph(collab_boxes, labels=labels, scores=scores,
                         max_boxes=self.config.max_boxes, name="collab_boxes")
        now_inv = np.linalg.inv(self._poses[-1])
        graphs = list(self._graphs)[::-1]
        odometry = [now_inv @ pose for pose in list(self._poses)[::-1]]
        odometry[0] = np.eye(3)
        return _search(graphs, gb, odometry, self.period_s, self.config)
