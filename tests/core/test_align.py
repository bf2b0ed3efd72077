"""The public aligner (freealign.align): planted truth, SE(2) / permutation / yaw-flip
invariance, missing boxes and false positives, safety (unrelated layouts, mirror images, too
few boxes), labels, input validation, robust fit methods and the result type."""

from __future__ import annotations

import dataclasses
import re

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from freealign import AcceptanceConfig, AlignConfig, AlignResult, MassConfig, align
from freealign.acceptance import Evidence
from freealign.evaluation.planted import ScenePair, make_layout, make_pair, random_se2
from freealign.geometry import se2_inverse, se2_matrix, transform_boxes, wrap_angle

# Tolerances of this module, in one place (docs/design.md section 4); loosen only with a reason.
MAX_TRANSLATION_ERROR_M = 0.3
"""Planted pairs with <= 0.1 m centre noise over 12+ common objects: the fit averages it out."""
MAX_ROTATION_ERROR_DEG = 0.5
MAX_MATCH_DISAGREEMENTS = 1
"""Under noise one borderline pair may be dropped or re-associated; none when noise-free."""
EQUIVARIANCE_ATOL = 1e-6
"""Same matches, so the same fit up to float64 rounding on coordinates of a few hundred m."""
CONSISTENT_MATCH_M = 1.0
"""A match is geometrically consistent when the transform puts its centres this close (the
``n_common`` radius of docs/design.md section 5)."""
FALSE_ACCEPT_M = 3.0
"""docs/design.md section 5: accepted with a translation error above this is a false accept."""

PROPERTY = settings(max_examples=25, deadline=None)
seeds = st.integers(0, 2**32 - 1)
poses = st.builds(
    lambda x, y, yaw: se2_matrix(x, y, yaw),
    st.floats(-100.0, 100.0), st.floats(-100.0, 100.0), st.floats(-np.pi, np.pi),
)


# --------------------------------------------------------------------------- helpers


def yaw_of(T) -> float:
    return float(np.arctan2(T[1, 0], T[0, 0]))


def translation_error_m(T, T_true) -> float:
    return float(np.linalg.norm(np.asarray(T)[:2, 2] - np.asarray(T_true)[:2, 2]))


def rotation_error_deg(T, T_true) -> float:
    return abs(float(np.degrees(wrap_angle(yaw_of(T) - yaw_of(T_true)))))


def as_set(matches) -> set[tuple[int, int]]:
    return {(int(u), int(v)) for u, v in np.asarray(matches).reshape(-1, 2)}


def disagreements(found, planted) -> int:
    """Planted pairs missed or pairs found that were not planted, whichever is more (one wrong
    pair counts once)."""
    a, b = as_set(found), as_set(planted)
    return max(len(a - b), len(b - a))


def planted_pair(seed: int, *, noise_m: float | None = None, n_common: tuple[int, int] = (12, 21),
                 max_translation_m: float = 100.0) -> ScenePair:
    """12-20 common car-like boxes in a 60 m square, 0-7 ego-only and 0-7 collaborator-only,
    centre noise in [0.05, 0.1] m unless given, any rotation, translation up to 100 m."""
    rng = np.random.default_rng(seed)
    n = int(rng.integers(*n_common))
    n_ego_only, n_collab_only = (int(k) for k in rng.integers(0, 8, size=2))
    noise = float(rng.uniform(0.05, 0.1)) if noise_m is None else noise_m
    T = random_se2(rng, max_translation_m)
    return make_pair(n, n_ego_only, n_collab_only, noise, rng, T_ego_from_collab=T)


def assert_recovers(result: AlignResult, pair: ScenePair, *, exact: bool = False,
                    label: str = "") -> None:
    t_err = translation_error_m(result.transform, pair.T_ego_from_collab)
    r_err = rotation_error_deg(result.transform, pair.T_ego_from_collab)
    wrong = disagreements(result.matches, pair.true_matches)
    msg = (f"{label}: success={result.success} reason={result.reason!r} "
           f"translation error {t_err:.3f} m, rotation error {r_err:.3f} deg, "
           f"{wrong} match disagreements ({result.n_matches} found, "
           f"{len(pair.true_matches)} planted)")
    assert result.success, msg
    assert result.reason == "ok", msg
    assert t_err < MAX_TRANSLATION_ERROR_M, msg
    assert r_err < MAX_ROTATION_ERROR_DEG, msg
    assert wrong <= (0 if exact else MAX_MATCH_DISAGREEMENTS), msg


def assert_rejected(result: AlignResult, label: str = "") -> None:
    msg = f"{label}: accepted with reason {result.reason!r}, {result.n_matches} matches"
    assert not result.success, msg
    assert result.reason != "ok", msg
    assert np.array_equal(result.transform, np.eye(3)), msg


def matched_residuals_m(result: AlignResult, ego, collab, T) -> np.ndarray:
    """Centre distance (m) of every matched pair under T."""
    u, v = result.matches[:, 0], result.matches[:, 1]
    moved = collab[v, :2] @ np.asarray(T)[:2, :2].T + np.asarray(T)[:2, 2]
    return np.linalg.norm(ego[u, :2] - moved, axis=1)


