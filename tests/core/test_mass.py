"""MASS (freealign.mass) against an exact maximum-common-subgraph oracle on small planted
graphs, plus label constraints, degenerate inputs and SE(2) / permutation invariance."""

from __future__ import annotations

import sys

import networkx as nx
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from searching import every_finished, hypotheses_of

import freealign
from freealign.align import SearchMemo
from freealign.evaluation.planted import make_layout, make_pair, random_se2
from freealign.geometry import transform_boxes
from freealign.graph import build_graph
from freealign.mass import MassConfig, node_compatibility, search
from freealign.scoring import PairTables

TOLERANCE_M = 0.5
DISTANCE_ONLY = MassConfig(heading_tolerance_deg=None, distance_tolerance_m=TOLERANCE_M)




def association_graph(ga, gb, node_ok, tolerance_m: float = TOLERANCE_M) -> nx.Graph:
    """Nodes: compatible pairs (u, v); edges: (u, v)-(u', v') with u != u', v != v' and
    |D_ego[u, u'] - D_collab[v, v']| <= tolerance. Its cliques are the common subgraphs."""
    G = nx.Graph()
    nodes = [(int(u), int(v)) for u, v in zip(*np.nonzero(node_ok))]
    G.add_nodes_from(nodes)
    Da = ga.distance.astype(np.float64)
    Db = gb.distance.astype(np.float64)
    for i, (u, v) in enumerate(nodes):
        for u2, v2 in nodes[i + 1:]:
            if u != u2 and v != v2 and abs(Da[u, u2] - Db[v, v2]) <= tolerance_m:
                G.add_edge((u, v), (u2, v2))
    return G


def oracle(ga, gb, node_ok) -> tuple[int, list[set[tuple[int, int]]]]:
    """Exact maximum common subgraph size and every maximum clique."""
    G = association_graph(ga, gb, node_ok)
    if G.number_of_nodes() == 0:
        return 0, []
    best, size = nx.max_weight_clique(G, weight=None)
    assert size == len(best)
    maxima = [set(c) for c in nx.find_cliques(G) if len(c) == size]
    return size, maxima


def as_set(matches) -> set[tuple[int, int]]:
    return {(int(u), int(v)) for u, v in np.asarray(matches).reshape(-1, 2)}


def graphs(pair, ego_labels=None, collab_labels=None):
    ga = build_graph(pair.ego_boxes, labels=ego_labels)
    gb = build_graph(pair.collab_boxes, labels=collab_labels)
    return ga, gb, node_compatibility(ga, gb)


def unique_case(seed: int):
    """4-7 common objects, up to 8 boxes a side, noise-free."""
    rng = np.random.default_rng(seed)
    n_common = int(rng.integers(4, 8))
    n_ego_only = int(rng.integers(0, 9 - n_common))
    n_collab_only = int(rng.integers(0, 9 - n_common))
    return make_pair(n_common, n_ego_only, n_collab_only, 0.0, rng)


@pytest.mark.parametrize("seed", range(40))
def test_mass_finds_the_unique_maximum_common_subgraph(seed):
    pair = unique_case(seed)
    ga, gb, ok = graphs(pair)
    size, maxima = oracle(ga, gb, ok)
    planted = as_set(pair.true_matches)
    # the case is what it claims to be: the planted set is the one maximum clique
    assert maxima == [planted], f"seed {seed}: planted set is not the unique maximum"
    assert size == len(planted)

    hypotheses = hypotheses_of(ga, gb, ok, DISTANCE_ONLY)
    assert hypotheses
    assert hypotheses[0].size == size
    assert max(h.size for h in hypotheses) == size
    assert as_set(hypotheses[0].matches) == planted
    assert hypotheses[0].score == pytest.approx(0.0, abs=1e-4)  # noise-free: edges agree
    assert [h.score for h in hypotheses] == sorted(h.score for h in hypotheses)
    # every hypothesis is a common subgraph: a clique of the association graph, one-to-one
    G = association_graph(ga, gb, ok)
    for h in hypotheses:
        m = h.matches
        assert len(set(m[:, 0].tolist())) == len(m) and len(set(m[:, 1].tolist())) == len(m)
        nodes = [tuple(x) for x in m.tolist()]
        assert all(G.has_edge(a, b) for i, a in enumerate(nodes) for b in nodes[i + 1:])
        assert 1 <= h.n_anchors <= DISTANCE_ONLY.max_anchors


