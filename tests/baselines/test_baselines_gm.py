"""Graph-matching baselines (pygmtools RRWM / IPFP / SM) and the trained PCA-GM on planted truth."""

from __future__ import annotations

import numpy as np
import pytest

from freealign.align import AlignResult
from freealign.baselines.graph_matching import (
    GraphMatchingConfig,
    candidate_pairs,
    distance_affinity,
    graph_matching_align,
    ipfp_align,
    rrwm_align,
    select_nodes,
    sm_align,
)
from freealign.evaluation.planted import make_layout, make_pair
from freealign.geometry import pose_error, se2_matrix, transform_boxes

pytest.importorskip("pygmtools")

# tolerances, in one place
TRANSLATION_TOL_M = 0.05  # noise-free recovery
ROTATION_TOL_DEG = 0.05
NOISY_TRANSLATION_TOL_M = 0.3  # 0.1 m centre noise
NOISY_ROTATION_TOL_DEG = 1.0

SOLVERS = [pytest.param(rrwm_align, id="rrwm"), pytest.param(ipfp_align, id="ipfp"),
           pytest.param(sm_align, id="sm")]


def _check_result(res: AlignResult) -> None:
    assert isinstance(res, AlignResult)
    assert res.transform.shape == (3, 3)
    assert res.matches.ndim == 2 and res.matches.shape[1] == 2
    R = res.estimate[:2, :2]
    np.testing.assert_allclose(R @ R.T, np.eye(2), atol=1e-9)
    assert np.linalg.det(R) > 0


@pytest.mark.parametrize("aligner", SOLVERS)
def test_recovers_planted_transform_clean(aligner, planted_pair):
    ego, collab, T, truth = planted_pair
    res = aligner(ego, collab)
    _check_result(res)
    assert res.success, res.reason
    dt, dr = pose_error(res.transform, T)
    assert dt < TRANSLATION_TOL_M and dr < ROTATION_TOL_DEG
    np.testing.assert_array_equal(res.matches, truth)
    assert res.score < 1e-6  # inlier RMSE (m) of a noise-free pair


@pytest.mark.parametrize("aligner", SOLVERS)
def test_recovers_planted_transform_noisy(aligner, noisy_planted_pair):
    ego, collab, T, truth = noisy_planted_pair
    res = aligner(ego, collab)
    assert res.success, res.reason
    dt, dr = pose_error(res.transform, T)
    assert dt < NOISY_TRANSLATION_TOL_M and dr < NOISY_ROTATION_TOL_DEG
    assert len(res.matches) >= len(truth) - 1
    assert set(map(tuple, res.matches.tolist())) <= set(map(tuple, truth.tolist()))


def test_invariant_to_a_common_rigid_motion(noisy_planted_pair):
    """Moving both agents' boxes by the same SE(2) does not change the correspondences."""
    ego, collab, _, _ = noisy_planted_pair
    first = rrwm_align(ego, collab)
    M = se2_matrix(17.0, -4.0, 1.1)
    moved = rrwm_align(transform_boxes(M, ego), transform_boxes(M, collab))
    np.testing.assert_array_equal(first.matches, moved.matches)


@pytest.mark.parametrize("aligner", SOLVERS)
def test_unrelated_layouts_never_crash(aligner, rng):
    """No common object: the baselines may accept a coincidence (they have no safety test
    beyond 3 inliers), but they return a well-formed result."""
    for _ in range(3):
        res = aligner(make_layout(12, rng), make_layout(12, rng) + [200, 0, 0, 0, 0, 0, 0])
        _check_result(res)
        if not res.success:
            np.testing.assert_array_equal(res.transform, np.eye(3))


@pytest.mark.parametrize("aligner", SOLVERS)
def test_too_few_boxes_rejected(aligner, planted_pair):
    ego, collab, _, _ = planted_pair
    res = aligner(ego[:2], collab)
    assert not res.success and res.reason.startswith("too_few_boxes")
    res = aligner(np.zeros((0, 7)), collab)
    assert not res.success


