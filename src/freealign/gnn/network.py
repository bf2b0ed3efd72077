"""The torch edge-feature network :class:`EdgeFeatureNet` (training and batched inference)."""

from __future__ import annotations

from torch import Tensor, nn

from freealign.gnn.features import EDGE_DIM, NODE_DIM
from freealign.gnn.layers import EdgeGATConv, complete_adjacency
from freealign.gnn.model import LEAKY_SLOPE, GnnArchitecture

__all__ = ["EdgeFeatureNet", "build_network"]


class EdgeFeatureNet(nn.Module):
    """Invariant inputs -> symmetric edge features ``W`` ``(B, N, N, k)``.

    Linear encoders (ELU on nodes, ReLU on edges) lift node and edge inputs to
    ``heads * hidden_channels``; each EdgeGAT layer updates both (heads concatenated,
    residual; ELU on the node update, the edge update is already a LeakyReLU; the last layer's
    node update is skipped, nothing reads it); a linear head maps the last edge features to k
    outputs, averaged over i -> u and u -> i.
    """

    def __init__(self, architecture: GnnArchitecture) -> None:
        super().__init__()
        self.architecture = architecture
        width = architecture.width
        self.node_encoder = nn.Linear(NODE_DIM, width)
        self.edge_encoder = nn.Linear(EDGE_DIM, width)
        self.layers = nn.ModuleList(
            EdgeGATConv(width, architecture.hidden_channels, width, heads=architecture.heads,
                        negative_slope=LEAKY_SLOPE)
            for _ in range(architecture.num_layers))
        self.head = nn.Linear(width, architecture.out_channels)

    def reset_parameters(self) -> None:
        for module in (self.node_encoder, self.edge_encoder, self.head, *self.layers):
            module.reset_parameters()

    def forward(self, nodes: Tensor, edges: Tensor, node_mask: Tensor) -> Tensor:
        """Args: ``nodes (B, N, NODE_DIM)``, ``edges (B, N, N, EDGE_DIM)``, ``node_mask (B, N)``
        bool. Returns ``W (B, N, N, k)``, zero on the diagonal and on padding."""
        adjacency = complete_adjacency(node_mask)
        x = nn.functional.elu(self.node_encoder(nodes))
        e = nn.functional.relu(self.edge_encoder(edges))
        b, n = node_mask.shape
        last = len(self.layers) - 1
        for k, layer in enumerate(self.layers):
            dx, de = layer(x, e, adjacency, update_nodes=k < last)
            if dx is not None:
                x = x + nn.functional.elu(dx.reshape(b, n, -1))
            e = e + de.reshape(b, n, n, -1)
        W = self.head(e)
        W = 0.5 * (W + W.transpose(1, 2))
        return W * adjacency[..., None]


def build_network(architecture: GnnArchitecture | None = None) -> EdgeFeatureNet:
    """A fresh :class:`EdgeFeatureNet`."""

    return EdgeFeatureNet(architecture if architecture is not None else GnnArchitecture())