@pytest.mark.parametrize("seed", range(30))
def test_mass_reaches_the_maximum_size_in_dense_scenes(seed):
    """Crowded 20 m scenes, 2-6 common objects: ties may exist, but the largest common
    subgraph MASS grows is as large as the exact maximum (which one the evidence then prefers
    is the scoring's business)."""
    rng = np.random.default_rng(1000 + seed)
    n_common = int(rng.integers(2, 7))
    pair = make_pair(n_common, int(rng.integers(0, 9 - n_common)),
                     int(rng.integers(0, 9 - n_common)), 0.0, rng, extent_m=20.0)
    ga, gb, ok = graphs(pair)
    size, _ = oracle(ga, gb, ok)
    assert size >= n_common
    assert max(h.size for h in every_finished(ga, gb, ok, DISTANCE_ONLY)) == size


@pytest.mark.parametrize("seed", range(5))
def test_mass_with_small_noise_matches_planted(seed):
    rng = np.random.default_rng(500 + seed)
    pair = make_pair(6, 2, 2, 0.05, rng)
    ga, gb, ok = graphs(pair)
    size, maxima = oracle(ga, gb, ok)
    planted = as_set(pair.true_matches)
    assert maxima == [planted]
    hypotheses = hypotheses_of(ga, gb, ok, DISTANCE_ONLY)
    # With noise the eps = sum / r^p ranking can put a spurious 2-node subgraph whose single
    # edge happens to agree closely ahead of the planted one (align() re-ranks hypotheses by
    # likelihood), so only assert that the largest hypothesis is exactly the planted set.
    largest = max(hypotheses, key=lambda h: h.size)
    assert largest.size == size
    assert as_set(largest.matches) == planted
    assert largest.score > 0  # noisy edges disagree a little


@pytest.mark.parametrize("seed", range(5))
def test_mass_with_headings_matches_planted(seed):
    pair = unique_case(seed)
    ga, gb, ok = graphs(pair)
    hypotheses = hypotheses_of(ga, gb, ok, MassConfig(distance_tolerance_m=TOLERANCE_M))
    assert as_set(hypotheses[0].matches) == as_set(pair.true_matches)


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_correspondences_invariant_to_moving_and_permuting_one_side(seed):
    rng = np.random.default_rng(seed)
    pair = make_pair(5, 2, 2, 0.0, rng)
    ga, gb, ok = graphs(pair)
    before = hypotheses_of(ga, gb, ok, DISTANCE_ONLY)
    perm = rng.permutation(len(pair.collab_boxes))
    moved = transform_boxes(random_se2(rng, 200.0), pair.collab_boxes)[perm]
    gm = build_graph(moved)
    after = hypotheses_of(ga, gm, node_compatibility(ga, gm), DISTANCE_ONLY)
    inverse = np.argsort(perm)  # old collab index -> new position
    mapped = {(u, int(inverse[v])) for u, v in as_set(before[0].matches)}
    assert as_set(after[0].matches) == mapped == {
        (u, int(inverse[v])) for u, v in as_set(pair.true_matches)
    }


def test_labels_forbid_matching_different_classes():
    pair = make_pair(6, 1, 1, 0.0, np.random.default_rng(3))
    n, m = len(pair.ego_boxes), len(pair.collab_boxes)
    ego_labels = np.ones(n, dtype=np.int64)
    collab_labels = np.ones(m, dtype=np.int64)
    relabelled = pair.true_matches[0]
    collab_labels[relabelled[1]] = 2  # the collaborator calls one common object something else
    ga, gb, ok = graphs(pair, ego_labels, collab_labels)
    assert not ok[:, relabelled[1]].any()
    assert ok.sum() == n * (m - 1)
    expected = as_set(pair.true_matches) - {(int(relabelled[0]), int(relabelled[1]))}
    size, maxima = oracle(ga, gb, ok)
    assert size == 5
    assert maxima == [expected]
    hypotheses = hypotheses_of(ga, gb, ok, DISTANCE_ONLY)
    assert as_set(hypotheses[0].matches) == expected
    for h in hypotheses:
        u, v = h.matches[:, 0], h.matches[:, 1]
        assert np.array_equal(ego_labels[u], collab_labels[v])


