"""freealign.gnn: the EdgeGAT layer against a looped reference of DGL's EGATConv equations,
dense vs padded batches, invariance of the inputs and outputs, the numpy inference against
the torch forward, and the contrastive loss and its sampling."""

from __future__ import annotations

import math

import numpy as np
import pytest

from freealign.evaluation.planted import make_layout, make_pair, random_se2

torch = pytest.importorskip("torch")
torch.set_num_threads(1)

from freealign.geometry import transform_boxes
from freealign.gnn.features import EDGE_DIM, NODE_DIM, edge_inputs, node_inputs
from freealign.gnn.layers import EdgeGATConv, complete_adjacency
from freealign.gnn.loss import contrastive_loss, sample_edges
from freealign.gnn.model import GnnArchitecture, LearnedEdgeFeatures, batch_inputs
from freealign.gnn.network import build_network
from freealign.graph import build_graph

ATOL = 1e-5


def looped_egat(layer: EdgeGATConv, x: torch.Tensor, e: torch.Tensor, edges: list[tuple[int, int]]):
    """DGL's EGATConv on one graph, edge by edge, from the layer's weights."""
    h, fe, fn = layer.heads, layer.edge_out_channels, layer.out_channels
    n = x.shape[0]
    f_out = {}
    for i, j in edges:
        f = (layer.lin_src.weight @ x[i] + layer.lin_dst.weight @ x[j]
             + layer.lin_edge.weight @ e[i, j] + layer.edge_bias)
        f_out[(i, j)] = torch.nn.functional.leaky_relu(f, layer.negative_slope).view(h, fe)
    nodes = torch.zeros(n, h, fn)
    for j in range(n):
        sources = [i for i, jj in edges if jj == j]
        if not sources:
            continue
        logits = torch.stack([(f_out[(i, j)] * layer.attention[0]).sum(-1) for i in sources])
        alpha = torch.softmax(logits, dim=0)
        for a, i in zip(alpha, sources, strict=True):
            nodes[j] += a[:, None] * (layer.lin_node(x[i]).view(h, fn))
    edge_out = torch.zeros(n, n, h, fe)
    for (i, j), f in f_out.items():
        edge_out[i, j] = f
    return nodes, edge_out


def test_egat_matches_looped_reference_and_padding():
    torch.manual_seed(0)
    layer = EdgeGATConv(5, 3, 4, edge_out_channels=2, heads=2)
    sizes = [4, 6, 1]
    n = max(sizes)
    x = torch.randn(len(sizes), n, 5)
    e = torch.randn(len(sizes), n, n, 4)
    mask = torch.zeros(len(sizes), n, dtype=torch.bool)
    for b, s in enumerate(sizes):
        mask[b, :s] = True
    adjacency = complete_adjacency(mask)
    adjacency[0, 0, 1] = False  # a missing edge: 0 -> 1 of the first graph
    nodes, edges = layer(x, e, adjacency)
    assert nodes.shape == (3, n, 2, 3) and edges.shape == (3, n, n, 2, 2)
    for b, s in enumerate(sizes):
        edge_list = [(i, j) for i in range(s) for j in range(s) if adjacency[b, i, j]]
        ref_nodes, ref_edges = looped_egat(layer, x[b, :s], e[b, :s, :s], edge_list)
        torch.testing.assert_close(nodes[b, :s], ref_nodes, atol=ATOL, rtol=1e-5)
        torch.testing.assert_close(edges[b, :s, :s], ref_edges, atol=ATOL, rtol=1e-5)
        # padding neither reads nor writes: the graph alone gives the same numbers
        alone_n, alone_e = layer(x[b:b + 1, :s], e[b:b + 1, :s, :s], adjacency[b:b + 1, :s, :s])
        torch.testing.assert_close(nodes[b:b + 1, :s], alone_n, atol=ATOL, rtol=1e-5)
        torch.testing.assert_close(edges[b:b + 1, :s, :s], alone_e, atol=ATOL, rtol=1e-5)
        assert torch.all(edges[b, s:] == 0) and torch.all(edges[b, :, s:] == 0)
    assert torch.all(nodes[2] == 0)  # one node, no edge: nothing to attend to