def test_labels_restrict_candidates(planted_pair):
    ego, collab, _, _ = planted_pair
    ego_labels = np.ones(len(ego), dtype=int)
    collab_labels = np.ones(len(collab), dtype=int)
    res = rrwm_align(ego, collab, ego_labels=ego_labels, collab_labels=collab_labels)
    assert res.success
    res = rrwm_align(ego, collab, ego_labels=ego_labels, collab_labels=collab_labels + 1)
    assert not res.success and res.reason.startswith("no_candidates")
    # ignoring labels by configuration
    res = rrwm_align(ego, collab, ego_labels=ego_labels, collab_labels=collab_labels + 1,
                     config=GraphMatchingConfig(use_labels=False))
    assert res.success


@pytest.mark.parametrize("bad", [
    {"ego_boxes": np.full((5, 7), np.nan)},
    {"ego_boxes": np.zeros((5, 6))},
    {"ego_boxes": -np.ones((5, 7))},
    {"ego_labels": [1, 2]},
    {"collab_scores": [0.5]},
    {"config": "fast"},
    {"ego_boxes": np.tile([0, 0, 0, 4.5, 1.9, 1.6, 0.0], (513, 1))},
])
def test_bad_input_raises_value_error(bad, planted_pair):
    ego, collab, _, _ = planted_pair
    kwargs = {"ego_boxes": ego, "collab_boxes": collab} | bad
    boxes = kwargs.pop("ego_boxes"), kwargs.pop("collab_boxes")
    with pytest.raises(ValueError):
        rrwm_align(*boxes, **kwargs)


def test_bad_solver_and_config_values():
    with pytest.raises(ValueError, match="solver"):
        graph_matching_align(np.zeros((0, 7)), np.zeros((0, 7)), solver="astar")
    for bad in ({"sigma_m": 0.0}, {"max_nodes": 2}, {"max_size_ratio": 0.5},
                {"min_inliers": 1}, {"inlier_threshold_m": float("nan")}):
        with pytest.raises(ValueError):
            GraphMatchingConfig(**bad)


def test_affinity_layout_matches_pygmtools():
    """Row ``a * N + i`` is pair (ego i, collaborator a), as pygmtools flattens assignments."""
    rng = np.random.default_rng(1)
    A, B = rng.uniform(-10, 10, (3, 2)), rng.uniform(-10, 10, (4, 2))
    cand = np.ones((3, 4), dtype=bool)
    cand[2, 3] = False
    K = distance_affinity(A, B, cand, sigma_m=2.0)
    n = 3
    i, a, j, b = 0, 1, 2, 0
    d_ij, d_ab = np.linalg.norm(A[i] - A[j]), np.linalg.norm(B[a] - B[b])
    assert K[a * n + i, b * n + j] == pytest.approx(np.exp(-((d_ij - d_ab) / 2.0) ** 2))
    np.testing.assert_allclose(K, K.T)
    assert K[3 * n + 2].sum() == 0.0  # not a candidate
    assert K[a * n + i, a * n + j] == 0.0  # collaborator node used twice
    assert np.all(np.diag(K) == 0.0)


def test_node_cap_keeps_the_most_confident(rng):
    boxes = make_layout(60, rng, extent_m=150.0)
    scores = rng.uniform(0, 1, 60)
    keep = select_nodes(boxes, scores, 40)
    assert len(keep) == 40 and np.all(np.diff(keep) > 0)
    assert scores[keep].min() >= np.sort(scores)[-40]
    near = select_nodes(boxes, None, 10)
    dist = np.hypot(boxes[:, 0], boxes[:, 1])
    assert dist[near].max() <= np.sort(dist)[9]


def test_large_input_is_bounded_and_correct(rng):
    """120 boxes per agent: the affinity is built on 40 per agent only and still aligns."""
    ego, collab, T, _ = make_pair(100, 20, 20, 0.05, rng, extent_m=200.0)
    scores_e = np.where(np.hypot(ego[:, 0], ego[:, 1]) < 50, 0.9, 0.3)
    res = sm_align(ego, collab, ego_scores=scores_e)
    _check_result(res)
    assert res.success
    assert pose_error(res.transform, T)[0] < NOISY_TRANSLATION_TOL_M


def test_candidate_pairs_size_ratio():
    a = np.array([[0, 0, 0, 4.5, 1.9, 1.6, 0], [0, 0, 0, 12.0, 2.5, 3.5, 0]])
    b = np.array([[0, 0, 0, 4.4, 1.8, 1.5, 0]])
    ok = candidate_pairs(a, b, None, None, max_size_ratio=2.0, use_labels=True)
    np.testing.assert_array_equal(ok, [[True], [False]])
    ok = candidate_pairs(a, b, None, None, max_size_ratio=None, use_labels=True)
    assert ok.all()