def test_node_compatibility_by_hand():
    boxes_a = np.array([[0, 0, 0, 4.0, 2.0, 1.5, 0], [5, 0, 0, 4.0, 2.0, 1.5, 0],
                        [10, 0, 0, 12.0, 2.5, 3.0, 0]])
    boxes_b = np.array([[0, 0, 0, 4.2, 1.9, 1.5, 0], [5, 0, 0, 4.0, 0.9, 1.5, 0]])
    ga = build_graph(boxes_a, labels=[1, 2, 1])
    gb = build_graph(boxes_b, labels=[1, 2])
    ok = node_compatibility(ga, gb)
    # row 2: a 12 m truck is more than twice a 4.2 m car; (1, 1): width 2.0 vs 0.9 > 2x
    assert ok.tolist() == [[True, False], [False, False], [False, False]]
    ok_no_size = node_compatibility(ga, gb, max_size_ratio=None)
    assert ok_no_size.tolist() == [[True, False], [False, True], [True, False]]
    no_labels = node_compatibility(build_graph(boxes_a), build_graph(boxes_b),
                                   max_size_ratio=None)
    assert no_labels.all()


def test_fewer_than_two_nodes_gives_no_hypothesis():
    one = build_graph(make_layout(1, 0))
    five = build_graph(make_layout(5, 1))
    empty = build_graph(np.zeros((0, 7)))
    for ga, gb in [(one, five), (five, one), (empty, five), (one, one), (empty, empty)]:
        ok = node_compatibility(ga, gb)
        assert hypotheses_of(ga, gb, ok, DISTANCE_ONLY) == []
        assert hypotheses_of(ga, gb, ok, MassConfig()) == []
    # two nodes a side but nothing allowed to match
    two_a = build_graph(make_layout(2, 2), labels=[1, 1])
    two_b = build_graph(make_layout(2, 3), labels=[2, 2])
    assert hypotheses_of(two_a, two_b, node_compatibility(two_a, two_b), DISTANCE_ONLY) == []


def test_two_common_nodes_found():
    pair = make_pair(2, 0, 0, 0.0, np.random.default_rng(8))
    ga, gb, ok = graphs(pair)
    hypotheses = hypotheses_of(ga, gb, ok, DISTANCE_ONLY)
    # two boxes and their distance: (0,0)(1,1) and (0,1)(1,0) are equally good
    assert hypotheses and hypotheses[0].size == 2
    assert as_set(pair.true_matches) in [as_set(h.matches) for h in hypotheses]


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"distance_tolerance_m": 0.0}, "distance_tolerance_m: expected a finite number > 0, got 0.0"),
        ({"heading_tolerance_deg": 90.0}, "heading_tolerance_deg: expected None or a finite number > 0 and < 90"),
        ({"max_anchors": 0}, "max_anchors: expected >= 1, got 0"),
        ({"max_hypotheses": 0}, "must be >= 1"),
    ],
)
def test_mass_config_rejects_bad_values(kwargs, match):
    with pytest.raises(ValueError, match=match):
        MassConfig(**kwargs)


def test_max_entries_keeps_the_best_ranked_first_anchors():
    pair = make_pair(20, 5, 5, 0.05, 3)
    ga, gb = build_graph(pair.ego_boxes), build_graph(pair.collab_boxes)
    ok = node_compatibility(ga, gb)
    full = search(ga, gb, ok, MassConfig()).candidates
    one = search(ga, gb, ok, MassConfig(max_entries=1)).candidates
    assert len(one.partner) == 1 < len(full.partner)
    np.testing.assert_array_equal(one.anchors_a[0], full.anchors_a[0])
    np.testing.assert_array_equal(one.partner[0], full.partner[0])
    with pytest.raises(ValueError, match="max_entries"):
        MassConfig(max_entries=0)