def random_car_boxes(n: int, rng: np.random.Generator, extent_m: float = 60.0) -> np.ndarray:
    """``n`` car-like boxes anywhere in the square (no separation: false positives may sit on
    top of real objects)."""
    return make_layout(n, rng, extent_m, min_separation_m=0.0)


def mirrored(boxes: np.ndarray) -> np.ndarray:
    """The reflection y -> -y (yaw -> -yaw): no rigid motion produces it."""
    out = boxes.copy()
    out[:, 1] = -out[:, 1]
    out[:, 6] = wrap_angle(-out[:, 6])
    return out


# --------------------------------------------------------------------------- 1. planted truth


@pytest.mark.parametrize("seed", range(20))
def test_recovers_planted_transform_and_correspondences(seed):
    pair = planted_pair(seed)
    result = align(pair.ego_boxes, pair.collab_boxes)
    assert_recovers(result, pair, label=f"seed {seed}")


def seen_twice(boxes: np.ndarray, rng: np.random.Generator, share: float, jitter_m: float
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``boxes`` (scored 0.9) with a copy of a ``share`` of them appended, each ``jitter_m``
    (per axis, m) off and less confident (0.5): a detector that reports those objects twice.
    Returns the boxes, their scores and the rows copied."""
    copied = np.flatnonzero(rng.random(len(boxes)) < share)
    copies = boxes[copied].copy()
    copies[:, :2] += rng.normal(0.0, jitter_m, (len(copied), 2))
    scores = np.r_[np.full(len(boxes), 0.9), np.full(len(copied), 0.5)]
    return np.vstack([boxes, copies]), scores, copied


@pytest.mark.parametrize("seed", range(6))
def test_boxes_seen_twice_count_once(seed):
    """Copies of half the boxes on both sides, 0.1 m off: the copies are left out, so the
    alignment is the one without them (same matches, transform and evidence), its matches name
    the rows given; searched with every copy, the copies count as boxes the other agent should
    have seen, against the right alignment."""
    pair = planted_pair(2000 + seed)
    rng = np.random.default_rng(seed)
    ego, ego_scores, _ = seen_twice(pair.ego_boxes, rng, 0.5, 0.1)
    collab, collab_scores, _ = seen_twice(pair.collab_boxes, rng, 0.5, 0.1)
    plain = align(pair.ego_boxes, pair.collab_boxes, ego_scores=np.full(len(pair.ego_boxes), 0.9),
                  collab_scores=np.full(len(pair.collab_boxes), 0.9))
    twice = align(ego, collab, ego_scores=ego_scores, collab_scores=collab_scores)
    assert_recovers(twice, pair, label=f"seed {2000 + seed}")
    assert as_set(twice.matches) == as_set(plain.matches)
    assert np.array_equal(twice.transform, plain.transform)
    assert twice.evidence == plain.evidence
    every = align(ego, collab, ego_scores=ego_scores, collab_scores=collab_scores,
                  config=AlignConfig(duplicate_fraction=None))
    assert every.evidence.n_unexplained > twice.evidence.n_unexplained
    assert every.evidence.log_likelihood_ratio < twice.evidence.log_likelihood_ratio


def test_the_more_confident_copy_is_kept_and_matched():
    """On either side, the copy of a matched box is the more confident: it is matched in its
    place, named by its row."""
    pair = planted_pair(2100, noise_m=0.0)
    (u, v), *_ = pair.true_matches
    n, m = len(pair.ego_boxes), len(pair.collab_boxes)
    ego = np.vstack([pair.ego_boxes, pair.ego_boxes[[u]]])
    collab = np.vstack([pair.collab_boxes, pair.collab_boxes[[v]]])
    ego[-1, 0] += 0.05
    collab[-1, 1] += 0.05
    res = align(ego, collab, ego_scores=np.r_[np.full(n, 0.5), 0.9],
                collab_scores=np.r_[np.full(m, 0.5), 0.9])
    assert_recovers(res, pair)
    pairs = set(map(tuple, res.matches.tolist()))
    assert (n, m) in pairs, sorted(pairs)
    assert u not in res.matches[:, 0] and v not in res.matches[:, 1]


@pytest.mark.parametrize("seed", range(4))
def test_boxes_given_width_first_are_the_same_footprints(seed):
    """A collaborator whose detector gives half its boxes width first (l and w swapped, the
    yaw a quarter turn on): the same alignment as with the boxes length first."""
    pair = planted_pair(2200 + seed)
    rng = np.random.default_rng(seed)
    turned = pair.collab_boxes.copy()
    k = rng.random(len(turned)) < 0.5
    turned[k, 3], turned[k, 4] = pair.collab_boxes[k, 4], pair.collab_boxes[k, 3]
    turned[k, 6] += np.pi / 2
    plain = align(pair.ego_boxes, pair.collab_boxes)
    res = align(pair.ego_boxes, turned)
    assert_recovers(res, pair, label=f"seed {2200 + seed}")
    assert as_set(res.matches) == as_set(plain.matches)
    np.testing.assert_allclose(res.transform, plain.transform, atol=1e-9)


def test_too_few_objects_says_boxes_seen_twice_count_once():
    boxes = np.tile([0.0, 0.0, 0.0, 4.5, 1.9, 1.5, 0.0], (4, 1))
    boxes[:, 0] = [0.0, 0.2, 10.0, 20.0]
    res = align(boxes[:3], boxes)
    assert res.reason == ("too_few_boxes: ego has 2 objects (boxes seen twice count once), "
                          "collaborator 3 objects (boxes seen twice count once); need at least 3 "
                          "each")
    assert align(boxes[[0, 2]], boxes).reason.startswith("too_few_boxes: ego has 2, collaborator 3")


@pytest.mark.parametrize("seed", range(10))
def test_noise_free_planted_pair_is_recovered_exactly(seed):
    pair = planted_pair(1000 + seed, noise_m=0.0)
    result = align(pair.ego_boxes, pair.collab_boxes)
    assert_recovers(result, pair, exact=True, label=f"seed {1000 + seed}")
    assert as_set(result.matches) == as_set(pair.true_matches)
    assert np.allclose(result.transform, pair.T_ego_from_collab, atol=1e-6)
    assert result.evidence is not None and result.evidence.rmse_m < 1e-6


def test_small_overlap_with_few_common_objects_is_recovered():
    """5 common objects among 15 per side: well above the 3-object minimum, far below 12."""
    pair = make_pair(5, 10, 10, 0.05, 7, T_ego_from_collab=random_se2(8, 100.0))
    result = align(pair.ego_boxes, pair.collab_boxes)
    assert_recovers(result, pair, label="5 common")


@pytest.mark.parametrize("seed", range(10))
def test_heading_noise_of_a_few_degrees_is_tolerated(seed):
    """Detected yaw is noisy too: 2 deg per box on both sides (the planted pairs have none)."""
    pair = planted_pair(1500 + seed)
    rng = np.random.default_rng([1500 + seed, 1])
    ego, collab = pair.ego_boxes.copy(), pair.collab_boxes.copy()
    ego[:, 6] += np.radians(rng.normal(0.0, 2.0, size=len(ego)))
    collab[:, 6] += np.radians(rng.normal(0.0, 2.0, size=len(collab)))
    result = align(ego, collab)
    assert_recovers(result, pair, label=f"seed {1500 + seed}, 2 deg heading noise")


# --------------------------------------------------------------------------- 2. properties


def small_pair(seed: int) -> ScenePair:
    """A cheap planted pair for property tests: 12-15 common, 0-3 outliers a side, 0.05 m."""
    return planted_pair(seed, noise_m=0.05, n_common=(12, 16))


@PROPERTY
@given(seeds, poses)
def test_moving_the_ego_frame_composes_the_transform(seed, G):
    pair = small_pair(seed)
    base = align(pair.ego_boxes, pair.collab_boxes)
    moved = align(transform_boxes(G, pair.ego_boxes), pair.collab_boxes)
    assert base.success and moved.success, (base.reason, moved.reason)
    assert as_set(moved.matches) == as_set(base.matches)
    assert np.allclose(moved.transform, G @ base.transform, atol=EQUIVARIANCE_ATOL)


@PROPERTY
@given(seeds, poses)
def test_moving_the_collaborator_frame_composes_the_transform(seed, G):
    pair = small_pair(seed)
    base = align(pair.ego_boxes, pair.collab_boxes)
    moved = align(pair.ego_boxes, transform_boxes(G, pair.collab_boxes))
    assert base.success and moved.success, (base.reason, moved.reason)
    assert as_set(moved.matches) == as_set(base.matches)
    assert np.allclose(moved.transform, base.transform @ se2_inverse(G), atol=EQUIVARIANCE_ATOL)


@PROPERTY
@given(seeds, poses, poses)
def test_moving_both_frames_keeps_the_correspondences(seed, G_ego, G_collab):
    pair = small_pair(seed)
    base = align(pair.ego_boxes, pair.collab_boxes)
    moved = align(transform_boxes(G_ego, pair.ego_boxes),
                  transform_boxes(G_collab, pair.collab_boxes))
    assert base.success and moved.success, (base.reason, moved.reason)
    assert as_set(moved.matches) == as_set(base.matches)
    expected = G_ego @ base.transform @ se2_inverse(G_collab)
    assert np.allclose(moved.transform, expected, atol=EQUIVARIANCE_ATOL)


@PROPERTY
@given(seeds, seeds, st.sampled_from(["ego", "collab", "both"]))
def test_permuting_the_inputs_permutes_the_matches(seed, perm_seed, side):
    pair = small_pair(seed)
    rng = np.random.default_rng(perm_seed)
    ego_perm = rng.permutation(len(pair.ego_boxes)) if side != "collab" else \
        np.arange(len(pair.ego_boxes))
    collab_perm = rng.permutation(len(pair.collab_boxes)) if side != "ego" else \
        np.arange(len(pair.collab_boxes))
    base = align(pair.ego_boxes, pair.collab_boxes)
    permuted = align(pair.ego_boxes[ego_perm], pair.collab_boxes[collab_perm])
    assert base.success and permuted.success, (base.reason, permuted.reason)
    # new position p holds old box perm[p], so old index i sits at argsort(perm)[i]
    ego_pos, collab_pos = np.argsort(ego_perm), np.argsort(collab_perm)
    expected = {(int(ego_pos[u]), int(collab_pos[v])) for u, v in base.matches}
    assert as_set(permuted.matches) == expected
    assert np.allclose(permuted.transform, base.transform, atol=EQUIVARIANCE_ATOL)


@PROPERTY
@given(seeds, seeds)
def test_flipping_yaw_by_pi_changes_nothing(seed, flip_seed):
    pair = small_pair(seed)
    rng = np.random.default_rng(flip_seed)
    ego, collab = pair.ego_boxes.copy(), pair.collab_boxes.copy()
    ego[rng.random(len(ego)) < 0.5, 6] += np.pi
    collab[rng.random(len(collab)) < 0.5, 6] -= np.pi
    base = align(pair.ego_boxes, pair.collab_boxes)
    flipped = align(ego, collab)
    assert base.success and flipped.success, (base.reason, flipped.reason)
    assert as_set(flipped.matches) == as_set(base.matches)
    assert np.allclose(flipped.transform, base.transform, atol=EQUIVARIANCE_ATOL)
    assert flipped.score == pytest.approx(base.score, rel=1e-4, abs=1e-6)


# --------------------------------------------------------------------------- 3. missing / FP


def degrade(pair: ScenePair, side: str, rng: np.random.Generator, *,
            missing_fraction: float = 0.3, n_false: int = 10) -> ScenePair:
    """Remove ``missing_fraction`` of the common boxes from ``side`` and add ``n_false``
    random false positives to it; re-index the planted matches."""
    n_common = len(pair.true_matches)
    drop = rng.permutation(n_common)[:round(missing_fraction * n_common)]
    col = 0 if side == "ego" else 1
    boxes = pair.ego_boxes if side == "ego" else pair.collab_boxes
    keep = np.ones(len(boxes), dtype=bool)
    keep[pair.true_matches[drop, col]] = False
    new_index = np.cumsum(keep) - 1
    kept = np.delete(pair.true_matches, drop, axis=0)
    kept[:, col] = new_index[kept[:, col]]
    false = random_car_boxes(n_false, rng)
    if side == "collab":  # put the false positives in the collaborator's frame
        false = transform_boxes(se2_inverse(pair.T_ego_from_collab), false)
    boxes = np.concatenate([boxes[keep], false])
    if side == "ego":
        return ScenePair(boxes, pair.collab_boxes, pair.T_ego_from_collab, kept)
    return ScenePair(pair.ego_boxes, boxes, pair.T_ego_from_collab, kept)


@pytest.mark.parametrize("side", ["ego", "collab"])
@pytest.mark.parametrize("seed", range(10))
def test_missing_boxes_and_false_positives(seed, side):
    rng = np.random.default_rng([500 + seed, 1])  # a stream independent of the scene's
    pair = degrade(planted_pair(500 + seed), side, rng)
    result = align(pair.ego_boxes, pair.collab_boxes)
    label = f"seed {500 + seed}, {side}"
    t_err = translation_error_m(result.transform, pair.T_ego_from_collab)
    r_err = rotation_error_deg(result.transform, pair.T_ego_from_collab)
    assert result.success, f"{label}: {result.reason}"
    assert t_err < MAX_TRANSLATION_ERROR_M, f"{label}: {t_err:.3f} m"
    assert r_err < MAX_ROTATION_ERROR_DEG, f"{label}: {r_err:.3f} deg"
    # a false positive may land on a real object and take its place; the rest must match
    found, planted = as_set(result.matches), as_set(pair.true_matches)
    assert len(found & planted) >= len(planted) - 2, label
    assert len(found - planted) <= 2, label


# --------------------------------------------------------------------------- 4. safety


@pytest.mark.parametrize("seed", range(30))
def test_unrelated_layouts_are_rejected(seed):
    rng = np.random.default_rng(2000 + seed)
    n, m = (int(k) for k in rng.integers(5, 31, size=2))
    ego = make_layout(n, rng)
    collab = make_layout(m, rng)
    result = align(ego, collab)
    assert_rejected(result, f"seed {2000 + seed} ({n} vs {m} boxes)")


@pytest.mark.parametrize("seed", range(5))
def test_unrelated_dense_layouts_are_rejected(seed):
    """80 boxes a side in a 100 m square: chance coincidences are everywhere."""
    rng = np.random.default_rng(3000 + seed)
    result = align(make_layout(80, rng, 100.0), make_layout(80, rng, 100.0))
    assert_rejected(result, f"seed {3000 + seed}")


def parking_lot(n_rows: int, n_cols: int, rng: np.random.Generator, *, same_size: bool
                ) -> np.ndarray:
    """A grid of parallel cars 3 m apart in a row, rows 7 m apart: a repeated pattern."""
    xs, ys = np.meshgrid(np.arange(n_rows) * 3.0, np.arange(n_cols) * 7.0, indexing="ij")
    boxes = np.zeros((n_rows * n_cols, 7))
    boxes[:, 0], boxes[:, 1] = xs.ravel(), ys.ravel()
    boxes[:, 3:6] = 4.5, 1.9, 1.6
    if not same_size:
        boxes[:, 3] = rng.uniform(3.8, 5.2, size=len(boxes))
        boxes[:, 4] = rng.uniform(1.7, 2.1, size=len(boxes))
    boxes[:, 2] = boxes[:, 5] / 2
    boxes[:, 6] = np.pi / 2
    boxes[:, :2] += rng.normal(0.0, 0.05, size=(len(boxes), 2))
    return boxes


@pytest.mark.parametrize("same_size", [True, False])
@pytest.mark.parametrize("seed", range(8))
def test_repeated_pattern_is_rejected_or_correct(seed, same_size):
    """The collaborator sees a 4 x 3 block inside the ego's 8 x 5 parking lot. With identical
    boxes every shift by a grid step fits equally well: the only safe answer is a rejection.
    With varied sizes the true shift may win, but a wrong shift must never be accepted."""
    rng = np.random.default_rng(5000 + seed)
    ego = parking_lot(8, 5, rng, same_size=same_size)
    block = [row * 5 + col for row in range(2, 6) for col in range(1, 4)]
    T = random_se2(rng, 100.0)
    collab = transform_boxes(se2_inverse(T), ego[block])
    collab[:, :2] += rng.normal(0.0, 0.05, size=(len(collab), 2))
    collab = collab[rng.permutation(len(collab))]
    result = align(ego, collab)
    label = f"seed {5000 + seed}, same_size={same_size}"
    if same_size:
        assert_rejected(result, label)
        assert result.reason.startswith("ambiguous"), f"{label}: {result.reason}"
    elif result.success:
        assert translation_error_m(result.transform, T) < MAX_TRANSLATION_ERROR_M, label
    else:
        assert_rejected(result, label)


@pytest.mark.parametrize("n_ego, n_collab", [(0, 10), (10, 0), (0, 0), (1, 10), (2, 10),
                                             (10, 2), (2, 2)])
def test_too_few_boxes_is_a_rejection_not_an_error(n_ego, n_collab):
    layout = make_layout(n_ego + n_collab, 5)
    ego, collab = layout[:n_ego], layout[n_ego:]
    result = align(ego, collab)
    assert_rejected(result, f"{n_ego} vs {n_collab}")
    assert result.reason.startswith("too_few_boxes"), result.reason
    assert result.matches.shape == (0, 2)


@pytest.mark.parametrize("empty", [[], np.zeros((0, 7)), np.zeros((0,))])
def test_empty_inputs_in_any_empty_form(empty):
    layout = make_layout(6, 11)
    for ego, collab in [(empty, layout), (layout, empty), (empty, empty)]:
        result = align(ego, collab)
        assert_rejected(result)
        assert result.reason.startswith("too_few_boxes"), result.reason


@pytest.mark.parametrize("seed", range(5))
def test_three_common_boxes_the_minimum_are_recovered_exactly(seed):
    """Three noise-free common boxes and nothing else (``min_matches`` = 3) are enough: the
    pose and all three correspondences; two are too few."""
    pair = make_pair(3, 0, 0, 0.0, seed)
    assert_recovers(align(pair.ego_boxes, pair.collab_boxes), pair, exact=True,
                    label=f"seed {seed}")
    two = make_pair(2, 0, 0, 0.0, seed)
    result = align(two.ego_boxes, two.collab_boxes)
    assert_rejected(result, f"seed {seed}, two boxes")
    assert result.reason.startswith("too_few_boxes"), result.reason


# --------------------------------------------------------------------------- 5. mirror


def mirror_case(seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Ego: a random layout; collaborator: its mirror image, moved by a random SE(2)."""
    rng = np.random.default_rng(seed)
    layout = make_layout(int(rng.integers(10, 21)), rng)
    G = random_se2(rng, 100.0)
    collab = transform_boxes(G, mirrored(layout))
    collab[:, :2] += rng.normal(0.0, 0.05, size=(len(collab), 2))
    return layout, collab


def assert_not_a_reflected_solution(result: AlignResult, ego, collab, label: str) -> None:
    """Rejected, or accepted on a sub-pattern the rigid transform really reproduces."""
    if not result.success:
        assert_rejected(result, label)
        return
    residual = matched_residuals_m(result, ego, collab, result.transform)
    assert residual.max() <= CONSISTENT_MATCH_M, (
        f"{label}: accepted a reflected solution, matched residuals up to {residual.max():.2f} m"
    )
    # a reflection maps at most a chance sub-pattern; the whole layout is the wrong answer
    assert result.n_matches < min(len(ego), len(collab)) // 2, (
        f"{label}: accepted {result.n_matches} matches of a mirror image"
    )


