"""freealign.evaluation.spatial: pairs from frames, named methods side by side, n_common breakdown."""

from __future__ import annotations

import numpy as np
import pytest

from freealign.align import align
from freealign.datasets import AgentFrame, Frame
from freealign.datasets.cases import PairCase, frame_cases, v2xsim_cases
from freealign.evaluation.metrics import PairOutcome, summarize_spatial
from freealign.evaluation.planted import make_pair, seen_twice, width_first
from freealign.evaluation.spatial import (
    METHODS,
    N_COMMON_BINS,
    aligner_for,
    by_n_common,
    evaluate,
    evaluate_methods,
)
from freealign.geometry import se2_inverse, se2_matrix, se2_to_4x4, transform_boxes


def _agent(aid: str, pose: np.ndarray, boxes_global: np.ndarray) -> AgentFrame:
    local = transform_boxes(se2_inverse(pose), boxes_global)
    n = len(local)
    return AgentFrame(agent_id=aid, boxes=local, scores=np.ones(n),
                      labels=np.ones(n, dtype=np.int64), gt_boxes=local,
                      gt_labels=np.ones(n, dtype=np.int64), T_global_from_agent=se2_to_4x4(pose))


def _frame(rng: np.random.Generator, T: np.ndarray | None = None) -> tuple[Frame, np.ndarray]:
    ego, collab, T, _ = make_pair(9, 2, 2, 0.0, rng, T_ego_from_collab=T)
    pose_a = se2_matrix(5.0, 1.0, 0.4)
    pose_b = pose_a @ T
    world_b = transform_boxes(pose_b, collab)
    frame = Frame(scene=2, frame=7, agents={"a": _agent("a", pose_a, transform_boxes(pose_a,
                                                                                      ego)),
                                            "b": _agent("b", pose_b, world_b)})
    return frame, T


def test_frame_cases_every_ordered_pair_with_truth(rng):
    frame, T = _frame(rng)
    cases = list(frame_cases([frame]))
    assert len(cases) == 2
    ab, ba = cases
    np.testing.assert_allclose(ab.T_true, T, atol=1e-9)
    np.testing.assert_allclose(ba.T_true, se2_inverse(T), atol=1e-9)
    assert ab.n_common == ba.n_common == 9
    assert ab.name == "scene 2 frame 7 ego a collab b"


def test_v2xsim_cases_still_reads_the_demo_file():
    from freealign.datasets import demo_path

    cases = list(v2xsim_cases(demo_path()))
    assert len(cases) == 62 and all(isinstance(c, PairCase) for c in cases)


def test_aligner_for_every_method(rng):
    frame, _ = _frame(rng, se2_matrix(1.0, 0.5, 0.02))  # near the identity: ICP converges
    case = next(frame_cases([frame]))
    for m in METHODS:
        if m == "pcagm":
            pytest.importorskip("torch")
        if m in ("rrwm", "ipfp", "sm", "pcagm"):
            pytest.importorskip("pygmtools")
        outcome = evaluate(aligner_for(m, case), [case], progress=False)[0]
        assert outcome.correct, (m, outcome.reason)
    assert aligner_for("freealign", case) is align
    with pytest.raises(ValueError, match="method"):
        aligner_for("superglue", case)


def test_evaluate_methods_same_cases_in_order(rng):
    frames = [_frame(rng)[0] for _ in range(2)]
    cases = list(frame_cases(frames))
    out = evaluate_methods(cases, ["freealign", "icp", "freealign"], progress=False)
    assert list(out) == ["freealign", "icp"]
    assert [o.n_common for o in out["freealign"]] == [c.n_common for c in cases]
    assert summarize_spatial(out["freealign"]).recall == 1.0
    with pytest.raises(ValueError, match="jobs"):
        evaluate_methods(cases, ["freealign"], jobs=0)
    with pytest.raises(ValueError, match="method"):
        evaluate_methods(cases, ["nope"])
    with pytest.raises(ValueError, match="cases"):
        evaluate_methods([], ["freealign"])


