"""Salient-object graph: one agent's detections as a complete graph with SE(2)-invariant edges.

Every attribute is invariant to a rigid motion of the agent's frame, and every heading-based one
is also invariant to flipping a box's yaw by pi (detectors cannot always tell front from back):

* ``distance[i, u]``: centre distance (m);
* ``direction[i, u]``: direction of the edge i -> u measured in box i's heading frame, modulo pi,
  in ``[-pi/2, pi/2)`` (rad). A mirror image changes its sign, so it tells a layout from its
  reflection; it is only meaningful where ``heading_reliable[i]`` (elongated boxes);
* ``relative_yaw[i, u]``: heading of u minus heading of i, modulo pi, in ``[-pi/2, pi/2)`` (rad).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
from numpy.typing import ArrayLike, NDArray

from freealign._validation import as_boxes, as_per_box
from freealign.geometry import mirror_boxes
from freealign.kernel import active as active_kernel
from freealign.kernel import compiled as compiled_kernels

__all__ = ["SalientGraph", "build_graph", "graph_of_checked", "half_turn_distance",
           "wrap_half_turn"]


def wrap_half_turn(angle: NDArray) -> NDArray:
    """Wrap angles (rad) modulo pi into ``[-pi/2, pi/2)``: ``a`` and ``a + pi`` are the same."""
    return (angle + np.pi / 2) % np.pi - np.pi / 2


def half_turn_distance(a: NDArray, b: NDArray) -> NDArray:
    """``|wrap_half_turn(a - b)|`` for angles already in ``[-pi/2, pi/2)``, without a modulo."""
    d = np.abs(a - b)
    return np.minimum(d, np.float32(np.pi) - d)


@dataclass(frozen=True)
class SalientGraph:
    """A complete graph over N detected boxes.

    Attributes:
        boxes: ``(N, 7)`` boxes in the agent's frame.
        centres: ``(N, 2)`` BEV centres (m).
        labels: ``(N,)`` class ids, or None.
        scores: ``(N,)`` confidences, or None.
        heading_reliable: ``(N,)`` True where the box is elongated enough (length / width at least
            ``min_aspect_ratio``) for its yaw, modulo pi, to be trusted.
        distance: ``(N, N)`` centre distances (m), float32.
        direction: ``(N, N)`` edge direction in the source box's heading frame, modulo pi (rad),
            float32.
        relative_yaw: ``(N, N)`` yaw difference modulo pi (rad), float32.
    """

    boxes: NDArray[np.float64]
    centres: NDArray[np.float64]
    labels: NDArray[np.int64] | None
    scores: NDArray[np.float64] | None
    heading_reliable: NDArray[np.bool_]
    distance: NDArray[np.float32]
    direction: NDArray[np.float32]
    relative_yaw: NDArray[np.float32]

    @property
    def n_nodes(self) -> int:
        return int(self.boxes.shape[0])

    @cached_property
    def mirror(self) -> SalientGraph:
        """The graph of these boxes mirrored (``y -> -y``, ``yaw -> -yaw``): the same
        distances, the opposite handedness (the decoy of the acceptance test). Built once per
        graph: every noise level, and every buffered frame a message is searched against,
        uses the same one. Derived from this graph, not rebuilt: the distances and which
        headings are reliable are the same, the angles change sign (wrapped back into
        ``[-pi/2, pi/2)``)."""
        boxes = mirror_boxes(self.boxes)
        return SalientGraph(boxes=boxes, centres=boxes[:, :2].copy(), labels=self.labels,
                            scores=self.scores, heading_reliable=self.heading_reliable,
                            distance=self.distance, direction=_negated(self.direction),
                            relative_yaw=_negated(self.relative_yaw))


_HALF_PI32 = np.float32(np.pi / 2)
_PI32 = np.float32(np.pi)


def _negated(angle: NDArray[np.float32]) -> NDArray[np.float32]:
    """``-angle`` modulo pi, for float32 angles in ``[-pi/2, pi/2]``: back in
    ``[-pi/2, pi/2)``."""
    out = -angle
    out[out >= _HALF_PI32] -= _PI32
    return out


def build_graph(
    boxes: ArrayLike,
    *,
    scores: ArrayLike | None = None,
    labels: ArrayLike | None = None,
    min_aspect_ratio: float = 1.4,
    max_boxes: int | None = None,
    name: str = "boxes",
) -> SalientGraph:
    """Build the salient-object graph of ``(N, 7)`` boxes; O(N^2) time and memory.

    Raises:
        ValueError: bad boxes (shape, NaN/inf, non-positive sizes, more than ``max_boxes``) or
            scores / labels whose length is not N.
    """
    B = as_boxes(boxes, name, max_boxes=max_boxes)
    n = B.shape[0]
    return graph_of_checked(B, scores=as_per_box(scores, n, f"{name} scores", float),
                            labels=as_per_box(labels, n, f"{name} labels", int),
                            min_aspect_ratio=min_aspect_ratio)


def graph_of_checked(B: NDArray[np.float64], *, scores: NDArray[np.float64] | None,
                     labels: NDArray[np.int64] | None, min_aspect_ratio: float = 1.4
                     ) -> SalientGraph:
    """:func:`build_graph` of boxes, scores and labels already validated (float64 ``(N, 7)``,
    ``(N,)`` float64 / int64 or None): for graphs derived from a graph, as the decoy's."""
    centres = B[:, :2].copy()
    delta = centres[None, :, :] - centres[:, None, :]
    # dx^2 + dy^2 spelled out: the same sum as .sum(-1) over the pair, without a reduction
    distance = np.sqrt(delta[..., 0] ** 2 + delta[..., 1] ** 2).astype(np.float32)
    yaw = B[:, 6]
    edge_angle = np.arctan2(delta[..., 1], delta[..., 0])
    if active_kernel() == "numba":
        direction, relative_yaw = compiled_kernels().graph_angles(edge_angle, yaw)
    else:
        direction = wrap_half_turn(edge_angle - yaw[:, None]).astype(np.float32)
        np.fill_diagonal(direction, 0.0)
        relative_yaw = wrap_half_turn(yaw[None, :] - yaw[:, None]).astype(np.float32)
    reliable = B[:, 3] >= min_aspect_ratio * B[:, 4]
    return SalientGraph(
        boxes=B,
        centres=centres,
        labels=labels,
        scores=scores,
        heading_reliable=reliable,
        distance=distance,
        direction=direction,
        relative_yaw=relative_yaw,
    )
