"""MASS with a learned edge-feature test (MassConfig.feature_test): off is exactly the
distance / heading search, an oracle feature test resolves layouts distances cannot, and the
shipped GNN weights load offline and plug into align()."""

from __future__ import annotations

import subprocess
import sys
from dataclasses import dataclass, replace

import numpy as np
import pytest
from searching import every_finished, hypotheses_of

from freealign.align import AlignConfig, align
from freealign.evaluation.planted import make_pair, random_se2
from freealign.geometry import pose_error, se2_inverse, transform_boxes
from freealign.graph import SalientGraph, build_graph
from freealign.mass import MassConfig, node_compatibility, search


@dataclass(frozen=True, eq=False)
class ConstantFeatures:
    """Every edge has the same feature: the test always agrees."""

    threshold: float = 1.0

    def edge_features(self, graph: SalientGraph) -> np.ndarray:
        return np.zeros((graph.n_nodes, graph.n_nodes, 3), dtype=np.float32)


@dataclass(frozen=True, eq=False)
class OracleFeatures:
    """Edge features that know each box's object id: ``W[i, u] = e(id_i) + e(id_u)`` with a
    random embedding e; ``ids`` maps ``id(graph)`` to the graph's ``(N,)`` object ids."""

    ids: dict[int, np.ndarray]
    threshold: float = 0.1

    def edge_features(self, graph: SalientGraph) -> np.ndarray:
        ids = self.ids[id(graph)]
        emb = np.random.default_rng(7).normal(size=(int(ids.max()) + 1, 8)).astype(np.float32)
        W = emb[ids][:, None] + emb[ids][None, :]
        W[np.arange(len(ids)), np.arange(len(ids))] = 0.0
        return W




def _graphs(pair):
    ga, gb = build_graph(pair.ego_boxes), build_graph(pair.collab_boxes)
    return ga, gb, node_compatibility(ga, gb)


@pytest.mark.parametrize(("n_common", "extra", "seed"), [(6, 3, 0), (9, 2, 1), (18, 8, 2)])
def test_always_agreeing_features_change_nothing(n_common, extra, seed):
    """The feature test only ever removes edges: one that passes every edge gives the same
    candidates and hypotheses, on the table path (small) and the batch path (26 x 26)."""
    pair = make_pair(n_common, extra, extra, 0.1, np.random.default_rng(seed))
    ga, gb, ok = _graphs(pair)
    for cfg in (MassConfig(), MassConfig(heading_tolerance_deg=None), MassConfig(max_anchors=1)):
        on = replace(cfg, feature_test=ConstantFeatures())
        plain, with_test = search(ga, gb, ok, cfg).candidates, search(ga, gb, ok, on).candidates
        for name in ("partner", "anchors_a", "anchors_b", "n_anchor", "discrepancy"):
            np.testing.assert_array_equal(getattr(plain, name), getattr(with_test, name))
        a, b = hypotheses_of(ga, gb, ok, cfg), hypotheses_of(ga, gb, ok, on)
        assert [h.score for h in a] == [h.score for h in b]
        for x, y in zip(a, b, strict=True):
            np.testing.assert_array_equal(x.matches, y.matches)


def grid_pair(side: int, seed: int):
    """A square grid of identical boxes (distances alone cannot tell its rotations apart),
    the collaborator seeing it from another pose, with one extra box on each side."""
    rng = np.random.default_rng(seed)
    xs = np.arange(side) * 8.0
    centres = np.stack(np.meshgrid(xs, xs), -1).reshape(-1, 2)
    n = len(centres)
    world = np.zeros((n + 2, 7))
    world[:n, :2] = centres
    world[n:, :2] = [[-20.0, 3.0], [5.0, -25.0]]
    world[:, 3:6] = [4.5, 1.9, 1.6]
    world[:, 6] = 0.3
    ids = np.arange(n + 2)
    ego_idx = np.r_[np.arange(n), n]
    collab_idx = np.r_[np.arange(n), n + 1]
    pa, pb = rng.permutation(len(ego_idx)), rng.permutation(len(collab_idx))
    T = random_se2(rng, 20.0)
    ego = world[ego_idx][pa]
    collab = transform_boxes(se2_inverse(T), world[collab_idx][pb])
    ids_a, ids_b = ids[ego_idx][pa], ids[collab_idx][pb]
    truth = {(int(np.flatnonzero(ids_a == k)[0]), int(np.flatnonzero(ids_b == k)[0]))
             for k in range(n)}
    return ego, collab, ids_a, ids_b, truth


@pytest.mark.parametrize(("side", "seed"), [(3, 0), (5, 1)])
def test_oracle_features_resolve_a_symmetric_grid(side, seed):
    ego, collab, ids_a, ids_b, truth = grid_pair(side, seed)
    ga, gb = build_graph(ego), build_graph(collab)
    ok = node_compatibility(ga, gb)
    cfg = MassConfig(heading_tolerance_deg=None, max_hypotheses=8)
    plain = every_finished(ga, gb, ok, cfg)
    # distances alone: several different maximum subgraphs (the grid's rotations)
    largest = max(h.size for h in plain)
    assert len({tuple(map(tuple, h.matches.tolist())) for h in plain if h.size == largest}) >= 2
    oracle = OracleFeatures({id(ga): ids_a, id(gb): ids_b})
    on = MassConfig(heading_tolerance_deg=None, max_hypotheses=8, feature_test=oracle)
    found = every_finished(ga, gb, ok, on)
    assert found
    assert {tuple(x) for x in max(found, key=lambda h: h.size).matches.tolist()} == truth
    for h in found:  # every subgraph left is part of the truth (a lone edge may be swapped:
        if h.size >= 3:  # symmetric edge features cannot orient one edge)
            assert {tuple(x) for x in h.matches.tolist()} <= truth