@pytest.mark.parametrize("seed", range(15))
def test_mirror_image_is_not_accepted(seed):
    ego, collab = mirror_case(4000 + seed)
    result = align(ego, collab)
    assert_not_a_reflected_solution(result, ego, collab, f"seed {4000 + seed}")


@pytest.mark.parametrize("seed", range(15))
def test_mirror_image_distance_only_is_not_accepted_with_a_reflection(seed):
    """Distances cannot tell a layout from its mirror: MASS finds the whole layout, and the
    rigid fit (no reflection) must not turn it into an accepted transform."""
    ego, collab = mirror_case(4000 + seed)
    result = align(ego, collab, config=AlignConfig(heading_tolerance_deg=None))
    assert_not_a_reflected_solution(result, ego, collab, f"seed {4000 + seed}, distance-only")


# --------------------------------------------------------------------------- 6. labels


@pytest.mark.parametrize("seed", range(10))
def test_labels_of_different_classes_never_match(seed):
    pair = planted_pair(6000 + seed)
    rng = np.random.default_rng([6000 + seed, 1])
    ego_labels = rng.integers(0, 3, size=len(pair.ego_boxes))
    collab_labels = rng.integers(0, 3, size=len(pair.collab_boxes))
    # the planted objects keep their class, except a third of them, which disagree
    u, v = pair.true_matches[:, 0], pair.true_matches[:, 1]
    collab_labels[v] = ego_labels[u]
    relabel = rng.random(len(v)) < 1 / 3
    collab_labels[v[relabel]] = (ego_labels[u[relabel]] + 1) % 3
    result = align(pair.ego_boxes, pair.collab_boxes, ego_labels=ego_labels,
                   collab_labels=collab_labels)
    mu, mv = result.matches[:, 0], result.matches[:, 1]
    assert np.all(ego_labels[mu] == collab_labels[mv]), f"seed {6000 + seed}"
    # the two thirds that keep their class (6 or more objects) still give the pose
    assert_recovers(result, dataclasses.replace(pair, true_matches=pair.true_matches[~relabel]),
                    label=f"seed {6000 + seed}")


