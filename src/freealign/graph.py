"""Salient-object graph: one agent's detections as a complete graph with SE(2)-invariant edges.

Every attribute is invariant to a rigid motion of the agent's frame, and every heading-based one
is also invariant to flipping a box's yaw by pi (detectors cannot always tell front from back):

* ``distance[i, u]``: centre distance (m);
* ``direction[i, u]``: direction of the edge i -> u measured in box i's heading frame, modulo pi,
  in ``[-pi/2, pi/2)`` (rad). A mirror image changes its sign, so it tells a layout from its
  reflection; it is only meaningful where ``heading_reliable[i]`` (elongated boxes);
* ``relative_yaw[i, u]``: heading of u minus heading of i, modulo pi, in ``[-pi/2, pi/2)`` (rad).

One object is one node: boxes of one class whose footprints overlap so much that they cannot
be two objects (centres closer than a fraction of the narrower box's width) are one object
detected twice (:meth:`SalientGraph.distinct`). A search over both would weigh the second copy
as a box the other agent should have seen and did not, against the right alignment, and would
let the copies pair up with a coincidence.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
from numpy.typing import ArrayLike, NDArray

from freealign._validation import as_boxes, as_per_box
from freealign.geometry import lengthwise, mirror_boxes
from freealign.kernel import active as active_kernel
from freealign.kernel import compiled as compiled_kernels

__all__ = ["SalientGraph", "build_graph", "graph_of_checked", "half_turn_distance",
           "matched_rows", "wrap_half_turn"]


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
        boxes: ``(N, 7)`` boxes in the agent's frame, each with ``l >= w``
            (:func:`freealign.geometry.lengthwise`).
        centres: ``(N, 2)`` BEV centres (m).
        labels: ``(N,)`` class ids, or None.
        scores: ``(N,)`` confidences, or None.
        heading_reliable: ``(N,)`` True where the box is elongated enough (length / width at least
            ``min_aspect_ratio``) for its yaw, modulo pi, to be trusted.
        distance: ``(N, N)`` centre distances (m), float32.
        direction: ``(N, N)`` edge direction in the source box's heading frame, modulo pi (rad),
            float32.
        relative_yaw: ``(N, N)`` yaw difference modulo pi (rad), float32.
        index: ``(N,)`` the row of the boxes given that each node is, when the graph keeps a
            subset of them (:meth:`distinct`); None when node i is row i.
    """

    boxes: NDArray[np.float64]
    centres: NDArray[np.float64]
    labels: NDArray[np.int64] | None
    scores: NDArray[np.float64] | None
    heading_reliable: NDArray[np.bool_]
    distance: NDArray[np.float32]
    direction: NDArray[np.float32]
    relative_yaw: NDArray[np.float32]
    index: NDArray[np.int64] | None = None

    @property
    def n_nodes(self) -> int:
        return int(self.boxes.shape[0])

    def rows(self, nodes: NDArray[np.int64]) -> NDArray[np.int64]:
        """The rows of the boxes given (to :func:`build_graph`) that ``nodes`` are."""
        nodes = np.asarray(nodes, dtype=np.int64)
        return nodes.copy() if self.index is None else self.index[nodes]

    def distinct(self, fraction: float | None) -> SalientGraph:
        """This graph with each object once: of boxes of one class (any, without labels)
        whose BEV centres lie closer than ``fraction`` times the narrower one's width (m / m;
        the width is the shorter side, :func:`freealign.geometry.lengthwise`), the most
        confident is kept (the first without scores), greedily as non-maximum suppression
        does; the others are dropped. Two real objects cannot stand that close (cars side by
        side are a width apart). Returns this graph when no boxes are that close or
        ``fraction`` is None; the kept graph's :attr:`index` names the rows kept."""
        if fraction is None or self.n_nodes < 2:
            return self
        width = self.boxes[:, 4]
        # one comparison with the widest box's bound rules most graphs out (the diagonal's
        # zero distances are the n hits it always has)
        if np.count_nonzero(self.distance < fraction * float(width.max())) == self.n_nodes:
            return self
        bound = fraction * np.minimum(width[:, None], width[None, :])
        close = self.distance < bound
        if self.labels is not None:
            # boxes of two classes are both kept: either may be the class the other agent
            # gives the object, and boxes of different classes never match
            close &= self.labels[:, None] == self.labels[None, :]
        np.fill_diagonal(close, False)
        if not close.any():
            return self
        order = (np.arange(self.n_nodes) if self.scores is None
                 else np.argsort(-self.scores, kind="stable"))
        dropped = np.zeros(self.n_nodes, dtype=bool)
        for i in order[close.any(axis=1)[order]]:
            if not dropped[i]:
                dropped |= close[i]
        return self.subset(np.flatnonzero(~dropped))

    def subset(self, nodes: NDArray[np.int64]) -> SalientGraph:
        """The graph of the boxes ``nodes`` (``(K,)`` ascending node indices): its tables are
        this graph's rows and columns, its :attr:`index` the rows given that they are."""
        pick = np.ix_(nodes, nodes)
        return SalientGraph(
            boxes=self.boxes[nodes], centres=self.centres[nodes],
            labels=None if self.labels is None else self.labels[nodes],
            scores=None if self.scores is None else self.scores[nodes],
            heading_reliable=self.heading_reliable[nodes], distance=self.distance[pick],
            direction=self.direction[pick], relative_yaw=self.relative_yaw[pick],
            index=self.rows(nodes))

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
                            relative_yaw=_negated(self.relative_yaw), index=self.index)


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
    ``(N,)`` float64 / int64 or None): for graphs derived from a graph, as the decoy's. The
    graph's boxes have ``l >= w`` (:func:`freealign.geometry.lengthwise`): a detector whose
    width is the longer side of some boxes describes the same footprints."""
    B = lengthwise(B)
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


def matched_rows(matches: NDArray[np.int64], ga: SalientGraph, gb: SalientGraph
                 ) -> NDArray[np.int64]:
    """``(K, 2)`` ``matches`` of ``ga``'s and ``gb``'s nodes as rows of the boxes given (they
    differ where a graph left a box seen twice out, :meth:`SalientGraph.distinct`);
    ``matches`` itself when neither graph did."""
    if ga.index is None and gb.index is None:
        return matches
    return np.column_stack([ga.rows(matches[:, 0]), gb.rows(matches[:, 1])]).reshape(-1, 2)
