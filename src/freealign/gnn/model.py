"""The edge-feature network: EdgeGAT layers from invariant inputs to the tensor W.

:class:`EdgeFeatureNet` (torch) maps a batch of salient-object graphs (node and edge inputs of
:mod:`freealign.gnn.features`) to edge features ``W`` ``(B, N, N, k)``, symmetric in the two
endpoints (``W[i, u] == W[u, i]``), so MASS can compare edge (i, u) of one agent with edge
(j, v) of the other. :class:`LearnedEdgeFeatures` holds a trained network's weights as numpy
arrays with its calibrated threshold: a :class:`freealign.mass.EdgeFeatureTest` whose
inference is plain numpy (one graph at a time, faster than torch at these sizes and free of
torch once loaded); tests check it equals the torch forward.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from freealign.gnn.features import EDGE_DIM, NODE_DIM, edge_inputs, node_inputs
from freealign.graph import SalientGraph

if TYPE_CHECKING:
    import torch

__all__ = ["GnnArchitecture", "LearnedEdgeFeatures", "batch_inputs"]

LEAKY_SLOPE = 0.01
"""Negative slope of the EdgeGAT edge update."""


@dataclass(frozen=True, kw_only=True)
class GnnArchitecture:
    """Shape of the edge-feature network (stored with the weights).

    Attributes:
        hidden_channels: node and edge width per head inside the network.
        heads: attention heads per EdgeGAT layer.
        num_layers: EdgeGAT layers (>= 2: edge features see their neighbourhood only through
            node features updated by an earlier layer).
        out_channels: k, the width of the output edge features.
    """

    hidden_channels: int = 8
    heads: int = 2
    num_layers: int = 2
    out_channels: int = 16

    def __post_init__(self) -> None:
        for name in ("hidden_channels", "heads", "out_channels"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}: expected >= 1, got {getattr(self, name)}")
        if self.num_layers < 2:
            raise ValueError(f"num_layers: expected >= 2, got {self.num_layers}")

    @property
    def width(self) -> int:
        """Node / edge width between layers (heads * hidden_channels)."""
        return self.heads * self.hidden_channels


def batch_inputs(graphs: list[SalientGraph]) -> tuple[NDArray[np.float32], NDArray[np.float32],
                                                      NDArray[np.bool_]]:
    """Padded inputs of a list of graphs: ``nodes (B, N, NODE_DIM)``, ``edges (B, N, N,
    EDGE_DIM)``, ``node_mask (B, N)`` with N the largest graph."""
    n = max((g.n_nodes for g in graphs), default=0)
    nodes = np.zeros((len(graphs), n, NODE_DIM), dtype=np.float32)
    edges = np.zeros((len(graphs), n, n, EDGE_DIM), dtype=np.float32)
    mask = np.zeros((len(graphs), n), dtype=bool)
    for k, g in enumerate(graphs):
        m = g.n_nodes
        nodes[k, :m] = node_inputs(g)
        edges[k, :m, :m] = edge_inputs(g)
        mask[k, :m] = True
    return nodes, edges, mask


def _elu(x: NDArray[np.float32]) -> NDArray[np.float32]:
    return np.where(x > 0, x, np.expm1(np.minimum(x, 0)))


@dataclass(frozen=True)
class _Layer:
    edge: NDArray[np.float32]
    edge_bias: NDArray[np.float32]
    src: NDArray[np.float32]
    dst: NDArray[np.float32]
    attention: NDArray[np.float32]
    node: NDArray[np.float32]
    node_bias: NDArray[np.float32]


@dataclass(frozen=True, eq=False)
class LearnedEdgeFeatures:
    """Trained edge-feature network weights and their calibrated threshold: a
    :class:`freealign.mass.EdgeFeatureTest` (``MassConfig(feature_test=...)``).

    Attributes:
        architecture: the network's shape.
        state: the network's ``state_dict`` as float32 numpy arrays.
        threshold: edges agree when their features are at most this far apart (Euclidean).
        record: the training record (data, command, seed, validation); {} when none.
    """

    architecture: GnnArchitecture
    state: dict[str, NDArray[np.float32]]
    threshold: float
    record: dict[str, Any] = field(default_factory=dict)
    _layers: tuple[_Layer, ...] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        try:
            layers = self._unpack()
        except (KeyError, ValueError) as exc:
            raise ValueError(f"state: the weights do not match the architecture {self.architecture}"
                             f" ({type(exc).__name__}: {exc})") from exc
        object.__setattr__(self, "_layers", layers)

    def _unpack(self) -> tuple[_Layer, ...]:
        arch = self.architecture
        h, c = arch.heads, arch.hidden_channels
        layers = []
        for k in range(arch.num_layers):
            p = f"layers.{k}."
            att = self.state[p + "attention"].reshape(h, c)
            block = np.zeros((h * c, h), dtype=np.float32)
            for head in range(h):
                block[head * c:(head + 1) * c, head] = att[head]
            layers.append(_Layer(
                edge=self.state[p + "lin_edge.weight"].T.copy(),
                edge_bias=self.state[p + "edge_bias"],
                src=self.state[p + "lin_src.weight"].T.copy(),
                dst=self.state[p + "lin_dst.weight"].T.copy(),
                attention=block,
                node=self.state[p + "lin_node.weight"].T.copy(),
                node_bias=self.state[p + "lin_node.bias"]))
        return tuple(layers)

    @classmethod
    def from_network(cls, network: torch.nn.Module, threshold: float,
                     record: dict[str, Any] | None = None) -> LearnedEdgeFeatures:
        """Copy the weights of a torch :class:`EdgeFeatureNet`."""
        state = {k: v.detach().cpu().numpy().astype(np.float32).copy()
                 for k, v in network.state_dict().items()}
        return cls(network.architecture, state, float(threshold), dict(record or {}))

    def edge_features(self, graph: SalientGraph) -> NDArray[np.float32]:
        """``(N, N, k)`` float32 edge features of one graph (numpy; the diagonal is zero)."""
        arch, P = self.architecture, self.state
        n = graph.n_nodes
        if n == 0:
            return np.zeros((0, 0, arch.out_channels), dtype=np.float32)
        x = _elu(node_inputs(graph) @ P["node_encoder.weight"].T + P["node_encoder.bias"])
        e = edge_inputs(graph).reshape(n * n, EDGE_DIM) @ P["edge_encoder.weight"].T
        e += P["edge_encoder.bias"]
        np.maximum(e, 0.0, out=e)
        diagonal = np.arange(n) * (n + 1)  # rows of the (n * n, .) edge arrays with i == u
        for k, layer in enumerate(self._layers):
            f = e @ layer.edge
            f += layer.edge_bias
            f3 = f.reshape(n, n, -1)
            f3 += (x @ layer.src)[:, None]
            f3 += (x @ layer.dst)[None]
            np.maximum(f, np.float32(LEAKY_SLOPE) * f, out=f)
            if k + 1 < len(self._layers):  # the last layer's node update is never read
                logits = f @ layer.attention
                logits[diagonal] = -np.inf
                logits = logits.reshape(n, n, arch.heads)
                logits -= logits.max(axis=0, keepdims=True)
                alpha = np.exp(logits)
                alpha /= alpha.sum(axis=0, keepdims=True)
                alpha = np.nan_to_num(alpha, nan=0.0)
                messages = (x @ layer.node + layer.node_bias).reshape(n, arch.heads, -1)
                # x'_j = sum_i alpha_ij m_i, per head: (H, n, n) @ (H, n, C)
                update = np.matmul(alpha.transpose(2, 1, 0), messages.transpose(1, 0, 2))
                x = x + _elu(update.transpose(1, 0, 2).reshape(n, -1))
            f[diagonal] = 0.0
            e = e + f
        W = e @ P["head.weight"].T
        W += P["head.bias"]
        W = W.reshape(n, n, arch.out_channels)
        W = 0.5 * (W + W.transpose(1, 0, 2))
        W[np.arange(n), np.arange(n)] = 0.0
        return W.astype(np.float32, copy=False)

    def with_threshold(self, threshold: float) -> LearnedEdgeFeatures:
        """The same weights with another threshold."""
        return LearnedEdgeFeatures(self.architecture, self.state, float(threshold), self.record)