def test_labels_that_agree_do_not_hurt():
    pair = planted_pair(6100)
    labels = np.zeros(len(pair.ego_boxes), dtype=np.int64)
    result = align(pair.ego_boxes, pair.collab_boxes, ego_labels=labels,
                   collab_labels=np.zeros(len(pair.collab_boxes), dtype=np.int64))
    assert_recovers(result, pair, label="seed 6100, one class")


def test_labels_given_on_one_side_only_are_ignored():
    pair = planted_pair(6200)
    base = align(pair.ego_boxes, pair.collab_boxes)
    one_side = align(pair.ego_boxes, pair.collab_boxes,
                     ego_labels=np.arange(len(pair.ego_boxes)))
    assert as_set(one_side.matches) == as_set(base.matches)


def test_scores_are_accepted():
    pair = planted_pair(6300)
    result = align(pair.ego_boxes, pair.collab_boxes,
                   ego_scores=np.full(len(pair.ego_boxes), 0.9),
                   collab_scores=np.linspace(0.3, 1.0, len(pair.collab_boxes)))
    assert_recovers(result, pair, label="seed 6300 with scores")


# --------------------------------------------------------------------------- 7. bad input


@pytest.fixture
def good_boxes() -> np.ndarray:
    return make_layout(6, 42)


