"""Batched forms must agree with their one-at-a-time and reference forms."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from freealign import AcceptanceConfig, AlignConfig, MassConfig, align
from freealign.evaluation.planted import make_pair
from freealign.geometry import pose_error
from freealign.graph import build_graph
from freealign.mass import EdgeTests, node_compatibility, search
from freealign.pose import kabsch_2d
from freealign.scoring import PairTables, matches_from_partner, partner_from_matches


def _tables(pair, cfg=None):
    cfg = AlignConfig() if cfg is None else cfg
    ga, gb = build_graph(pair.ego_boxes), build_graph(pair.collab_boxes)
    ok = node_compatibility(ga, gb)
    return ga, gb, ok, PairTables(ga, gb, ok, gate_m=cfg.gate_m, noise_m=cfg.centre_noise_m,
                                  heading_tolerance_deg=cfg.heading_tolerance_deg,
                                  acceptance=cfg.acceptance)


@pytest.mark.parametrize("seed", range(5))
def test_batched_transforms_equal_kabsch_per_row(seed):
    pair = make_pair(10, 3, 3, 0.1, seed)
    ga, gb, ok, tables = _tables(pair)
    cands = search(ga, gb, ok, AlignConfig().mass_config()).candidates
    Ts = tables.transforms(cands.partner)
    for k in range(0, len(cands.partner), 7):
        m = matches_from_partner(cands.partner[k])
        if len(m) < 2:
            np.testing.assert_allclose(Ts[k], np.eye(3))
            continue
        ref = kabsch_2d(gb.centres[m[:, 1]], ga.centres[m[:, 0]]).transform
        np.testing.assert_allclose(Ts[k], ref, atol=1e-9)


@pytest.mark.parametrize("seed", range(5))
def test_batch_of_many_equals_batches_of_one(seed):
    pair = make_pair(8, 4, 4, 0.1, seed)
    ga, gb, ok, tables = _tables(pair)
    cands = search(ga, gb, ok, AlignConfig().mass_config()).candidates
    Ts = tables.transforms(cands.partner)
    partners = tables.associate(Ts)
    llr = tables.log_likelihood_ratio(Ts, partners)
    for k in range(len(Ts)):
        one = tables.associate(Ts[k:k + 1])
        np.testing.assert_array_equal(one[0], partners[k])
        assert tables.log_likelihood_ratio(Ts[k:k + 1], one)[0] == pytest.approx(llr[k])


def test_true_alignment_has_more_evidence_than_a_wrong_one():
    pair = make_pair(10, 3, 3, 0.05, 3)
    _, _, _, tables = _tables(pair)
    T_true = pair.T_ego_from_collab[None]
    true = tables.log_likelihood_ratio(T_true, tables.associate(T_true))[0]
    wrong = T_true.copy()
    wrong[0, 0, 2] += 7.0
    bad = tables.log_likelihood_ratio(wrong, tables.associate(wrong))[0]
    assert true > 10 * 7.0 * 0.5
    assert true > bad + 20.0


def test_unexplained_boxes_lower_the_evidence():
    """Unmatching a pair near both agents makes both of its boxes unexplained: two more misses,
    so it costs its match evidence plus two miss penalties."""
    pair = make_pair(6, 0, 0, 0.0, 4, extent_m=20.0, max_translation_m=5.0)

    def loss(acceptance):
        _, _, _, tables = _tables(pair, AlignConfig(acceptance=acceptance))
        T = pair.T_ego_from_collab[None]
        full = tables.associate(T)
        dropped = full.copy()
        dropped[0, np.flatnonzero(full[0] >= 0)[0]] = -1
        assert tables.n_unexplained(T, dropped)[0] == tables.n_unexplained(T, full)[0] + 2
        return (tables.log_likelihood_ratio(T, full) - tables.log_likelihood_ratio(T, dropped))[0]

    default = AcceptanceConfig()
    no_penalty = AcceptanceConfig(miss_rate_true=0.6899, miss_rate_chance=0.69)
    miss = np.log(default.miss_rate_true / default.miss_rate_chance)
    assert loss(default) > 0
    assert loss(default) == pytest.approx(loss(no_penalty) - 2 * miss, abs=1e-3)


def test_partner_and_matches_round_trip():
    matches = np.array([[0, 3], [2, 1], [5, 0]])
    partner = partner_from_matches(matches, 7)
    assert partner.shape == (1, 7)
    np.testing.assert_array_equal(matches_from_partner(partner[0]), matches)


@pytest.mark.parametrize("seed", range(4))
def test_compat_table_equals_on_the_fly_batches(seed):
    """Small graphs read a precomputed table; it must hold exactly what a batch computes."""
    pair = make_pair(9, 3, 2, 0.1, seed)
    ga, gb = build_graph(pair.ego_boxes), build_graph(pair.collab_boxes)
    ok = node_compatibility(ga, gb)
    with_table = EdgeTests(ga, gb, ok, MassConfig())
    without = EdgeTests(ga, gb, ok, MassConfig(expansion_budget=1))
    ia = np.array([0, 3, 5, 8])
    ib = np.array([1, 0, 4, 2])
    a_ok, a_diff = with_table.compat(ia, ib)
    b_ok, b_diff = without.compat(ia, ib)
    assert with_table.table is not None and without.table is None  # built on the first call
    np.testing.assert_array_equal(a_ok, b_ok)
    np.testing.assert_array_equal(a_diff, b_diff)


@pytest.mark.parametrize("seed", range(6))
def test_candidates_unique_matches_numpy_unique(seed):
    pair = make_pair(7, 5, 5, 0.2, seed)
    ga, gb = build_graph(pair.ego_boxes), build_graph(pair.collab_boxes)
    cands = search(ga, gb, node_compatibility(ga, gb), MassConfig()).candidates
    uniq = cands.unique()
    np.testing.assert_array_equal(np.unique(uniq.partner, axis=0),
                                  np.unique(cands.partner, axis=0))
    assert len(uniq.partner) == len(np.unique(cands.partner, axis=0))


def test_large_graph_path_aligns_like_the_small_one():
    """Forcing the budgeted (no table) path must still recover a planted pose."""
    pair = make_pair(14, 4, 4, 0.05, 11)
    small_budget = AlignConfig(mass=dataclasses.replace(MassConfig(), expansion_budget=2000))
    for cfg in (AlignConfig(), small_budget):
        res = align(pair.ego_boxes, pair.collab_boxes, config=cfg)
        assert res.success, res.reason
        dt, dr = pose_error(res.transform, pair.T_ego_from_collab)
        assert dt < 0.2 and dr < 0.5


def test_visibility_settings_are_validated():
    with pytest.raises(ValueError, match="miss_rate"):
        AcceptanceConfig(miss_rate_true=0.8, miss_rate_chance=0.5)
    with pytest.raises(ValueError, match="visibility_radius_m"):
        AcceptanceConfig(visibility_radius_m=0.0)
