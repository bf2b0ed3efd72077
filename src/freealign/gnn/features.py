"""Frame-invariant inputs of the edge-feature network (numpy only, no torch).

Every input is invariant to a rigid motion of the agent's frame and to flipping a box's yaw by
pi; nothing depends on absolute positions or headings (docs/design.md section 2).

Node inputs ``(N, NODE_DIM)`` (:func:`node_inputs`): ``log(l, w, h / CAR_SIZE_M)``, the detection
score (0.5 when unknown), whether the heading is reliable, and a one-hot class over
:data:`N_CLASSES` (labels 1 car, 2 other, 3 pedestrian, 4 cyclist; anything else, or no label,
counts as "other").

Edge inputs ``(N, N, EDGE_DIM)`` (:func:`edge_inputs`) for edge i -> u: the distance over
``DISTANCE_SCALE_M``, a Gaussian expansion of the distance (centres :data:`RBF_CENTRES_M`,
width :data:`RBF_WIDTH_M`), ``sin / cos`` of twice the edge direction in i's and in u's heading
frame and of twice the relative yaw (doubling makes them continuous modulo pi), each zeroed
where the heading it needs is unreliable, and the reliability flags of both ends.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from freealign.graph import SalientGraph

__all__ = [
    "CAR_SIZE_M",
    "DISTANCE_SCALE_M",
    "EDGE_DIM",
    "NODE_DIM",
    "N_CLASSES",
    "RBF_CENTRES_M",
    "RBF_WIDTH_M",
    "edge_inputs",
    "feature_record",
    "node_inputs",
]

CAR_SIZE_M = np.array([4.5, 1.9, 1.6])
"""Reference box size (l, w, h) of the size inputs (m)."""
N_CLASSES = 4
"""Classes of the one-hot label input (labels 1..4; others count as 2, "other")."""
DISTANCE_SCALE_M = 50.0
"""The raw distance input is divided by this (m)."""
RBF_CENTRES_M = np.arange(0.0, 100.0, 10.0)
"""Centres (m) of the Gaussian distance expansion (10 of them, 10 m apart)."""
RBF_WIDTH_M = 6.0
"""Standard deviation (m) of each Gaussian of the distance expansion."""
NODE_DIM = 3 + 1 + 1 + N_CLASSES
"""Node input width."""
EDGE_DIM = 1 + len(RBF_CENTRES_M) + 6 + 2
"""Edge input width."""


def feature_record() -> dict:
    """The input constants, stored with trained weights so a mismatch is caught on loading."""
    return {"car_size_m": CAR_SIZE_M.tolist(), "n_classes": N_CLASSES,
            "distance_scale_m": DISTANCE_SCALE_M, "rbf_centres_m": RBF_CENTRES_M.tolist(),
            "rbf_width_m": RBF_WIDTH_M, "node_dim": NODE_DIM, "edge_dim": EDGE_DIM}


def node_inputs(graph: SalientGraph) -> NDArray[np.float32]:
    """``(N, NODE_DIM)`` node inputs of ``graph`` (see the module docstring)."""
    n = graph.n_nodes
    out = np.zeros((n, NODE_DIM), dtype=np.float32)
    out[:, :3] = np.log(graph.boxes[:, 3:6] / CAR_SIZE_M)
    out[:, 3] = 0.5 if graph.scores is None else np.clip(graph.scores, 0.0, 1.0)
    out[:, 4] = graph.heading_reliable
    labels = np.full(n, 2) if graph.labels is None else graph.labels
    labels = np.where((labels >= 1) & (labels <= N_CLASSES), labels, 2)
    out[np.arange(n), 5 + labels - 1] = 1.0
    return out


def edge_inputs(graph: SalientGraph) -> NDArray[np.float32]:
    """``(N, N, EDGE_DIM)`` edge inputs of ``graph``; row i, column u is edge i -> u (see the
    module docstring). The diagonal is zero."""
    n = graph.n_nodes
    D = graph.distance
    rel = graph.heading_reliable.astype(np.float32)
    r_src = np.broadcast_to(rel[:, None], (n, n))
    r_dst = np.broadcast_to(rel[None, :], (n, n))
    rbf = np.exp(np.float32(-0.5 / RBF_WIDTH_M**2)
                 * (D[..., None] - RBF_CENTRES_M.astype(np.float32)) ** 2)
    two_dir = 2.0 * graph.direction
    two_back = 2.0 * graph.direction.T
    two_yaw = 2.0 * graph.relative_yaw
    both = r_src * r_dst
    parts = [
        (D / DISTANCE_SCALE_M)[..., None],
        rbf,
        np.stack([np.sin(two_dir) * r_src, np.cos(two_dir) * r_src,
                  np.sin(two_back) * r_dst, np.cos(two_back) * r_dst,
                  np.sin(two_yaw) * both, np.cos(two_yaw) * both], axis=-1),
        np.stack([r_src, r_dst], axis=-1),
    ]
    out = np.concatenate(parts, axis=-1).astype(np.float32)
    out[np.arange(n), np.arange(n)] = 0.0
    return out