@pytest.mark.parametrize("side", ["ego", "collab"])
@pytest.mark.parametrize(
    "make_bad, words",
    [
        (lambda b: b[:, :6], ["(N, 7)", "(6, 6)"]),
        (lambda b: b[0], ["(N, 7)", "(7,)"]),
        (lambda b: b[None], ["(N, 7)"]),
        (lambda b: np.where(np.arange(7) == 0, np.nan, b), ["finite"]),
        (lambda b: np.where(np.arange(7) == 1, np.inf, b), ["finite"]),
        (lambda b: np.where(np.arange(7) == 4, 0.0, b), ["positive"]),
        (lambda b: np.where(np.arange(7) == 3, -1.0, b), ["positive"]),
        (lambda b: [["a"] * 7] * len(b), ["numeric"]),
    ],
    ids=["six-columns", "one-dimensional", "three-dimensional", "nan", "inf", "zero-width",
         "negative-length", "strings"],
)
def test_bad_boxes_raise_with_what_was_expected(good_boxes, side, make_bad, words):
    bad = make_bad(good_boxes.copy())
    name = f"{side}_boxes"
    args = (bad, good_boxes) if side == "ego" else (good_boxes, bad)
    with pytest.raises(ValueError, match=name) as info:
        align(*args)
    for word in words:
        assert word in str(info.value), str(info.value)