def test_feature_test_is_validated(rng):
    with pytest.raises(ValueError, match="feature_test: expected None or an object"):
        MassConfig(feature_test="gnn")
    with pytest.raises(ValueError, match="feature_test.threshold"):
        MassConfig(feature_test=ConstantFeatures(threshold=0.0))
    with pytest.raises(ValueError, match="max_anchors: expected >= 1"):
        MassConfig(max_anchors=0)

    @dataclass(frozen=True)
    class WrongShape:
        threshold: float = 1.0

        def edge_features(self, graph):
            return np.zeros((graph.n_nodes, 3), dtype=np.float32)

    pair = make_pair(5, 1, 1, 0.0, rng)
    ga, gb, ok = _graphs(pair)
    with pytest.raises(ValueError, match=r"feature_test: expected ego edge features of shape"):
        hypotheses_of(ga, gb, ok, MassConfig(feature_test=WrongShape()))


def test_single_anchor_search_finds_the_planted_subgraph(rng):
    pair = make_pair(7, 3, 3, 0.0, rng)
    ga, gb, ok = _graphs(pair)
    hypotheses = hypotheses_of(ga, gb, ok, MassConfig(max_anchors=1))
    assert all(h.n_anchors == 1 for h in hypotheses)
    best = max(hypotheses, key=lambda h: h.size)
    assert {tuple(x) for x in best.matches.tolist()} == {tuple(x)
                                                          for x in pair.true_matches.tolist()}


def test_import_and_load_without_torch():
    """The shipped weights load and run with numpy alone (torch made unimportable)."""
    code = ("import sys; sys.modules['torch'] = None; "
            "import numpy as np, freealign, freealign.mass, freealign.align; "
            "import freealign.gnn as g; from freealign.graph import build_graph; "
            "from freealign.evaluation.planted import make_layout; "
            "t = g.load_pretrained(); "
            "W = t.edge_features(build_graph(make_layout(12, np.random.default_rng(0)))); "
            "assert W.shape == (12, 12, t.architecture.out_channels), W.shape; "
            "assert np.isfinite(W).all() and np.abs(W).max() > 0")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_shipped_weights_load_and_align(noisy_planted_pair):
    from freealign.gnn import load_pretrained, weights_path

    test = load_pretrained()
    assert weights_path().stat().st_size < 5 * 2**20
    record = test.record
    assert record["threshold"] == test.threshold > 0
    assert "command" in record["training"] and "seed" in record["training"]
    assert record["training"]["data"]["n_train_pairs"] > 0
    assert load_pretrained(threshold=0.5).threshold == 0.5
    ego, collab, T, _ = noisy_planted_pair
    g = build_graph(ego)
    W = test.edge_features(g)
    assert W.shape[:2] == (len(ego), len(ego)) and W.dtype == np.float32
    cfg = AlignConfig(mass=MassConfig(feature_test=test))
    assert cfg.mass_config().feature_test is test
    res = align(ego, collab, config=cfg)
    assert res.success
    dt, dr = pose_error(res.transform, T)
    assert dt < 0.3 and dr < 1.0
    with pytest.raises(FileNotFoundError, match="GNN weights not found"):
        load_pretrained(weights_path().with_name("missing.npz"))


class _OnlyTheTruth:
    """A feature test that keeps only edges consistent with one known transform: features are
    edge midpoints, the collaborator's mapped into the ego frame (a stand-in for a learned test
    that prunes a rival)."""

    threshold = 0.5

    def __init__(self, ego_n: int, T_ego_from_collab):
        self.ego_n, self.T = ego_n, np.asarray(T_ego_from_collab)

    def edge_features(self, graph):
        c = graph.centres
        if graph.n_nodes != self.ego_n:
            c = c @ self.T[:2, :2].T + self.T[:2, 2]
        return ((c[:, None, :] + c[None, :, :]) / 2.0).astype(np.float32)


def test_pruning_by_the_feature_test_cannot_hide_a_rival_from_the_margin():
    from freealign import AlignConfig, MassConfig, align
    from freealign.geometry import se2_matrix

    pair = make_pair(7, 0, 0, 0.03, 1, max_translation_m=10.0)
    twin = pair.ego_boxes.copy()
    twin[:, 0] += 40.0  # a repeated street: the collaborator's view fits twice
    ego = np.concatenate([pair.ego_boxes, twin])
    plain = align(ego, pair.collab_boxes)
    assert not plain.success and plain.reason.startswith("ambiguous")
    test = _OnlyTheTruth(len(ego), se2_matrix(40.0, 0.0, 0.0) @ pair.T_ego_from_collab)
    lured = align(ego, pair.collab_boxes, config=AlignConfig(mass=MassConfig(feature_test=test)))
    # the feature test keeps only the twin; the twin's margin is still measured against the
    # truth the plain search grows, so it stays ambiguous
    assert not lured.success and lured.reason.startswith("ambiguous")