def test_egat_api_reset_and_bad_input():
    layer = EdgeGATConv(in_channels=4, out_channels=3, edge_dim=2, heads=2)
    assert (layer.in_channels, layer.out_channels, layer.edge_dim, layer.heads) == (4, 3, 2, 2)
    assert layer.edge_out_channels == 3
    torch.manual_seed(1)
    layer.reset_parameters()
    first = {k: v.clone() for k, v in layer.state_dict().items()}
    with torch.no_grad():
        layer.lin_node.weight.add_(1.0)
    torch.manual_seed(1)
    layer.reset_parameters()
    for k, v in layer.state_dict().items():
        torch.testing.assert_close(v, first[k])
    assert torch.all(layer.edge_bias == 0) and torch.all(layer.lin_node.bias == 0)
    x, e = torch.zeros(1, 3, 4), torch.zeros(1, 3, 3, 2)
    adj = complete_adjacency(torch.ones(1, 3, dtype=torch.bool))
    with pytest.raises(ValueError, match=r"x: expected \(B, N, 4\)"):
        layer(torch.zeros(1, 3, 5), e, adj)
    with pytest.raises(ValueError, match="edge_attr: expected"):
        layer(x, torch.zeros(1, 3, 3, 3), adj)
    with pytest.raises(ValueError, match="adjacency: expected"):
        layer(x, e, adj[:, :2])
    with pytest.raises(ValueError, match="heads: expected >= 1"):
        EdgeGATConv(4, 3, 2, heads=0)


def test_inputs_are_frame_invariant_and_tell_a_mirror(rng):
    boxes = make_layout(9, rng)
    moved = transform_boxes(random_se2(rng, 80.0), boxes)
    flipped = moved.copy()
    flipped[::2, 6] += np.pi  # a detector's yaw flip
    g, g_moved = build_graph(boxes), build_graph(flipped)
    np.testing.assert_allclose(edge_inputs(g), edge_inputs(g_moved), atol=1e-4)
    np.testing.assert_allclose(node_inputs(g), node_inputs(g_moved), atol=1e-6)
    assert edge_inputs(g).shape == (9, 9, EDGE_DIM) and node_inputs(g).shape == (9, NODE_DIM)
    mirror = boxes.copy()
    mirror[:, 1] *= -1.0
    mirror[:, 6] *= -1.0
    assert not np.allclose(edge_inputs(build_graph(mirror)), edge_inputs(g), atol=1e-2)


def random_network(seed: int) -> torch.nn.Module:
    torch.manual_seed(seed)
    net = build_network(GnnArchitecture(hidden_channels=4, heads=2, num_layers=2,
                                        out_channels=5))
    return net.eval()


def test_network_symmetric_padded_and_numpy_equal(rng):
    net = random_network(3)
    graphs = [build_graph(make_layout(n, rng), scores=rng.uniform(0.3, 1.0, n),
                          labels=rng.integers(1, 3, n)) for n in (7, 3, 12)]
    nodes, edges, mask = (torch.from_numpy(a) for a in batch_inputs(graphs))
    with torch.no_grad():
        W = net(nodes, edges, mask).numpy()
    numpy_test = LearnedEdgeFeatures.from_network(net, threshold=0.5)
    for b, g in enumerate(graphs):
        n = g.n_nodes
        Wb = W[b, :n, :n]
        np.testing.assert_allclose(Wb, Wb.transpose(1, 0, 2), atol=1e-6)
        assert np.all(Wb[np.arange(n), np.arange(n)] == 0) and np.all(W[b, n:] == 0)
        np.testing.assert_allclose(numpy_test.edge_features(g), Wb, atol=ATOL)
    assert numpy_test.edge_features(build_graph(np.zeros((0, 7)))).shape == (0, 0, 5)