def test_too_many_boxes_raise():
    boxes = make_layout(11, 1)
    with pytest.raises(ValueError, match=r"max_boxes=10.*11"):
        align(boxes, boxes, config=AlignConfig(max_boxes=10))
    with pytest.raises(ValueError, match=r"collab_boxes.*max_boxes=10.*11"):
        align(boxes[:10], boxes, config=AlignConfig(max_boxes=10))
    align(boxes[:10], boxes[:10], config=AlignConfig(max_boxes=10))  # the limit itself is fine


def test_default_limit_is_512_boxes():
    rng = np.random.default_rng(0)
    many = np.tile(make_layout(1, rng), (513, 1))
    many[:, 0] = np.arange(513) * 3.0
    few = make_layout(5, rng)
    with pytest.raises(ValueError, match=r"ego_boxes.*max_boxes=512.*513"):
        align(many, few)
    with pytest.raises(ValueError, match=r"collab_boxes.*max_boxes=512.*513"):
        align(few, many)


@pytest.mark.parametrize(
    "keyword, value, words",
    [
        ("ego_labels", np.zeros(5, dtype=int), ["ego_boxes labels", "6", "5"]),
        ("collab_labels", np.zeros(7, dtype=int), ["collab_boxes labels", "6", "7"]),
        ("ego_scores", np.ones(5), ["ego_boxes scores", "6", "5"]),
        ("collab_scores", np.ones(7), ["collab_boxes scores", "6", "7"]),
        ("ego_scores", np.array([np.nan] * 6), ["finite"]),
        ("ego_labels", np.full(6, 0.5), ["integer"]),
    ],
)
def test_bad_scores_and_labels_raise(good_boxes, keyword, value, words):
    with pytest.raises(ValueError) as info:
        align(good_boxes, good_boxes, **{keyword: value})
    for word in words:
        assert word in str(info.value), str(info.value)


