"""Noise self-calibration: the noise estimate from residuals, per pair and per link, and the
later searches at a wider heading model and at a higher noise level."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from freealign import AcceptanceConfig, AlignConfig, align
from freealign.align import accepting_level
from freealign.evaluation.planted import make_pair
from freealign.geometry import pose_error, transform_points
from freealign.noise import (
    MissRateEstimate,
    NoiseEstimate,
    miss_rate_level,
    noise_from_residuals,
)
from freealign.pose import kabsch_2d
from freealign.reasons import ReasonCode


def _residuals(sigma: float, k: int, rng: np.random.Generator) -> np.ndarray:
    """Residuals of a rigid fit of k matched centres whose two boxes both carry per-axis
    noise sigma."""
    truth = rng.uniform(-30.0, 30.0, size=(k, 2))
    a = truth + rng.normal(0.0, sigma, size=(k, 2))
    b = truth + rng.normal(0.0, sigma, size=(k, 2))
    T = kabsch_2d(b, a).transform
    return np.linalg.norm(transform_points(T, b) - a, axis=1)


@pytest.mark.parametrize("sigma", [0.05, 0.1, 0.3])
def test_many_residuals_recover_a_planted_noise_level(sigma):
    rng = np.random.default_rng(3)
    est = noise_from_residuals(_residuals(sigma, 4000, rng), prior_m=0.1)
    assert est == pytest.approx(sigma, rel=0.05)


def test_few_residuals_stay_near_the_prior_and_caps_hold():
    rng = np.random.default_rng(4)
    assert noise_from_residuals([], prior_m=0.1) == pytest.approx(0.1)
    few = noise_from_residuals(_residuals(0.4, 3, rng), prior_m=0.1, prior_weight=40.0)
    assert 0.1 < few < 0.25
    capped = noise_from_residuals([50.0] * 10, prior_m=0.1, cap_m=1.0)
    assert capped < 1.0
    with pytest.raises(ValueError, match="prior_m"):
        noise_from_residuals([0.1], prior_m=0.0)
    with pytest.raises(ValueError, match="residuals_m"):
        noise_from_residuals([np.nan], prior_m=0.1)


def test_link_estimate_accumulates_accepted_alignments():
    rng = np.random.default_rng(5)
    link = NoiseEstimate(prior_m=0.1)
    assert link.noise_m == pytest.approx(0.1)
    for _ in range(200):
        link.add(_residuals(0.25, 8, rng))
    assert link.noise_m == pytest.approx(0.25, rel=0.05)
    with pytest.raises(ValueError, match="prior_weight"):
        NoiseEstimate(prior_weight=-1.0)


def test_the_robust_link_estimate_ignores_a_few_wrong_associations():
    rng = np.random.default_rng(6)
    plain, robust = NoiseEstimate(prior_m=0.1), NoiseEstimate(prior_m=0.1)
    for _ in range(200):
        r = _residuals(0.2, 8, rng)
        r[0] = 1.5  # one wrong association per alignment
        plain.add(r)
        robust.add_robust(r)
    assert robust.noise_m == pytest.approx(0.2, rel=0.15)
    assert plain.noise_m > 0.3
    with pytest.raises(ValueError, match="residuals_m"):
        robust.add_robust([np.inf])


def test_a_noisy_detector_is_aligned_at_the_higher_level():
    """0.35 m of per-axis noise on both sides of 10 common objects: the 0.1 m level alone
    loses pairs that the second search, at 0.4 m, recovers; its residuals say about 0.35 m."""
    fixed_ok = calibrated_ok = 0
    for seed in range(12):
        pair = make_pair(10, 3, 3, 0.35, np.random.default_rng(100 + seed), ego_noise_m=0.35)
        fixed = align(pair.ego_boxes, pair.collab_boxes,
                      config=AlignConfig(max_centre_noise_m=None))
        res = align(pair.ego_boxes, pair.collab_boxes)
        assert fixed.noise_m == pytest.approx(0.1)
        fixed_ok += fixed.success and pose_error(fixed.transform, pair.T_ego_from_collab)[0] < 3
        calibrated_ok += res.success and pose_error(res.transform, pair.T_ego_from_collab)[0] < 3
        if res.success and res.noise_m == pytest.approx(0.4):
            assert res.evidence.noise_m == pytest.approx(0.4)
            assert 0.25 < res.noise_estimate_m < 0.5
    assert calibrated_ok >= 9 and calibrated_ok > fixed_ok


def test_a_clean_pair_answers_at_the_first_level(planted_pair):
    res = align(planted_pair.ego_boxes, planted_pair.collab_boxes)
    assert res.success and res.noise_m == pytest.approx(0.1)
    assert res.noise_estimate_m < 0.1  # noise-free: the residuals pull below the prior


def test_noise_levels_follow_the_config():
    assert [c.centre_noise_m for c in AlignConfig().levels()] == [0.1, 0.2, 0.4]
    assert [c.centre_noise_m for c in AlignConfig(noise_step=None).levels()] == [0.1, 0.4]
    assert [c.centre_noise_m for c in AlignConfig(calibrate_heading=True).levels()] == [
        0.1, 0.1, 0.2, 0.4]
    assert [c.centre_noise_m for c in AlignConfig(max_centre_noise_m=None).levels()] == [0.1]
    assert [c.centre_noise_m for c in AlignConfig(centre_noise_m=0.5).levels()] == [0.5]
    plain = AlignConfig(max_centre_noise_m=None)
    assert plain.levels() == (plain,)
    assert len(AlignConfig(calibrate_heading=True, heading_noise_factor=1.0).levels()) == 3
    with pytest.raises(ValueError, match="max_centre_noise_m"):
        AlignConfig(max_centre_noise_m=-1.0)
    with pytest.raises(ValueError, match="calibrate_heading"):
        AlignConfig(calibrate_heading=1)


def test_the_noise_ladder_steps_up_to_the_top_level():
    ladder = AlignConfig(noise_step=2.0).levels()
    assert [c.centre_noise_m for c in ladder] == pytest.approx([0.1, 0.2, 0.4])
    # a step less than sqrt(noise_step) below the top merges into it
    assert [c.centre_noise_m for c in AlignConfig(noise_step=3.0).levels()] == pytest.approx(
        [0.1, 0.4])
    assert [c.centre_noise_m for c in AlignConfig(noise_step=4.0).levels()] == pytest.approx(
        [0.1, 0.4])
    near = AlignConfig(noise_step=1.999999).levels()  # its second step lands on the top
    assert [c.centre_noise_m for c in near] == pytest.approx([0.1, 0.2, 0.4])
    assert near[2].acceptance.decoy_level == AlignConfig().acceptance.decoy_level
    assert [c.centre_noise_m for c in AlignConfig(centre_noise_m=0.05).levels()] == (
        pytest.approx([0.05, 0.1, 0.2, 0.4]))
    assert AlignConfig(noise_step=2.0, max_centre_noise_m=None).levels() == (
        AlignConfig(noise_step=2.0, max_centre_noise_m=None),)
    # the steps below the top widen the headings and share the decoy test's level; the top
    # level is the one without a ladder
    step, top = ladder[1], ladder[2]
    assert top == AlignConfig(noise_step=None).levels()[1]
    assert step.heading_tolerance_deg == top.heading_tolerance_deg
    assert step.acceptance.heading_sigma_deg == top.acceptance.heading_sigma_deg
    assert step.acceptance.decoy_level == pytest.approx(
        AlignConfig().acceptance.decoy_level * AlignConfig().noise_step_decoy_share)
    assert step.levels() == (step,)
    # the step's miss-rate level runs its decoy test at a share of the step's
    missing = step.at_miss_rate(0.4)
    assert missing.acceptance.decoy_level == pytest.approx(
        step.acceptance.decoy_level * step.miss_rate_decoy_share)
    shared = AlignConfig(noise_step=2.0, noise_step_decoy_share=1.0).levels()[1]
    assert shared.acceptance.decoy_level == AlignConfig().acceptance.decoy_level
    no_decoy = AlignConfig(noise_step=2.0, acceptance=AcceptanceConfig(decoy_level=None))
    assert [c.centre_noise_m for c in no_decoy.levels()] == pytest.approx([0.1, 0.2, 0.4])
    assert all(c.acceptance.decoy_level is None for c in no_decoy.levels())
    for bad in (1.0, 0.5, -2.0, float("nan")):
        with pytest.raises(ValueError, match="noise_step"):
            AlignConfig(noise_step=bad)
    with pytest.raises(ValueError, match="more than 8 levels"):
        AlignConfig(noise_step=1.001)  # 1,388 levels, each a full search of a rejected pair
    for bad in (0.0, 1.5):
        with pytest.raises(ValueError, match="noise_step_decoy_share"):
            AlignConfig(noise_step_decoy_share=bad)


def test_a_detector_between_the_levels_is_aligned_at_the_step():
    """0.25 m of per-axis noise on both sides of 5 common objects among 8 more per side: the
    ladder's 0.2 m step answers pairs that the 0.1 m level rejects and that the 0.4 m level
    weighs too loosely; its residuals say about the noise, and the level that accepted is
    found again (the temporal search judges other frames at it)."""
    cfg, without = AlignConfig(noise_step=2.0), AlignConfig(noise_step=None)
    plain_ok = ladder_ok = at_step = 0
    for seed in range(12):
        pair = make_pair(5, 8, 8, 0.25, np.random.default_rng(300 + seed), ego_noise_m=0.25)
        plain = align(pair.ego_boxes, pair.collab_boxes, config=without)
        res = align(pair.ego_boxes, pair.collab_boxes, config=cfg)
        plain_ok += plain.success and pose_error(plain.transform, pair.T_ego_from_collab)[0] < 1
        ok = res.success and pose_error(res.transform, pair.T_ego_from_collab)[0] < 1
        ladder_ok += ok
        if ok and res.noise_m == pytest.approx(0.2):
            at_step += 1
            assert 0.1 < res.noise_estimate_m < 0.4
            level = accepting_level(cfg, res)
            assert level.centre_noise_m == pytest.approx(0.2)
            assert level.acceptance.decoy_level < cfg.acceptance.decoy_level
    assert at_step >= 3 and ladder_ok > plain_ok


def test_the_later_levels_widen_the_heading_model():
    plain = AlignConfig(noise_step=None)
    first, noise = plain.levels()
    _, heading, noise_h = AlignConfig(noise_step=None, calibrate_heading=True).levels()
    assert first == plain and noise_h == noise
    for level in (heading, noise):
        assert level.heading_tolerance_deg == pytest.approx(24.0)
        assert level.acceptance.heading_sigma_deg == pytest.approx(6.0)
        assert level.acceptance.max_heading_residual_deg == pytest.approx(20.0)
        assert level.levels() == (level,)  # a derived level has no levels of its own
    wide = AlignConfig(heading_noise_factor=3.0).levels()[-1]
    assert wide.heading_tolerance_deg == pytest.approx(36.0)
    assert wide.acceptance.heading_sigma_deg == pytest.approx(9.0)
    assert wide.acceptance.max_heading_residual_deg == pytest.approx(30.0)
    assert AlignConfig(heading_noise_factor=5.0).levels()[-1].heading_tolerance_deg == 45.0
    assert heading.centre_noise_m == pytest.approx(0.1)
    assert noise.centre_noise_m == pytest.approx(0.4)
    distance_only = AlignConfig(heading_tolerance_deg=None, calibrate_heading=True,
                                noise_step=None).levels()
    assert len(distance_only) == 2 and distance_only[1].heading_tolerance_deg is None
    with pytest.raises(ValueError, match="heading_noise_factor"):
        AlignConfig(heading_noise_factor=0.5)


def test_noisy_headings_are_aligned_at_the_heading_level():
    """8 deg of heading noise on both sides of 10 common objects (0.05 m centre noise): the
    first level's 12 deg heading tolerance loses pairs that the heading level recovers at the
    same centre noise, and the result says which heading noise it weighed the evidence with."""
    fixed_ok = calibrated_ok = at_heading_level = 0
    for seed in range(12):
        rng = np.random.default_rng(200 + seed)
        pair = make_pair(10, 3, 3, 0.05, rng, ego_noise_m=0.05)
        ego, collab = pair.ego_boxes.copy(), pair.collab_boxes.copy()
        ego[:, 6] += np.radians(rng.normal(0.0, 8.0, len(ego)))
        collab[:, 6] += np.radians(rng.normal(0.0, 8.0, len(collab)))
        fixed = align(ego, collab, config=AlignConfig(max_centre_noise_m=None))
        res = align(ego, collab, config=AlignConfig(max_centre_noise_m=None,
                                                    calibrate_heading=True))
        fixed_ok += fixed.success and pose_error(fixed.transform, pair.T_ego_from_collab)[0] < 3
        if fixed.success:
            assert fixed.heading_noise_deg == pytest.approx(3.0)
        ok = res.success and pose_error(res.transform, pair.T_ego_from_collab)[0] < 3
        calibrated_ok += ok
        if ok and res.heading_noise_deg == pytest.approx(6.0):
            at_heading_level += 1
            assert res.noise_m == pytest.approx(0.1)
            assert res.to_dict()["heading_noise_deg"] == pytest.approx(6.0)
    assert calibrated_ok == 12 and fixed_ok <= 9 and at_heading_level >= 3


def test_the_miss_rate_estimate_moves_from_its_prior_to_the_counts():
    est = MissRateEstimate()
    assert est.rate == pytest.approx(0.135)
    est.add(100, 50)
    assert est.rate == pytest.approx((20 * 0.135 + 50) / 120)
    est.add(0, 0)
    assert est.rate == pytest.approx((20 * 0.135 + 50) / 120)
    for _ in range(100):
        est.add(10, 6)
    assert est.rate == pytest.approx((20 * 0.135 + 650) / 1120)
    for visible, missed in ((3, 4), (-1, 0), (2.0, 1), (True, 0)):
        with pytest.raises(ValueError, match="visible, missed"):
            est.add(visible, missed)
    for bad in (0.0, 1.0, -0.1):
        with pytest.raises(ValueError, match="prior_rate"):
            MissRateEstimate(prior_rate=bad)
    with pytest.raises(ValueError, match="prior_weight"):
        MissRateEstimate(prior_weight=0.0)


def test_a_detector_that_misses_much_is_aligned_at_its_miss_rate():
    """5 common objects and 7 more on each side, all within the 30 m visibility radius: each
    agent misses more than half of what the other sees. Weighed at V2X-Sim's miss rate
    (0.135) the right alignment's evidence goes to those boxes; the pair's own estimate of the
    rate recovers it, and the result says at which rate it answered."""
    fixed_ok = calibrated_ok = at_miss_level = 0
    for seed in range(12):
        pair = make_pair(5, 7, 7, 0.1, np.random.default_rng(300 + seed), extent_m=40.0,
                         max_translation_m=15.0, ego_noise_m=0.1)
        fixed = align(pair.ego_boxes, pair.collab_boxes, config=AlignConfig(max_miss_rate=None))
        res = align(pair.ego_boxes, pair.collab_boxes)
        assert fixed.miss_rate == pytest.approx(0.135)
        fixed_ok += fixed.success and pose_error(fixed.transform, pair.T_ego_from_collab)[0] < 3
        ok = res.success and pose_error(res.transform, pair.T_ego_from_collab)[0] < 3
        calibrated_ok += ok
        if ok and res.miss_rate > 0.135:
            at_miss_level += 1
            # the level is the first level's estimate (0.135 prior, 20 boxes) rounded down
            assert res.miss_rate == pytest.approx(miss_rate_level(
                fixed.miss_rate_estimate, 0.135, 0.5))
            assert res.to_dict()["miss_rate"] == pytest.approx(res.miss_rate)
            assert res.miss_rate_estimate > res.miss_rate  # the counts say more than 0.135
    assert calibrated_ok >= 8 and fixed_ok <= 4 and at_miss_level >= 6


def test_only_a_comparative_rejection_is_searched_at_the_miss_rate(monkeypatch):
    """A miss-rate level may turn ``ambiguous`` / ``like_decoy`` (how hypotheses compare), not
    a pair whose best hypothesis fails an absolute test at the prior rate, however many boxes
    it leaves unexplained; its decoy test runs at a third of the level."""
    align_module = sys.modules["freealign.align"]
    searched = []
    level_search = align_module._align_level

    def counting(ga, gb, node_ok, cfg, prior, memo):
        result = level_search(ga, gb, node_ok, cfg, prior, memo)
        searched.append((cfg.acceptance.miss_rate_true, result))
        return result

    monkeypatch.setattr(align_module, "_align_level", counting)
    turned = held = 0
    for seed in range(12):
        pair = make_pair(5, 7, 7, 0.1, np.random.default_rng(300 + seed), extent_m=40.0,
                         max_translation_m=15.0, ego_noise_m=0.1)
        for ego, collab in ((pair.ego_boxes, pair.collab_boxes),
                            (pair.ego_boxes[:6], pair.collab_boxes[-9:])):  # shares <= 1
            searched.clear()
            align(ego, collab)
            first_estimate = searched[0][1].miss_rate_estimate
            for k, (rate, result) in enumerate(searched):
                follows = k + 1 < len(searched) and searched[k + 1][0] > 0.135
                if rate > 0.135 or result.success:
                    continue
                asks = AlignConfig().at_miss_rate(first_estimate) is not None
                if result.reason_code in (ReasonCode.AMBIGUOUS, ReasonCode.LIKE_DECOY):
                    assert follows == asks
                    turned += follows
                else:
                    assert not follows
                    held += asks
    assert turned >= 6 and held >= 3
    level = AlignConfig().at_miss_rate(0.3)
    assert level.acceptance.decoy_level == pytest.approx(0.05)
    assert AlignConfig(acceptance=AcceptanceConfig(decoy_level=None)).at_miss_rate(
        0.3).acceptance.decoy_level is None
    for bad in (0.0, 1.5, True):
        with pytest.raises(ValueError, match="miss_rate_decoy_share"):
            AlignConfig(miss_rate_decoy_share=bad)


def test_miss_rate_levels_follow_the_config():
    cfg = AlignConfig()
    assert cfg.at_miss_rate(0.1) is None and cfg.at_miss_rate(float("nan")) is None
    assert cfg.at_miss_rate(0.14) is None  # rounds down to 0.1, under the prior
    assert cfg.at_miss_rate(0.18).acceptance.miss_rate_true == pytest.approx(0.15)
    level = cfg.at_miss_rate(0.33)
    assert level.acceptance.miss_rate_true == pytest.approx(0.3)
    assert level.max_miss_rate is None and level.at_miss_rate(0.45) is None
    assert cfg.at_miss_rate(0.34) is level  # one configuration per rate
    assert cfg.at_miss_rate(0.68).acceptance.miss_rate_true == pytest.approx(0.5)
    assert AlignConfig(max_miss_rate=None).at_miss_rate(0.4) is None
    assert miss_rate_level(0.18, 0.135, 0.5) == pytest.approx(0.15)
    assert miss_rate_level(0.12, 0.135, 0.5) == pytest.approx(0.135)
    assert AlignConfig(max_miss_rate=0.1).at_miss_rate(0.4) is None  # not above 0.135
    high = AlignConfig(acceptance=AcceptanceConfig(miss_rate_true=0.6))  # above the default max
    assert high.at_miss_rate(0.65) is None
    for bad in (0.0, 0.69, True, "0.3"):
        with pytest.raises(ValueError, match="max_miss_rate"):
            AlignConfig(max_miss_rate=bad)