def test_network_output_is_frame_invariant(rng):
    net = LearnedEdgeFeatures.from_network(random_network(4), threshold=0.5)
    boxes = make_layout(10, rng)
    moved = transform_boxes(random_se2(rng, 50.0), boxes)
    moved[1::3, 6] -= np.pi
    np.testing.assert_allclose(net.edge_features(build_graph(boxes)),
                               net.edge_features(build_graph(moved)), atol=1e-4)


def test_sampling_is_balanced_and_correct(rng):
    pair = make_pair(8, 4, 5, 0.0, rng, extent_m=30.0)
    ga, gb = build_graph(pair.ego_boxes), build_graph(pair.collab_boxes)
    m = pair.true_matches
    samples = sample_edges([m, m[:1]], [ga.distance, ga.distance], [gb.distance, gb.distance],
                           rng, hard_fraction=1.0, hard_tolerance_m=1.0)
    partner = dict(m.tolist())
    # pair 0: all 8 * 7 / 2 corresponding edges; pair 1 has one match, so no edge
    assert len(samples.positive) == 28 and np.all(samples.positive[:, 0] == 0)
    for _, i, u, j, v in samples.positive:
        assert partner[i] == j and partner[u] == v
    assert len(samples.negative) == len(samples.positive)  # one negative per positive
    for (_, i, u, j, v), hard in zip(samples.negative, samples.hard, strict=True):
        assert i != u and j != v
        assert {j, v} != {partner.get(i), partner.get(u)}
        if hard:
            assert abs(ga.distance[i, u] - gb.distance[j, v]) <= 1.0 + 1e-5
    assert samples.hard.mean() > 0.5  # hard ones wherever a length-compatible edge exists
    with pytest.raises(ValueError, match="hard_fraction"):
        sample_edges([m], [ga.distance], [gb.distance], rng, hard_fraction=1.5)


def test_contrastive_loss_value_and_training_separates(rng):
    pair = make_pair(8, 3, 3, 0.05, rng, extent_m=40.0)
    ga, gb = build_graph(pair.ego_boxes), build_graph(pair.collab_boxes)
    samples = sample_edges([pair.true_matches], [ga.distance], [gb.distance], rng)
    W_a = torch.randn(1, ga.n_nodes, ga.n_nodes, 3)
    W_b = torch.randn(1, gb.n_nodes, gb.n_nodes, 3)
    loss, stats = contrastive_loss(W_a, W_b, samples, margin=1.0)
    p, q = samples.positive, samples.negative
    d_pos = ((W_a[0, p[:, 1], p[:, 2]] - W_b[0, p[:, 3], p[:, 4]]) ** 2).sum(-1)
    d_neg = ((W_a[0, q[:, 1], q[:, 2]] - W_b[0, q[:, 3], q[:, 4]]) ** 2).sum(-1).sqrt()
    expected = d_pos.mean() + (torch.relu(1.0 - d_neg) ** 2).mean()
    assert float(loss) == pytest.approx(float(expected), rel=1e-5)
    assert stats["positive_distance"] == pytest.approx(float(d_pos.sqrt().mean()), rel=1e-5)
    with pytest.raises(ValueError, match="margin"):
        contrastive_loss(W_a, W_b, samples, margin=0.0)

    net = random_network(5).train()
    opt = torch.optim.Adam(net.parameters(), lr=1e-2)
    inputs_a = [torch.from_numpy(a) for a in batch_inputs([ga])]
    inputs_b = [torch.from_numpy(a) for a in batch_inputs([gb])]
    first = None
    for _ in range(60):
        loss, stats = contrastive_loss(net(*inputs_a), net(*inputs_b), samples, margin=1.0)
        first = float(loss.detach()) if first is None else first
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert float(loss.detach()) < 0.5 * first
    assert stats["negative_distance"] > 2.0 * stats["positive_distance"]
    assert math.isfinite(stats["negatives_inside_margin"])


def test_weights_that_do_not_fit_the_architecture_raise_value_error():
    from freealign import gnn
    from freealign.gnn.model import LearnedEdgeFeatures

    model = gnn.load_pretrained()
    with pytest.raises(ValueError, match="do not match the architecture"):
        LearnedEdgeFeatures(architecture=model.architecture, state={}, threshold=0.3)