@pytest.mark.parametrize("config", [{"max_boxes": 10}, AcceptanceConfig(), MassConfig(), "x"])
def test_config_of_the_wrong_type_raises(good_boxes, config):
    with pytest.raises(ValueError, match="config: expected AlignConfig"):
        align(good_boxes, good_boxes, config=config)


@pytest.mark.parametrize(
    "cls, kwargs",
    [
        (AlignConfig, {"centre_noise_m": 0.0}),
        (AlignConfig, {"centre_noise_m": -0.1}),
        (AlignConfig, {"max_boxes": 2}),
        (AlignConfig, {"max_refinements": -1}),
        (AlignConfig, {"fit_method": "icp"}),
        (AlignConfig, {"duplicate_fraction": 0.0}),
        (AlignConfig, {"duplicate_fraction": 1.0}),
        (AlignConfig, {"duplicate_fraction": float("nan")}),
        (AcceptanceConfig, {"min_matches": 2}),
        (AcceptanceConfig, {"max_rmse_noise": 0.0}),
        (AcceptanceConfig, {"max_heading_residual_deg": -1.0}),
        (AcceptanceConfig, {"position_sigma_noise": 0.0}),
        (AcceptanceConfig, {"different_translation_m": 0.0}),
        (MassConfig, {"distance_tolerance_m": 0.0}),
        (MassConfig, {"heading_tolerance_deg": 0.0}),
        (MassConfig, {"heading_tolerance_deg": 90.0}),
        (MassConfig, {"max_anchors": 0}),
        (MassConfig, {"expansion_budget": 0}),
        (MassConfig, {"min_first_anchors": 0}),
        (MassConfig, {"max_hypotheses": 0}),
    ],
)
def test_invalid_config_values_raise(cls, kwargs):
    (name,) = kwargs
    with pytest.raises(ValueError, match=re.escape(name)):
        cls(**kwargs)


@pytest.mark.parametrize("kwargs", [{"heading_tolerance_deg": 95.0},
                                    {"heading_tolerance_deg": -5.0},
                                    {"distance_tolerance_m": -0.5}])
def test_invalid_search_tolerances_raise_at_the_latest_when_used(good_boxes, kwargs):
    """AlignConfig hands these to MassConfig, which checks them."""
    with pytest.raises(ValueError, match=next(iter(kwargs))):
        cfg = AlignConfig(**kwargs)
        align(good_boxes, good_boxes, config=cfg)


@pytest.mark.parametrize(
    "cls, kwargs",
    [
        (AlignConfig, {"association_gate_m": -1.0}),
        (AlignConfig, {"association_gate_m": 0.0}),
        (AlignConfig, {"max_size_ratio": 0.5}),
        (AlignConfig, {"centre_noise_m": float("nan")}),
        (AlignConfig, {"distance_tolerance_m": -0.5}),
        (AlignConfig, {"heading_tolerance_deg": 95.0}),
        (MassConfig, {"max_descriptor_distance_m": -5.0}),
    ],
)
def test_invalid_config_values_raise_when_constructed(cls, kwargs):
    """docs/design.md section 2: bad input raises ValueError naming what was expected, and a
    config should fail where it is written, not deep inside a later align() call (or never:
    a negative gate is silently squared in the likelihood and accepted)."""
    (name,) = kwargs
    with pytest.raises(ValueError, match=re.escape(name)):
        cls(**kwargs)


def test_configs_are_frozen_and_keyword_only():
    cfg = AlignConfig()
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.centre_noise_m = 1.0  # type: ignore[misc]
    with pytest.raises(TypeError):
        AlignConfig(0.1)  # type: ignore[misc]


# --------------------------------------------------------------------------- 8. fit methods


@pytest.mark.parametrize("fit_method", ["kabsch", "ransac", "lmeds"])
@pytest.mark.parametrize("seed", range(6))
def test_every_fit_method_recovers_the_planted_transform(seed, fit_method):
    pair = planted_pair(7000 + seed)
    result = align(pair.ego_boxes, pair.collab_boxes, config=AlignConfig(fit_method=fit_method))
    assert_recovers(result, pair, label=f"seed {7000 + seed}, {fit_method}")


@pytest.mark.parametrize("fit_method", ["ransac", "lmeds"])
def test_robust_fit_methods_reject_unrelated_layouts(fit_method):
    rng = np.random.default_rng(7100)
    for trial in range(5):
        result = align(make_layout(20, rng), make_layout(20, rng),
                       config=AlignConfig(fit_method=fit_method))
        assert_rejected(result, f"{fit_method}, trial {trial}")


