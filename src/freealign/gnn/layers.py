"""EdgeGAT: graph attention that updates node and edge features, dense and masked (torch).

The equations are those of DGL's ``EGATConv`` (Kaminski et al., "Rossmann-toxicity prediction
with deep graph attention networks", after Gong & Cheng 2019), written for dense batches so one
batch holds graphs of different sizes (padded, with a node mask). For edge i -> j (source i,
target j) and head h::

    f'_ij = LeakyReLU(A_src x_i + A_dst x_j + A_edge e_ij + b)     (new edge feature)
    s_ij  = <a_h, f'_ij,h>                                           (attention logit)
    alpha_ij = softmax over the sources i of target j of s_ij
    x'_j  = sum_i alpha_ij (W x_i + c)                               (new node feature)

``A_src``, ``A_dst``, ``A_edge`` have no bias; ``b`` is one shared edge bias; ``W`` has the
bias ``c``. Heads are kept apart in the outputs: nodes ``(B, N, heads, out_channels)``, edges
``(B, N, N, heads, edge_out_channels)``. A node with no valid source gets zeros (the empty sum,
as in DGL).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

__all__ = ["EdgeGATConv", "complete_adjacency"]


def complete_adjacency(node_mask: Tensor) -> Tensor:
    """``(B, N, N)`` bool: every edge i -> j between two valid nodes, i != j, of a
    ``(B, N)`` bool node mask (the salient-object graph is complete, without self loops)."""
    adj = node_mask[:, :, None] & node_mask[:, None, :]
    eye = torch.eye(node_mask.shape[1], dtype=torch.bool, device=node_mask.device)
    return adj & ~eye


class EdgeGATConv(nn.Module):
    """One EdgeGAT layer (DGL ``EGATConv`` equations, dense, masked).

    Args:
        in_channels: node input width F.
        out_channels: node output width per head.
        edge_dim: edge input width E.
        edge_out_channels: edge output width per head (default ``out_channels``).
        heads: attention heads.
        negative_slope: slope of the LeakyReLU on the new edge features.
    """

    def __init__(self, in_channels: int, out_channels: int, edge_dim: int, *,
                 edge_out_channels: int | None = None, heads: int = 1,
                 negative_slope: float = 0.01) -> None:
        super().__init__()
        for name, value in (("in_channels", in_channels), ("out_channels", out_channels),
                            ("edge_dim", edge_dim), ("heads", heads)):
            if value < 1:
                raise ValueError(f"{name}: expected >= 1, got {value}")
        self.in_channels = in_channels
        self.out_channels = out_channels
        self.edge_dim = edge_dim
        self.edge_out_channels = out_channels if edge_out_channels is None else edge_out_channels
        if self.edge_out_channels < 1:
            raise ValueError(f"edge_out_channels: expected >= 1, got {edge_out_channels}")
        self.heads = heads
        self.negative_slope = negative_slope
        fe = heads * self.edge_out_channels
        self.lin_src = nn.Linear(in_channels, fe, bias=False)
        self.lin_dst = nn.Linear(in_channels, fe, bias=False)
        self.lin_edge = nn.Linear(edge_dim, fe, bias=False)
        self.edge_bias = nn.Parameter(torch.empty(fe))
        self.attention = nn.Parameter(torch.empty(1, heads, self.edge_out_channels))
        self.lin_node = nn.Linear(in_channels, heads * out_channels, bias=True)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """DGL's initialisation: Xavier normal (ReLU gain) weights, zero biases."""
        gain = nn.init.calculate_gain("relu")
        for lin in (self.lin_node, self.lin_src, self.lin_dst, self.lin_edge):
            nn.init.xavier_normal_(lin.weight, gain=gain)
        nn.init.xavier_normal_(self.attention, gain=gain)
        nn.init.zeros_(self.edge_bias)
        nn.init.zeros_(self.lin_node.bias)

    def forward(self, x: Tensor, edge_attr: Tensor, adjacency: Tensor, *,
                update_nodes: bool = True) -> tuple[Tensor | None, Tensor]:
        """Update node and edge features.

        Args:
            x: ``(B, N, in_channels)`` node features (padding rows are ignored).
            edge_attr: ``(B, N, N, edge_dim)``; ``edge_attr[b, i, j]`` is edge i -> j.
            adjacency: ``(B, N, N)`` bool, which edges i -> j exist.
            update_nodes: False skips the attention and returns None for the nodes (a last
                layer whose node features nobody reads).

        Returns:
            ``(nodes (B, N, heads, out_channels), edges (B, N, N, heads,
            edge_out_channels))``; entries of missing edges are zero.
        """
        if x.dim() != 3 or x.shape[-1] != self.in_channels:
            raise ValueError(f"x: expected (B, N, {self.in_channels}), got {tuple(x.shape)}")
        b, n, _ = x.shape
        if edge_attr.shape != (b, n, n, self.edge_dim):
            raise ValueError(f"edge_attr: expected {(b, n, n, self.edge_dim)}, got "
                             f"{tuple(edge_attr.shape)}")
        if adjacency.shape != (b, n, n):
            raise ValueError(f"adjacency: expected {(b, n, n)}, got {tuple(adjacency.shape)}")
        h, fe = self.heads, self.edge_out_channels
        f = nn.functional.linear(edge_attr, self.lin_edge.weight, self.edge_bias)
        f = f + self.lin_src(x)[:, :, None]
        f += self.lin_dst(x)[:, None, :]
        f = nn.functional.leaky_relu(f, self.negative_slope).view(b, n, n, h, fe)
        mask = adjacency[..., None]
        edges = f * mask[..., None]
        if not update_nodes:
            return None, edges
        logits = (f * self.attention).sum(-1)
        logits = logits.masked_fill(~mask, -math.inf)
        alpha = torch.softmax(logits, dim=1)
        alpha = torch.nan_to_num(alpha, nan=0.0)
        messages = self.lin_node(x).view(b, n, h, self.out_channels)
        nodes = torch.einsum("bijh,bihc->bjhc", alpha, messages)
        return nodes, edges

    def __repr__(self) -> str:
        return (f"{type(self).__name__}({self.in_channels}, {self.out_channels}, "
                f"edge_dim={self.edge_dim}, edge_out_channels={self.edge_out_channels}, "
                f"heads={self.heads})")