def test_search_memo_searches_each_pair_and_configuration_once(monkeypatch):
    """Within one alignment every (graph pair, allowed pairs, search configuration) is
    expanded once: a miss-rate level re-judges its level's search and its decoy's, which
    are taken from the memo, not searched again."""
    align_module = sys.modules["freealign.align"]
    expanded: list[tuple] = []
    ranked: list[tuple] = []
    mass_search, rank = align_module.mass_search, align_module.rank_hypotheses

    def counting_search(ga, gb, node_ok, cfg, ranking=None):
        expanded.append((id(ga), id(gb), id(node_ok), cfg))
        return mass_search(ga, gb, node_ok, cfg, ranking)

    def counting_rank(ga, gb, node_ok, cfg, *args, **kwargs):
        ranked.append((id(ga), id(gb), id(node_ok), cfg.mass_config()))
        return rank(ga, gb, node_ok, cfg, *args, **kwargs)

    monkeypatch.setattr(align_module, "mass_search", counting_search)
    monkeypatch.setattr(align_module, "rank_hypotheses", counting_rank)
    n_reused = 0
    for seed in range(12):
        pair = make_pair(5, 7, 7, 0.1, np.random.default_rng(300 + seed), extent_m=40.0,
                         max_translation_m=15.0, ego_noise_m=0.1)
        expanded.clear()
        ranked.clear()
        freealign.align(pair.ego_boxes, pair.collab_boxes)
        assert len(set(expanded)) == len(expanded)  # nothing expanded twice
        assert set(ranked) == set(expanded)  # every ranking had its expansion
        n_reused += len(ranked) - len(expanded)
    assert n_reused > 0  # the miss-rate levels ran, on their levels' expansions


def test_search_memo_tells_allowed_pairs_and_configurations_apart():
    pair = make_pair(8, 3, 3, 0.05, np.random.default_rng(5))
    ga, gb = build_graph(pair.ego_boxes), build_graph(pair.collab_boxes)
    node_ok = node_compatibility(ga, gb)
    memo = SearchMemo()
    cfg = MassConfig()
    first = memo.search(ga, gb, node_ok, cfg)
    assert memo.search(ga, gb, node_ok, MassConfig()) is first  # equal configurations share
    assert memo.ranking(ga, gb, cfg) is memo.ranking(ga, gb, MassConfig())
    # the ranking reads the tolerances and the descriptor's reach only
    assert memo.ranking(ga, gb, MassConfig(max_anchors=2)) is memo.ranking(ga, gb, cfg)
    assert memo.ranking(ga, gb, MassConfig(heading_tolerance_deg=None)) is not (
        memo.ranking(ga, gb, cfg))
    narrower = node_ok.copy()
    narrower[0] = False
    other = memo.search(ga, gb, narrower, cfg)
    assert other is not first and not (other.candidates.partner[:, 0] >= 0).any()
    wider = memo.search(ga, gb, node_ok, MassConfig(distance_tolerance_m=1.0))
    assert wider is not first
    np.testing.assert_array_equal(first.candidates.partner,
                                  search(ga, gb, node_ok, cfg).candidates.partner)
    # the per node-pair tables are the graph pair's, whatever the level
    level, other_level = freealign.AlignConfig(), freealign.AlignConfig(centre_noise_m=0.3)
    tables = memo.tables(ga, gb, node_ok, level)
    shared = memo.tables(ga, gb, node_ok, other_level)
    assert shared.noise_m == 0.3 and shared.size_diff is tables.size_diff
    fresh = PairTables(ga, gb, node_ok, gate_m=other_level.gate_m, noise_m=0.3,
                       heading_tolerance_deg=other_level.heading_tolerance_deg,
                       acceptance=other_level.acceptance)
    for name in ("pair_reliable", "yaw_diff", "size_diff"):
        np.testing.assert_array_equal(getattr(shared, name), getattr(fresh, name))
    decoy = memo.tables(ga, gb.mirror, node_ok, level)
    assert decoy.yaw_diff is not tables.yaw_diff
    with pytest.raises(ValueError, match="like"):
        PairTables(ga, gb.mirror, node_ok, gate_m=1.0, noise_m=0.1, heading_tolerance_deg=None,
                   acceptance=level.acceptance, like=tables)
