"""The decoy test of the acceptance (freealign.acceptance): a mirrored collaborator view as
the pair's own null, on planted layouts."""

from __future__ import annotations

import numpy as np
import pytest

from freealign import AcceptanceConfig, AlignConfig, align
from freealign.acceptance import Evidence, decoy_lead_threshold, decoy_p_value, judge
from freealign.align import decoy_evidence, mirrored
from freealign.evaluation.planted import make_pair, random_se2
from freealign.geometry import se2_inverse, transform_boxes
from freealign.graph import build_graph

NO_DECOY = AlignConfig(acceptance=AcceptanceConfig(decoy_level=None))


def parking_lot(rng: np.random.Generator, n_rows: int = 30, n_cols: int = 6) -> np.ndarray:
    """A large lot: rows of cars about 3 m apart, aisles about 7 m apart, 70 % occupied,
    sizes varied, headings along the bays either way round."""
    step_x, step_y = rng.uniform(2.6, 3.2), rng.uniform(6.0, 8.0)
    xs, ys = np.meshgrid(np.arange(n_rows) * step_x, np.arange(n_cols) * step_y, indexing="ij")
    boxes = np.zeros((n_rows * n_cols, 7))
    boxes[:, 0], boxes[:, 1] = xs.ravel(), ys.ravel()
    boxes[:, 3] = rng.uniform(3.8, 5.2, len(boxes))
    boxes[:, 4] = rng.uniform(1.7, 2.1, len(boxes))
    boxes[:, 5] = 1.6
    boxes[:, 2] = 0.8
    boxes[:, 6] = np.pi / 2 + rng.choice([0.0, np.pi], len(boxes))
    boxes[:, :2] += rng.normal(0.0, 0.15, size=(len(boxes), 2))
    return boxes[rng.random(len(boxes)) < 0.7]


def disjoint_views(seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Two agents in one parking lot, seeing parts 5 m apart: no object in common."""
    rng = np.random.default_rng(seed)
    world = parking_lot(rng)
    ego = world[world[:, 0] < 40.0]
    collab = transform_boxes(se2_inverse(random_se2(rng, 30.0)), world[world[:, 0] > 45.0])
    return ego, collab


def test_mirror_keeps_distances_and_flips_handedness():
    boxes = np.array([[0, 0, 0, 4.5, 1.9, 1.6, 0.3], [10, 0, 0, 4.5, 1.9, 1.6, 1.0],
                      [0, 5, 0, 4.5, 1.9, 1.6, -2.0]])
    g = build_graph(boxes)
    m = mirrored(g)
    np.testing.assert_allclose(m.distance, g.distance, atol=1e-6)
    np.testing.assert_allclose(m.boxes[:, 1], -boxes[:, 1])
    np.testing.assert_allclose(m.boxes[:, 6], -boxes[:, 6])

    def turn(c):  # sign of the triangle's orientation: no rotation changes it
        return np.sign(np.cross(c[1] - c[0], c[2] - c[0]))

    assert turn(m.centres) == -turn(g.centres)


def test_repetitive_layouts_pass_at_most_the_stated_level():
    """Disjoint views of one parking lot offer coincidences the other tests accept; the decoy
    test passes at most ``decoy_level`` of them (binomial slack for 60 pairs)."""
    level = AcceptanceConfig().decoy_level
    without = with_decoy = 0
    for seed in range(60):
        ego, collab = disjoint_views(seed)
        without += align(ego, collab, config=NO_DECOY).success
        with_decoy += align(ego, collab).success
    assert without >= 20  # the layouts do fool the other tests
    assert with_decoy <= level * 60
    assert with_decoy * 3 <= without


@pytest.mark.parametrize("seed", range(5))
def test_true_pairs_lead_their_decoy(seed):
    pair = make_pair(10, 4, 4, 0.1, seed)
    res = align(pair.ego_boxes, pair.collab_boxes)
    assert res.success, res.reason
    ev = res.evidence
    lead = ev.log_likelihood_ratio - max(ev.decoy_log_likelihood_ratio, 0.0)
    assert lead >= decoy_lead_threshold(AcceptanceConfig()) * max(ev.decoy_scale_nats, 1.0)
    best, _ = decoy_evidence(build_graph(pair.ego_boxes), build_graph(pair.collab_boxes),
                             AlignConfig())
    assert best == pytest.approx(ev.decoy_log_likelihood_ratio)
    assert best < ev.log_likelihood_ratio


def test_decoy_level_is_validated_and_off_switch():
    assert decoy_lead_threshold(AcceptanceConfig(decoy_level=0.25)) == pytest.approx(np.log(3))
    assert decoy_lead_threshold(AcceptanceConfig(decoy_level=None)) == np.inf
    for bad in (0.0, 0.5, 1.0, True):
        with pytest.raises(ValueError, match="decoy_level"):
            AcceptanceConfig(decoy_level=bad)
    with pytest.raises(ValueError, match="decoy_pool"):
        AcceptanceConfig(decoy_pool=2)
    pair = make_pair(8, 2, 2, 0.1, 3)
    off = align(pair.ego_boxes, pair.collab_boxes, config=NO_DECOY)
    assert off.success and np.isnan(off.evidence.decoy_log_likelihood_ratio)


def _evidence(llr: float, decoy: float, scale: float) -> Evidence:
    return Evidence(n_matches=5, rmse_m=0.1, heading_residual_deg=1.0, n_unexplained=0,
                    log_likelihood_ratio=llr, margin=20.0, noise_m=0.1,
                    decoy_log_likelihood_ratio=decoy, decoy_scale_nats=scale)


def test_decoy_p_value_is_the_logistic_tail_and_decides_the_test():
    cfg = AcceptanceConfig()
    # lead 30 - 24 = 6 nats over a 2-nat tail: p = 1 / (1 + e^3)
    assert decoy_p_value(_evidence(30.0, 24.0, 2.0), cfg) == pytest.approx(1 / (1 + np.exp(3)))
    # a negative decoy counts as 0; a scale below the floor is raised to it (1 nat)
    assert decoy_p_value(_evidence(2.0, -5.0, 0.2), cfg) == pytest.approx(1 / (1 + np.exp(2)))
    # too few decoy candidates to measure a scale: the floor stands in (it used to skip the test)
    assert decoy_p_value(_evidence(20.0, 19.5, np.nan), cfg) == pytest.approx(
        1 / (1 + np.exp(0.5)))
    assert judge(_evidence(20.0, 19.5, np.nan), cfg).startswith("like_decoy")
    assert np.isnan(decoy_p_value(_evidence(20.0, np.nan, np.nan), cfg))
    assert judge(_evidence(20.0, np.nan, np.nan), cfg) == "ok"
    for llr in np.linspace(18.0, 30.0, 49):
        e = _evidence(float(llr), 20.0, 1.5)
        passes = decoy_p_value(e, cfg) <= cfg.decoy_level
        assert (judge(e, cfg) == "ok") == passes
        lead = llr - 20.0
        assert passes == (lead >= decoy_lead_threshold(cfg) * 1.5 - 1e-12)