# --------------------------------------------------------------------------------------------
# PCA-GM


def test_pcagm_shipped_weights_load_offline_and_align(noisy_planted_pair):
    pcagm = pytest.importorskip("freealign.baselines.pcagm")
    pytest.importorskip("torch")
    network, arch = pcagm.load_pcagm()
    assert arch.in_channel == pcagm.N_FEATURES
    assert not network.training
    ego, collab, T, _ = noisy_planted_pair
    X = pcagm.match_scores(network, arch, ego, collab)
    assert X.shape == (len(ego), len(collab))
    assert np.all(X >= 0) and np.all(X <= 1 + 1e-5)
    res = pcagm.pcagm_align(ego, collab)
    _check_result(res)
    assert res.success, res.reason
    dt, dr = pose_error(res.transform, T)
    assert dt < NOISY_TRANSLATION_TOL_M and dr < NOISY_ROTATION_TOL_DEG


def test_pcagm_bad_input_and_missing_weights(planted_pair, tmp_path):
    pcagm = pytest.importorskip("freealign.baselines.pcagm")
    ego, collab, _, _ = planted_pair
    with pytest.raises(ValueError):
        pcagm.pcagm_align(ego[:, :6], collab)
    with pytest.raises(FileNotFoundError):
        pcagm.pcagm_align(ego, collab, weights=tmp_path / "none.npz")
    assert not pcagm.pcagm_align(ego[:2], collab).success


def test_pcagm_features_are_se2_invariant(rng):
    pcagm = pytest.importorskip("freealign.baselines.pcagm")
    boxes = make_layout(15, rng)
    M = se2_matrix(-30.0, 12.0, 2.5)
    np.testing.assert_allclose(pcagm.node_features(boxes),
                               pcagm.node_features(transform_boxes(M, boxes)), atol=1e-4)
    np.testing.assert_allclose(pcagm.adjacency(boxes),
                               pcagm.adjacency(transform_boxes(M, boxes)), atol=1e-5)
    assert pcagm.node_features(boxes[:1]).shape == (1, pcagm.N_FEATURES)


def test_sensed_pairs_plant_the_truth():
    pcagm_train = pytest.importorskip("freealign.baselines.pcagm_train")
    for pair in pcagm_train.sensed_pairs(5, rng=3):
        a = pair.ego_boxes[pair.true_matches[:, 0], :2]
        b = pair.collab_boxes[pair.true_matches[:, 1], :2]
        moved = b @ pair.T_ego_from_collab[:2, :2].T + pair.T_ego_from_collab[:2, 2]
        assert np.all(np.linalg.norm(moved - a, axis=1) < 1.5)
        assert len(pair.ego_boxes) <= 40 and len(pair.collab_boxes) <= 40


def test_train_pcagm_smoke(tmp_path):
    """A few steps write loadable weights and a record (the shipped ones took minutes)."""
    pcagm = pytest.importorskip("freealign.baselines.pcagm")
    pcagm_train = pytest.importorskip("freealign.baselines.pcagm_train")
    arch = pcagm.PcaGmArchitecture(hidden_channel=8, out_channel=8)
    record = pcagm_train.train_pcagm(tmp_path / "w.npz", n_steps=3, batch_size=2, n_validation=3,
                               architecture=arch, seed=5, command="test")
    assert record["training"]["steps_done"] == 3
    assert (tmp_path / "w.json").is_file()
    _, loaded = pcagm.load_pcagm(tmp_path / "w.npz")
    assert loaded == arch


def test_pcagm_training_entry_point_never_replaces_the_shipped_weights_unasked(capsys):
    pcagm = pytest.importorskip("freealign.baselines.pcagm")
    pcagm_train = pytest.importorskip("freealign.baselines.pcagm_train")
    shipped = pcagm.weights_path()
    before = shipped.read_bytes()
    for argv, message in (([], "replaced only with --overwrite-shipped"),
                          (["--out", str(shipped)], "shipped weights folder")):
        with pytest.raises(SystemExit) as info:
            pcagm_train.main([*argv, "--steps", "1"])
        assert info.value.code == 2
        assert message in capsys.readouterr().err
    assert shipped.read_bytes() == before