# --------------------------------------------------------------------------- 9. result type


def test_result_is_a_frozen_dataclass_with_the_documented_fields():
    pair = planted_pair(8000)
    result = align(pair.ego_boxes, pair.collab_boxes)
    assert dataclasses.is_dataclass(result)
    with pytest.raises(dataclasses.FrozenInstanceError):
        result.success = False  # type: ignore[misc]
    with pytest.raises(dataclasses.FrozenInstanceError):
        result.transform = np.eye(3)  # type: ignore[misc]
    assert result.transform.shape == (3, 3) and result.transform.dtype == np.float64
    assert np.allclose(result.transform[2], [0, 0, 1])
    R = result.transform[:2, :2]
    assert np.allclose(R @ R.T, np.eye(2)) and np.linalg.det(R) == pytest.approx(1.0)
    assert result.matches.ndim == 2 and result.matches.shape[1] == 2
    assert np.issubdtype(result.matches.dtype, np.integer)
    assert result.n_matches == len(result.matches)
    assert np.isfinite(result.score) and result.score >= 0
    assert isinstance(result.evidence, Evidence)
    assert result.evidence.n_matches == result.n_matches
    assert np.array_equal(result.estimate, result.transform)
    # one-to-one, in range
    assert len(set(result.matches[:, 0])) == result.n_matches
    assert len(set(result.matches[:, 1])) == result.n_matches
    assert result.matches[:, 0].max() < len(pair.ego_boxes)
    assert result.matches[:, 1].max() < len(pair.collab_boxes)


def test_rejected_after_estimation_keeps_the_estimate_but_not_the_transform():
    """A strict acceptance test rejects a good alignment: ``transform`` is the identity,
    ``estimate``, ``matches`` and ``evidence`` still describe what was found."""
    pair = planted_pair(8100)
    strict = AlignConfig(acceptance=AcceptanceConfig(min_matches=100))
    result = align(pair.ego_boxes, pair.collab_boxes, config=strict)
    assert_rejected(result, "min_matches=100")
    assert result.reason.startswith("too_few_matches"), result.reason
    assert translation_error_m(result.estimate, pair.T_ego_from_collab) < MAX_TRANSLATION_ERROR_M
    assert rotation_error_deg(result.estimate, pair.T_ego_from_collab) < MAX_ROTATION_ERROR_DEG
    assert disagreements(result.matches, pair.true_matches) <= MAX_MATCH_DISAGREEMENTS
    assert result.evidence is not None and result.evidence.n_matches == result.n_matches


def test_early_rejection_has_identity_estimate_and_no_evidence():
    result = align(make_layout(2, 0), make_layout(5, 1))
    assert np.array_equal(result.estimate, np.eye(3))
    assert result.evidence is None
    assert result.score == float("inf")


def test_inputs_are_not_modified():
    pair = planted_pair(8200)
    ego, collab = pair.ego_boxes.copy(), pair.collab_boxes.copy()
    align(ego, collab)
    assert np.array_equal(ego, pair.ego_boxes) and np.array_equal(collab, pair.collab_boxes)


def test_align_is_deterministic():
    pair = planted_pair(8300)
    for fit_method in ("kabsch", "ransac", "lmeds"):
        cfg = AlignConfig(fit_method=fit_method)
        a = align(pair.ego_boxes, pair.collab_boxes, config=cfg)
        b = align(pair.ego_boxes, pair.collab_boxes, config=cfg)
        assert np.array_equal(a.transform, b.transform) and np.array_equal(a.matches, b.matches)


# --------------------------------------------------------------------------- 10. worst case


def test_worst_case_512_boxes_per_side_found_or_rejected():
    """The bound ``max_boxes`` allows: 64 common objects among 512 a side in a 300 m square are
    found, 512 unrelated boxes a side are rejected. No timing assertion here (the time bound is
    tests/core/test_fuzz.py's)."""
    rng = np.random.default_rng(9000)
    pair = make_pair(64, 448, 448, 0.05, rng, extent_m=300.0,
                     T_ego_from_collab=random_se2(rng, 100.0))
    assert pair.ego_boxes.shape == pair.collab_boxes.shape == (512, 7)
    assert_recovers(align(pair.ego_boxes, pair.collab_boxes), pair, label="512 planted")

    unrelated = align(make_layout(512, rng, 300.0), make_layout(512, rng, 300.0))
    assert isinstance(unrelated, AlignResult)
    assert_rejected(unrelated, "512 unrelated")


def test_the_heading_residual_of_a_fit_is_the_median_of_its_reliable_pairs():
    """The evidence keeps the median heading residual (deg) of the pairs whose headings are
    both reliable: the middle one, the mean of the middle two for an even count, 0 for none."""
    from freealign.align import _fit_evidence

    def heading(residuals_deg):
        return _fit_evidence(5, 0.1, np.radians(residuals_deg), 0, 9.0, 9.0,
                             0.1).heading_residual_deg

    assert heading([4.0, 1.0, 3.0]) == pytest.approx(3.0)
    assert heading([1.0, 3.0, 2.0, 10.0]) == pytest.approx(2.5)
    assert heading([]) == 0.0