def test_refused_input_becomes_a_rejection(rng):
    """greedy refuses more than 128 boxes; evaluate_methods records that as an error reason."""
    ego, collab, T, _ = make_pair(130, 0, 0, 0.0, rng, extent_m=300.0)
    case = PairCase(ego, collab, np.ones(130, dtype=np.int64), np.ones(130, dtype=np.int64),
                    np.ones(130), np.ones(130), T, 130, "big")
    out = evaluate_methods([case], ["greedy"], progress=False)
    assert not out["greedy"][0].accepted
    assert out["greedy"][0].reason.startswith("error:")


def _outcome(n_common: int, accepted: bool, err_m: float) -> PairOutcome:
    return PairOutcome(n_common=n_common, accepted=accepted, translation_error_m=err_m,
                       rotation_error_deg=0.0, time_ms=1.0)


def test_by_n_common_bins():
    outcomes = [_outcome(0, True, 50.0), _outcome(0, False, 0.0), _outcome(3, True, 0.1),
                _outcome(3, False, 0.0), _outcome(7, True, 10.0), _outcome(12, True, 0.2)]
    rows = by_n_common(outcomes)
    assert [r["n_common"] for r in rows] == [b[0] for b in N_COMMON_BINS]
    assert sum(r["n_pairs"] for r in rows) == len(outcomes)
    zero, three, many = rows[0], rows[3], rows[6]
    assert zero["recall"] is None and zero["n_false_accepts"] == 1
    assert zero["false_accept_rate"] == 0.5
    assert three["recall"] == 0.5 and three["n_rejected"] == 1
    assert many["n_false_accepts"] == 1 and many["recall"] == 0.0
    assert rows[1]["false_accept_rate"] is None  # empty bin


def test_seen_twice_appends_close_less_confident_copies():
    from freealign.datasets import demo_path

    (case, *_) = v2xsim_cases(demo_path())
    exact, twice = seen_twice(case, 0.5, 0.0, 0), seen_twice(case, 0.5, 0.1, 0)
    for side in ("ego", "collab"):
        given = getattr(case, f"{side}_boxes")
        n = len(given)
        copies, moved = getattr(exact, f"{side}_boxes")[n:], getattr(twice, f"{side}_boxes")[n:]
        assert 0 < len(copies) < n and np.array_equal(getattr(twice, f"{side}_boxes")[:n], given)
        rows = [int(np.flatnonzero((given == c).all(axis=1))[0]) for c in copies]
        assert np.array_equal(getattr(exact, f"{side}_labels")[n:],
                              getattr(case, f"{side}_labels")[rows])
        assert np.allclose(getattr(exact, f"{side}_scores")[n:],
                           0.9 * getattr(case, f"{side}_scores")[rows])
        assert np.array_equal(moved[:, 2:], copies[:, 2:])
        shift = np.linalg.norm(moved[:, :2] - copies[:, :2], axis=1)
        assert 0.0 < shift.min() and shift.max() < 0.6
    assert twice.n_common == case.n_common and np.array_equal(twice.T_true, case.T_true)
    assert len(seen_twice(case, 0.0, 0.1, 0).ego_boxes) == len(case.ego_boxes)
    with pytest.raises(ValueError, match="share"):
        seen_twice(case, 1.5, 0.1, 0)
    with pytest.raises(ValueError, match="jitter_m"):
        seen_twice(case, 0.5, -1.0, 0)


def test_width_first_turns_collaborator_boxes_into_the_same_footprints():
    from freealign.datasets import demo_path
    from freealign.geometry import box_corners_bev

    (case, *_) = v2xsim_cases(demo_path())
    turned = width_first(case, 1.0, 0)
    assert np.array_equal(turned.ego_boxes, case.ego_boxes)
    assert np.array_equal(turned.collab_boxes[:, 3], case.collab_boxes[:, 4])
    assert np.allclose(turned.collab_boxes[:, 6], case.collab_boxes[:, 6] + np.pi / 2)
    for a, b in zip(box_corners_bev(case.collab_boxes), box_corners_bev(turned.collab_boxes),
                    strict=True):
        assert min(np.abs(np.roll(a, k, axis=0) - b).max() for k in range(4)) < 1e-9
    assert np.array_equal(width_first(case, 0.0, 0).collab_boxes, case.collab_boxes)
    with pytest.raises(ValueError, match="share"):
        width_first(case, -0.1, 0)
