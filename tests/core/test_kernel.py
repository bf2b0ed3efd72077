"""The two paths of the search (freealign.kernel): the switch, and the compiled kernels giving
what the numpy reference gives, stage by stage and end to end, on planted and real pairs."""

from __future__ import annotations

import dataclasses
import subprocess
import sys

import numpy as np
import pytest

from freealign import AlignConfig, LinkTracker, align, align_temporal, kernel
from freealign._extras import MissingExtraError
from freealign.align import (
    _refine,
    distinct_transforms,
    evidence_under,
    mirrored,
    rank_hypotheses,
    refined_alignment,
    transforms_differ,
)
from freealign.datasets import demo_path
from freealign.datasets.cases import v2xsim_cases
from freealign.evaluation.planted import make_pair
from freealign.geometry import se2_inverse, se2_matrix, transform_boxes
from freealign.graph import build_graph
from freealign.mass import anchor_ranking, node_compatibility, search
from freealign.scoring import PairTables
from freealign.temporal.link import _leaders
from freealign.temporal.tracks import associate_frames, estimate_motion

needs_numba = pytest.mark.skipif(not kernel._have_numba(),
                                 reason="needs numba: pip install 'freealign[fast]'")


@pytest.fixture
def fresh_kernel(monkeypatch: pytest.MonkeyPatch):
    """The switch as in a fresh process: no in-process choice, numba looked up again, the
    environment read again (``reread()`` after changing it)."""
    monkeypatch.setattr(kernel, "_selected", None)
    monkeypatch.setattr(kernel, "_numba_installed", None)
    monkeypatch.setattr(kernel, "_environment", None)
    monkeypatch.delenv(kernel.ENV_VAR, raising=False)

    def reread() -> None:
        monkeypatch.setattr(kernel, "_environment", None)

    return reread


def test_the_environment_picks_the_path(fresh_kernel, monkeypatch):
    monkeypatch.setenv(kernel.ENV_VAR, "numpy")
    assert kernel.active() == "numpy"
    monkeypatch.setenv(kernel.ENV_VAR, "auto")
    assert kernel.active() == "numpy"  # read once per process
    monkeypatch.setenv(kernel.ENV_VAR, "numpy")
    with kernel.use("auto") as name:
        assert name == kernel.active() == ("numba" if kernel._have_numba() else "numpy")
    assert kernel.active() == "numpy"
    monkeypatch.setenv(kernel.ENV_VAR, "cuda")
    fresh_kernel()
    with pytest.raises(ValueError, match="FREEALIGN_KERNEL: expected one of numpy, numba"):
        kernel.active()
    with pytest.raises(ValueError, match="name: expected one of"), kernel.use("fortran"):
        pass


def test_without_numba_auto_runs_numpy_and_numba_names_the_extra(fresh_kernel, hide_modules,
                                                                  monkeypatch, planted_pair):
    hide_modules("numba")
    assert kernel.active() == "numpy"
    res = align(planted_pair.ego_boxes, planted_pair.collab_boxes)
    assert res.success  # the reference path runs without numba
    monkeypatch.setenv(kernel.ENV_VAR, "numba")
    fresh_kernel()
    with pytest.raises(MissingExtraError, match=r"pip install 'freealign\[fast\]'"):
        kernel.active()


def _pairs():
    """Planted pairs of several sizes and noise levels (the second noise level runs on the
    noisier ones), then every ordered agent pair of the embedded V2X-Sim frames."""
    gen = np.random.default_rng(20241217)
    for n_common, n_extra, noise in ((4, 2, 0.0), (10, 4, 0.1), (24, 16, 0.1), (48, 32, 0.1),
                                     (12, 6, 0.3), (0, 20, 0.1)):
        pair = make_pair(n_common, n_extra, n_extra, noise, gen, ego_noise_m=noise)
        yield f"planted {n_common}+{n_extra} at {noise} m", pair.ego_boxes, pair.collab_boxes, \
            None, None
    # a parking lot of 9 x 8 cars, nose in or out, seen from two poses without noise: equal
    # edge lengths and exact ties everywhere, and enough boxes (72 x 72 node pairs) for the
    # compiled path's grid of cells and its bisection of edge lengths
    ij = np.stack(np.meshgrid(np.arange(9.0), np.arange(8.0)), axis=-1).reshape(-1, 2)
    lot = np.zeros((len(ij), 7))
    lot[:, :2] = ij * [2.6, 5.5]
    lot[:, 3:6] = [4.5, 1.9, 1.6]
    lot[:, 6] = np.where(gen.random(len(lot)) < 0.5, np.pi / 2, -np.pi / 2)
    T = se2_matrix(3.0, -2.0, 0.4)
    yield "parking lot 72", lot, transform_boxes(se2_inverse(T), lot), None, None
    for case in v2xsim_cases(demo_path()):
        yield case.name, case.ego_boxes, case.collab_boxes, case.ego_labels, case.collab_labels


def _on(name: str, fn, *args, **kwargs):
    with kernel.use(name):
        return fn(*args, **kwargs)


def _same_result(a, b) -> None:
    assert (a.success, a.reason, a.noise_m, a.score) == (b.success, b.reason, b.noise_m, b.score)
    assert (a.heading_noise_deg, a.miss_rate) == (b.heading_noise_deg, b.miss_rate)
    np.testing.assert_array_equal(a.matches, b.matches)
    np.testing.assert_allclose(a.collab_centres, b.collab_centres, rtol=0, atol=1e-9)
    np.testing.assert_allclose(a.estimate, b.estimate, rtol=0, atol=1e-9)
    np.testing.assert_allclose(a.transform, b.transform, rtol=0, atol=1e-9)
    np.testing.assert_allclose([a.noise_estimate_m, a.miss_rate_estimate],
                               [b.noise_estimate_m, b.miss_rate_estimate], rtol=1e-9, atol=0)
    if a.evidence is not None:
        ea, eb = dataclasses.astuple(a.evidence), dataclasses.astuple(b.evidence)
        np.testing.assert_allclose(ea, eb, rtol=1e-9, atol=1e-9)


@needs_numba
@pytest.mark.parametrize("config", [AlignConfig(), AlignConfig(heading_tolerance_deg=None),
                                    AlignConfig(mass=dataclasses.replace(
                                        AlignConfig().mass, max_entries=300))],
                         ids=["default", "no headings", "max_entries"])
def test_align_gives_the_same_result_on_both_paths(config):
    n_pairs = n_accepted = 0
    for name, ego, collab, ego_labels, collab_labels in _pairs():
        results = [_on(path, align, ego, collab, ego_labels=ego_labels,
                       collab_labels=collab_labels, config=config) for path in kernel.KERNELS]
        try:
            _same_result(*results)
        except AssertionError as exc:
            raise AssertionError(f"{name}: the paths differ") from exc
        n_pairs += 1
        n_accepted += results[0].success
    assert n_pairs >= 20 and n_accepted >= 10  # the comparison covers accepted pairs


@needs_numba
@pytest.mark.parametrize("config", [AlignConfig(),
                                    AlignConfig(heading_tolerance_deg=None, max_size_ratio=None),
                                    AlignConfig().levels()[-1], AlignConfig(max_refinements=0)],
                         ids=["default", "no headings or sizes", "top level", "no refinement"])
def test_evidence_under_a_known_pose_agrees_on_both_paths(config):
    """The compiled evidence_under (the pair tables, the association, the refinement and the
    evidence in one call) repeats the reference: from the pose the search found, from poses
    0.5-2 m and 1-5 deg off it (the refinement moves), from a pose 80 m off (fewer than two
    pairs: nothing is refined), with one side's labels left out or some boxes too square
    for a reliable heading (other boxes on each side), and on graphs of 0-2 boxes."""
    n_moved = n_unrefined = n_cases = 0
    for name, ga, gb, start, _ in _known_pose_cases(config):
        (Ta, ma, la), (Tb, mb, lb) = (_on(p, evidence_under, ga, gb, start, config)
                                      for p in kernel.KERNELS)
        np.testing.assert_array_equal(ma, mb, err_msg=name)
        np.testing.assert_allclose(Ta, Tb, rtol=0, atol=1e-9, err_msg=name)
        assert la == pytest.approx(lb, rel=1e-9, abs=1e-9), name
        n_cases += 1
        n_unrefined += len(ma) < 2
        n_moved += len(ma) >= 3 and not np.allclose(Ta, start, atol=1e-3)
    assert n_cases >= 300 and n_unrefined >= 20 and n_moved >= 50


@needs_numba
@pytest.mark.parametrize("config", [AlignConfig(),
                                    AlignConfig(heading_tolerance_deg=None, max_size_ratio=None),
                                    AlignConfig().levels()[-1], AlignConfig(max_refinements=0),
                                    AlignConfig(fit_method="ransac")],
                         ids=["default", "no headings or sizes", "top level", "no refinement",
                              "ransac (not compiled)"])
def test_a_refined_alignment_agrees_on_both_paths(config):
    """The compiled refined_alignment (the refinement, its evidence, heading residuals,
    unexplained and visible boxes in one call) gives the reference's result on the cases of
    the evidence test, each moved from an accepted alignment: accepted, rejected by an
    absolute test, moved to a different transform (ambiguous), too few matches."""
    reasons = set()
    n_cases = 0
    for name, ga, gb, start, accepted in _known_pose_cases(config):
        if not accepted.success:
            continue
        a, b = (_on(p, refined_alignment, ga, gb, start, config, accepted)
                for p in kernel.KERNELS)
        try:
            _same_result(a, b)
        except AssertionError as exc:
            raise AssertionError(f"{name}: the paths differ") from exc
        n_cases += 1
        reasons.add(a.reason.split(":")[0])
    assert n_cases >= 100
    assert {"ok", "too_few_matches"} <= reasons and len(reasons) >= 3, reasons


def _known_pose_cases(config: AlignConfig):
    """``(name, ga, gb, start, accepted)``: the planted and real pairs' graphs (as given, the
    ego's labels left out, some boxes too square for a reliable heading on each side) with
    starts at the pose the search found (``accepted``, its result), 0.5-2 m and 1-5 deg off
    it and 80 m off; then graphs of 0-2 boxes from the identity (``accepted`` a result of
    the first pair)."""
    gen = np.random.default_rng(8)
    first = None
    for name, ego, collab, ego_labels, collab_labels in _pairs():
        found = align(ego, collab, ego_labels=ego_labels, collab_labels=collab_labels,
                      config=config)
        if first is None and found.success:
            first = found
        squarish_ego, squarish_collab = ego.copy(), collab.copy()
        squarish_ego[::3, 4] = squarish_ego[::3, 3] / 1.3
        squarish_collab[1::3, 4] = squarish_collab[1::3, 3] / 1.3
        for variant in ("as given", "ego unlabelled", "squarish"):
            ga = build_graph(squarish_ego if variant == "squarish" else ego,
                             labels=None if variant == "ego unlabelled" else ego_labels)
            gb = build_graph(squarish_collab if variant == "squarish" else collab,
                             labels=collab_labels)
            starts = [found.estimate, se2_matrix(80.0, -40.0, 0.0) @ found.estimate]
            for _ in range(3):
                step = se2_matrix(*gen.uniform(-1.5, 1.5, 2), np.radians(gen.uniform(-5, 5)))
                starts.append(step @ found.estimate)
            for start in starts:
                yield f"{name}, {variant}", ga, gb, start, found
    for n_ego, n_collab in ((0, 5), (5, 0), (1, 1), (2, 2)):
        boxes = np.zeros((max(n_ego, n_collab), 7))
        boxes[:, 0] = np.arange(len(boxes)) * 6.0
        boxes[:, 3:6] = (4.5, 1.9, 1.6)
        yield (f"{n_ego} x {n_collab} boxes", build_graph(boxes[:n_ego]),
               build_graph(boxes[:n_collab]), np.eye(3), first)


@needs_numba
def test_distinct_transforms_agree_on_both_paths():
    """The greedy choice of transforms that differ from every one taken before (the decoy's
    pool, the link tracker's new hypotheses) is one compiled call: the same indices, in the
    same order, for clusters of near-equal transforms (some exactly at the limits), any order
    and any limit."""
    gen = np.random.default_rng(9)
    acc = AlignConfig().acceptance
    n_pruned = 0
    for trial in range(300):
        centres = gen.uniform(-20, 20, (int(gen.integers(1, 6)), 3))
        picks = centres[gen.integers(0, len(centres), int(gen.integers(0, 40)))]
        poses = picks + gen.normal(0.0, [1.0, 1.0, 0.05], picks.shape) * gen.random((len(picks), 1))
        T = np.array([se2_matrix(*p) for p in poses]).reshape(-1, 3, 3)
        if trial % 10 == 0 and len(T) >= 2:
            T[1] = se2_matrix(acc.different_translation_m, 0.0, 0.0) @ T[0]  # at the limit
        order = gen.permutation(len(T))[:int(gen.integers(0, len(T) + 1))]
        centroid = gen.uniform(-5, 5, 2)
        limit = int(gen.integers(1, 12))
        kept = [_on(p, distinct_transforms, T, order, centroid, acc, limit)
                for p in kernel.KERNELS]
        assert kept[0] == kept[1], trial
        assert all(isinstance(k, int) for k in kept[1])
        n_pruned += len(kept[0]) < min(limit, len(order))
    assert n_pruned >= 50  # transforms that do not differ were removed
    T = np.stack([se2_matrix(k, 0.0, 0.0) for k in range(3)])
    for p in kernel.KERNELS:
        assert _on(p, distinct_transforms, T, np.arange(3), np.zeros(2), acc, 0) == []
        with pytest.raises(IndexError, match="order"):
            _on(p, distinct_transforms, T, np.array([0, 5]), np.zeros(2), acc, 2)


@needs_numba
def test_each_stage_gives_the_same_arrays_on_both_paths():
    cfg = AlignConfig()
    n_checked = 0
    for _, ego, collab, ego_labels, collab_labels in _pairs():
        graphs = [_on(p, build_graph, ego, labels=ego_labels) for p in kernel.KERNELS]
        for field in ("distance", "direction", "relative_yaw"):
            x, y = (getattr(g, field) for g in graphs)
            assert x.dtype == y.dtype == np.float32, field
            np.testing.assert_array_equal(x, y, err_msg=field)
        ga = graphs[0]
        for gb in (build_graph(collab, labels=collab_labels),
                   mirrored(build_graph(collab, labels=collab_labels))):
            for level in cfg.levels():
                mass_cfg = level.mass_config()
                node_ok = node_compatibility(ga, gb, max_size_ratio=level.max_size_ratio)
                ranks = [_on(p, anchor_ranking, ga, gb, mass_cfg) for p in kernel.KERNELS]
                assert ranks[0].dtype == ranks[1].dtype == np.float32
                np.testing.assert_array_equal(*ranks)
                grown = [_on(p, search, ga, gb, node_ok, mass_cfg, ranks[0])
                         for p in kernel.KERNELS]
                if grown[0] is None:
                    assert grown[1] is None
                    continue
                for field in ("partner", "anchors_a", "anchors_b", "n_anchor", "discrepancy"):
                    x, y = (getattr(g.candidates, field) for g in grown)
                    assert x.dtype == y.dtype, field
                    np.testing.assert_array_equal(x, y, err_msg=field)
                both_tables = [_on(p, PairTables, ga, gb, node_ok, gate_m=level.gate_m,
                                   noise_m=level.centre_noise_m,
                                   heading_tolerance_deg=level.heading_tolerance_deg,
                                   acceptance=level.acceptance) for p in kernel.KERNELS]
                np.testing.assert_array_equal(*(t.yaw_diff for t in both_tables))
                tables = both_tables[0]
                T = tables.transforms(grown[0].candidates.partner)
                np.testing.assert_array_equal(*(_on(p, tables.associate, T)
                                                for p in kernel.KERNELS))
                for T_k in T[:10]:  # the boxes each agent should have seen
                    assert len({_on(p, tables.n_visible, T_k) for p in kernel.KERNELS}) == 1
                _same_scoring(tables, grown[0], level)
                _same_ranking(*(_on(p, rank_hypotheses, ga, gb, node_ok, level, ranks[0])
                                for p in kernel.KERNELS))
                n_checked += 1
    assert n_checked >= 40


def _same_ranking(a, b) -> None:
    """The search's ranking (hypotheses, their scores and the candidates') agrees on both
    paths: the numba path ranks in one kernel call (``freealign._numba.rank_grown``)."""
    assert (a is None) == (b is None)
    if a is None:
        return
    assert len(a.hypotheses) == len(b.hypotheses)
    for h, g in zip(a.hypotheses, b.hypotheses, strict=True):
        np.testing.assert_array_equal(h.matches, g.matches)
        assert h.n_anchors == g.n_anchors and h.score == pytest.approx(g.score, rel=1e-12)
    for x, y in ((a.scored, b.scored), (a.candidates, b.candidates)):
        np.testing.assert_allclose(x.transforms, y.transforms, rtol=0, atol=1e-12)
        np.testing.assert_array_equal(x.partner, y.partner)
        np.testing.assert_allclose(x.log_likelihood_ratio, y.log_likelihood_ratio, rtol=0,
                                   atol=1e-9)


def _same_scoring(tables: PairTables, grown, cfg: AlignConfig) -> None:
    """The batched scoring, the finished hypotheses, the refinement and the test of whether
    transforms differ agree on both paths (transforms to 1e-12, evidence to 1e-9 nats)."""
    partner = grown.candidates.partner
    for score in (lambda: tables.score(partner),
                  lambda: tables.score_transforms(tables.transforms(partner))):
        a, b = (_on(p, score) for p in kernel.KERNELS)
        np.testing.assert_allclose(a.transforms, b.transforms, rtol=0, atol=1e-12)
        np.testing.assert_array_equal(a.partner, b.partner)
        np.testing.assert_allclose(a.log_likelihood_ratio, b.log_likelihood_ratio, rtol=0,
                                   atol=1e-9)
    llr = tables.score(partner).log_likelihood_ratio
    hypotheses = [_on(p, grown.hypotheses, llr, cfg.mass.max_hypotheses)
                  for p in kernel.KERNELS]
    assert len(hypotheses[0]) == len(hypotheses[1])
    for h, g in zip(*hypotheses, strict=True):
        np.testing.assert_array_equal(h.matches, g.matches)
        assert h.n_anchors == g.n_anchors and h.score == pytest.approx(g.score, rel=1e-12)
        fits = [_on(p, _refine, tables, h.matches, cfg) for p in kernel.KERNELS]
        np.testing.assert_array_equal(fits[0][1], fits[1][1])
        np.testing.assert_allclose(fits[0][0].transform, fits[1][0].transform, rtol=0,
                                   atol=1e-12)
        assert fits[0][0].rmse_m == pytest.approx(fits[1][0].rmse_m, rel=1e-9, abs=1e-12)
        T = tables.transforms(partner)
        centroid = tables.gb.centres[h.matches[:, 1]].mean(axis=0)
        for other in (fits[0][0].transform, T):  # one transform, and the pairwise table
            np.testing.assert_array_equal(*(_on(p, transforms_differ, T, other, centroid,
                                                cfg.acceptance) for p in kernel.KERNELS))


@needs_numba
def test_ties_break_alike_on_both_paths(planted_pair):
    """Boxes seen twice (the same centre, two detections) tie exactly: both paths keep the
    lower index."""
    collab = np.concatenate([planted_pair.collab_boxes, planted_pair.collab_boxes[:4]])
    ego = np.concatenate([planted_pair.ego_boxes, planted_pair.ego_boxes[-3:]])
    ga, gb = build_graph(ego), build_graph(collab)
    cfg = AlignConfig()
    node_ok = node_compatibility(ga, gb, max_size_ratio=cfg.max_size_ratio)
    tables = PairTables(ga, gb, node_ok, gate_m=cfg.gate_m, noise_m=cfg.centre_noise_m,
                        heading_tolerance_deg=cfg.heading_tolerance_deg,
                        acceptance=cfg.acceptance)
    T = planted_pair.T_ego_from_collab[None]
    partners = [_on(p, tables.associate, T) for p in kernel.KERNELS]
    np.testing.assert_array_equal(*partners)
    assert (partners[0] >= 0).sum() >= 6
    grown = [_on(p, search, ga, gb, node_ok, cfg.mass_config()) for p in kernel.KERNELS]
    np.testing.assert_array_equal(grown[0].candidates.partner, grown[1].candidates.partner)
    _same_result(*(_on(p, align, ego, collab) for p in kernel.KERNELS))


def test_import_freealign_leaves_numba_unimported_and_describe_names_the_path(fresh_kernel,
                                                                            monkeypatch):
    code = ("import sys, freealign\n"
            "assert 'numba' not in sys.modules and 'freealign._numba' not in sys.modules\n")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)
    monkeypatch.setenv(kernel.ENV_VAR, "numpy")
    assert kernel.describe().startswith("numpy")
    monkeypatch.setenv(kernel.ENV_VAR, "bogus")
    fresh_kernel()
    assert kernel.describe().startswith("unusable: FREEALIGN_KERNEL: expected one of")


def _moving_stream(seed: int, lag: int, frames: int = 5):
    """An ego buffer of ``frames`` frames 0.1 s apart (newest first) of 12 parked and 8 driving
    cars, with 0.1 m of detection noise, the ego driving; and a collaborator's message
    ``lag`` frames old. Returns (history, odometry, message)."""
    gen = np.random.default_rng(seed)
    pair = make_pair(20, 0, 0, 0.0, gen)
    world = pair.ego_boxes
    speed = np.where(np.arange(len(world)) < 12, 0.0, gen.uniform(6.0, 12.0, len(world)))

    def at(t):
        out = world.copy()
        out[:, 0] += speed * np.cos(world[:, 6]) * t
        out[:, 1] += speed * np.sin(world[:, 6]) * t
        out[:, :2] += gen.normal(0.0, 0.1, size=(len(out), 2))
        return out

    ego_pose = [se2_matrix(-1.0 * k, 0.0, 0.02 * k) for k in range(frames)]
    history = [transform_boxes(se2_inverse(P), at(-0.1 * k)) for k, P in enumerate(ego_pose)]
    odometry = [se2_inverse(ego_pose[0]) @ P for P in ego_pose]
    message = transform_boxes(se2_inverse(se2_matrix(12.0, -6.0, 0.9)), at(-0.1 * lag))
    return history, odometry, message[gen.permutation(len(message))]


@needs_numba
@pytest.mark.parametrize("seed", range(3))
def test_tracks_and_the_temporal_search_agree_on_both_paths(seed):
    history, odometry, message = _moving_stream(seed, lag=seed + 1)
    motions = [_on(p, estimate_motion, history, odometry, period_s=0.1, frame=2)
               for p in kernel.KERNELS]
    for field in ("positions", "velocities", "track_index", "track_rmse_m"):
        x, y = (getattr(m, field) for m in motions)
        np.testing.assert_allclose(x, y, rtol=0, atol=1e-12, err_msg=field)
    assert np.isfinite(motions[0].velocities).any() and np.isfinite(motions[0].track_rmse_m).any()
    results = [_on(p, align_temporal, history, message, odometry, period_s=0.1)
               for p in kernel.KERNELS]
    a, b = results
    assert (a.success, a.lag, a.reason) == (b.success, b.lag, b.reason)
    assert a.success
    np.testing.assert_allclose(a.transform, b.transform, rtol=0, atol=1e-9)
    np.testing.assert_allclose(a.clock_offset_s, b.clock_offset_s, rtol=0, atol=1e-9)


@needs_numba
def test_the_assignment_picks_scipys_pairs_among_ties_and_on_rectangles():
    """The compiled assignment of the tracks and of the sub-frame re-association gives the
    pairs of the reference's ``scipy.optimize.linear_sum_assignment``, also where several
    assignments cost the same (small integer costs, a constant matrix, the gate's padding,
    tenths, tenths on a large offset) and on wide and tall matrices; both refuse a row that
    can take no finite cost."""
    from scipy.optimize import linear_sum_assignment

    gen = np.random.default_rng(5)
    for trial in range(2500):
        n, m = (int(x) for x in gen.integers(0, 8, size=2))
        kind = trial % 5
        if kind == 0:
            cost = gen.integers(0, 3, (n, m)).astype(float)
        elif kind == 1:
            cost = np.where(gen.random((n, m)) < 0.6, 50.0, gen.random((n, m)))
        elif kind == 2:
            cost = np.full((n, m), 2.5)
        elif kind == 3:  # ties that hold only in the costs' own rounding (0.1 + 0.4 != 0.2 + 0.3)
            cost = gen.integers(-2, 3, (n, m)) * 0.1 + (1e6 if trial % 8 == 3 else 0.0)
        else:
            cost = gen.normal(size=(n, m))
        want = linear_sum_assignment(cost)
        got = kernel.compiled().assignment(cost)
        for x, y in zip(got, want):
            np.testing.assert_array_equal(x, y, err_msg=f"{cost!r}")
    for infeasible in (np.array([[np.inf, np.inf], [1.0, 2.0]]), np.full((1, 3), np.inf)):
        with pytest.raises(ValueError):
            linear_sum_assignment(infeasible)
        with pytest.raises(ValueError, match="infeasible"):
            kernel.compiled().assignment(infeasible)


def _crowded_history(gen: np.random.Generator, frames: int, empty_frame: int | None):
    """``frames`` frames 0.1 s apart (newest first) of 3-14 cars crowded into 20 m x 20 m,
    each driving up to about 10 m/s (tracks cross and compete within the gate), a fifth of
    them missed in each frame, class labels in some frames only; the ego turning slowly.
    Returns (history, odometry, labels_history)."""
    n = int(gen.integers(3, 15))
    world = gen.uniform(-10.0, 10.0, (n, 2))
    velocity = gen.normal(0.0, 5.0, (n, 2))
    kind = gen.integers(0, 2, n)
    poses = [se2_matrix(-0.5 * k, 0.1 * k, 0.01 * k) for k in range(frames)]
    history, labels = [], []
    for k, P in enumerate(poses):
        seen = gen.random(n) > 0.2
        if k == empty_frame:
            seen[:] = False
        boxes = np.zeros((int(seen.sum()), 7))
        boxes[:, :2] = world[seen] + velocity[seen] * (-0.1 * k)
        boxes[:, :2] += gen.normal(0.0, 0.1, (len(boxes), 2))
        boxes[:, 3:6] = (4.5, 1.9, 1.6)
        history.append(transform_boxes(se2_inverse(P), boxes))
        labels.append(None if gen.random() < 0.4 else kind[seen])
    odometry = [se2_inverse(poses[0]) @ P for P in poses]
    return history, odometry, labels


@needs_numba
def test_crowded_crossing_tracks_agree_on_both_paths():
    """The compiled tracks (one call for every step of both directions) repeat the
    reference's loop: the same track of every box from every frame, where tracks compete
    for boxes within the gate, labels are given in some frames only and a frame is empty."""
    gen = np.random.default_rng(3)
    contested = 0
    for trial in range(30):
        history, odometry, labels = _crowded_history(gen, 5, 2 if trial % 6 == 0 else None)
        for frame in range(5):
            motions = [_on(p, estimate_motion, history, odometry, period_s=0.1, gate_m=4.0,
                           labels_history=labels, frame=frame) for p in kernel.KERNELS]
            a, b = motions
            np.testing.assert_array_equal(a.track_index, b.track_index)
            for field in ("positions", "velocities", "track_rmse_m"):
                np.testing.assert_allclose(getattr(a, field), getattr(b, field), rtol=0,
                                           atol=1e-12, err_msg=field)
        centres = [h[:, :2] for h in history]
        for k in range(4):
            pairs = [_on(p, associate_frames, centres[k], centres[k + 1], gate_m=4.0,
                         labels_a=labels[k], labels_b=labels[k + 1]) for p in kernel.KERNELS]
            np.testing.assert_array_equal(*pairs)
            close = np.linalg.norm(centres[k][:, None] - centres[k + 1][None], axis=-1) <= 4.0
            contested += int((close.sum(axis=1) > 1).sum())
    assert contested > 100  # the assignment, not a nearest neighbour, decides
    # a pair exactly at the gate associates; a pair of other classes does not
    for p in kernel.KERNELS:
        pairs = _on(p, associate_frames, [[0.0, 0.0], [5.0, 0.0], [9.0, 9.0]],
                    [[4.0, 0.0], [5.0, 3.0], [9.0, 9.5]], gate_m=4.0, labels_a=[0, 0, 1],
                    labels_b=[0, 0, 0])
        np.testing.assert_array_equal(pairs, [[0, 0], [1, 1]], err_msg=p)


@needs_numba
def test_tracks_of_boxes_exactly_at_the_gate_agree_on_both_paths():
    """Boxes that moved exactly the gate (2 m) between two frames seen from turned poses: the
    compiled tracks take the reference's centres in the common frame, so a pair at the gate
    links (or not) alike on both paths (computed in its own loop, the last bit differed and
    the tracks with it in about a third of these trials)."""
    gen = np.random.default_rng(3)
    for trial in range(300):
        poses = [se2_matrix(*gen.uniform(-5, 5, 2), gen.uniform(-np.pi, np.pi))
                 for _ in range(2)]
        world = np.round(gen.uniform(-20, 20, (4, 2)), 1)
        heading = gen.uniform(0, 2 * np.pi, 4)
        moved = world + 2.0 * np.stack([np.cos(heading), np.sin(heading)], axis=1)
        moved[::2] = world[::2] + [2.0, 0.0]
        history = []
        for points, P in zip((world, moved), poses, strict=True):
            boxes = np.zeros((4, 7))
            boxes[:, 3:6] = (4.5, 1.9, 1.6)
            boxes[:, :2] = (points - P[:2, 2]) @ P[:2, :2]
            history.append(boxes)
        motions = [_on(p, estimate_motion, history, poses, period_s=0.1, gate_m=2.0, frame=0)
                   for p in kernel.KERNELS]
        np.testing.assert_array_equal(motions[0].track_index, motions[1].track_index,
                                      err_msg=str(trial))
        np.testing.assert_allclose(motions[0].velocities, motions[1].velocities, rtol=0,
                                   atol=1e-12)


@needs_numba
def test_best_ranked_is_the_head_of_the_stable_descending_argsort():
    """The compiled path's first anchors: the allowed pairs (the others ranked -1, as the
    reference masks them), by a partition, are the head of the reference's argsort."""
    best_ranked = kernel.compiled().best_ranked
    gen = np.random.default_rng(7)
    for _ in range(200):
        ranking = gen.integers(0, 6, size=gen.integers(1, 30, size=2)).astype(np.float32)
        node_ok = gen.random(ranking.shape) < 0.8
        k = int(gen.integers(1, ranking.size + 3))
        masked = np.where(node_ok, ranking, np.float32(-1.0))
        np.testing.assert_array_equal(best_ranked(ranking, node_ok, k),
                                      np.argsort(-masked, axis=None, kind="stable")[:k])


@needs_numba
def test_the_link_tracker_agrees_on_both_paths():
    """A link over the moving stream's frames (oldest first, true odometry): the same verdicts,
    poses and evidence on both paths; the object clustering agrees on crowded points too."""
    history, odometry, _ = _moving_stream(3, lag=0, frames=6)
    frames = history[::-1]
    poses = [se2_inverse(T) for T in odometry[::-1]]  # T_frame_from_now, oldest first
    collab_from_ego = se2_matrix(12.0, -6.0, 0.9)
    trackers = {p: LinkTracker() for p in kernel.KERNELS}
    n_accepted = 0
    for t, boxes in enumerate(frames):
        motion = None if t == 0 else poses[t - 1] @ se2_inverse(poses[t])
        seen = transform_boxes(se2_inverse(collab_from_ego), boxes)
        results = [_on(p, trackers[p].update, boxes, seen, ego_motion=motion,
                       collab_motion=motion) for p in kernel.KERNELS]
        a, b = results
        assert (a.success, a.reason, a.n_hypotheses) == (b.success, b.reason, b.n_hypotheses)
        np.testing.assert_allclose(a.estimate, b.estimate, rtol=0, atol=1e-9)
        assert (a.evidence is None) == (b.evidence is None)
        if a.evidence is not None:  # the windowed object evidence has a kernel of its own
            np.testing.assert_allclose(dataclasses.astuple(a.evidence),
                                       dataclasses.astuple(b.evidence), rtol=1e-9, atol=1e-9)
        n_accepted += a.success
    assert n_accepted >= 1
    gen = np.random.default_rng(5)
    points = np.concatenate([gen.normal(0.0, 0.6, size=(40, 2)), gen.uniform(-9, 9, (40, 2))])
    ids = [_on(p, _leaders, points, 1.0) for p in kernel.KERNELS]  # 1 m radius
    np.testing.assert_array_equal(ids[0][0], ids[1][0])
    assert ids[0][1] == ids[1][1] < len(points)


@needs_numba
def test_the_sub_frame_fits_least_squares_solve_is_numpys():
    """The Gauss-Newton steps' least-squares solve (Householder QR) gives numpy's ``lstsq``
    solution: to rounding on well-conditioned systems (columns of very different scales,
    residuals left over, a column already along a unit vector), exactly numpy's where a
    column is zero, a combination of others (cars that move together) or nearly one (then
    QR and LAPACK differ by more than 1e-9, and LAPACK answers)."""
    from freealign._numba import QR_MIN_DIAGONAL_RATIO, _least_squares

    gen = np.random.default_rng(13)
    n_unit = 0
    for trial in range(400):
        rows = int(gen.integers(6, 40))
        A = gen.normal(size=(rows, 4)) * gen.uniform(0.1, 50.0, 4)
        b = gen.normal(size=rows)
        rcond = np.finfo(np.float64).eps * rows
        kind = trial % 4
        if kind == 0:  # rank-deficient
            A[:, 3] = 0.0 if trial % 8 else -0.4 * A[:, 1] + 0.1 * A[:, 2]
        elif kind == 1:  # nearly: the last column off a combination by 1e-10 to 1e-5
            A[:, 3] = -0.4 * A[:, 1] + 0.1 * A[:, 2] + gen.normal(size=rows) * 10.0 ** (
                gen.uniform(-10, np.log10(QR_MIN_DIAGONAL_RATIO) - 2))
        elif kind == 2:  # a column (or the first's remainder) along a unit vector
            A[1:, 0] = 0.0
            n_unit += 1
        expected = np.linalg.lstsq(A, b, rcond=rcond)[0]
        if kind < 2:  # ill-conditioned: numpy's answer itself
            np.testing.assert_array_equal(_least_squares(A, b, rcond), expected)
            continue
        np.testing.assert_allclose(_least_squares(A, b, rcond), expected, rtol=0,
                                   atol=1e-11 * max(1.0, np.abs(expected).max()))
    assert n_unit == 100


@needs_numba
def test_the_sub_frame_fit_agrees_on_both_paths():
    from freealign.temporal.subframe import fit_subframe

    gen = np.random.default_rng(11)
    for _ in range(50):
        r = int(gen.integers(3, 16))
        collab = gen.uniform(-40.0, 40.0, (r, 2))
        velocities = gen.normal(0.0, 8.0, (r, 2))
        velocities[gen.random(r) < 0.3] = 0.0  # parked cars
        velocities[gen.random(r) < 0.1] = np.nan  # no track
        T = se2_matrix(*gen.uniform(-50.0, 50.0, 2), gen.uniform(-np.pi, np.pi))
        delta = gen.uniform(-0.2, 0.2)
        ego = collab @ T[:2, :2].T + T[:2, 2] - np.nan_to_num(velocities) * delta
        ego += gen.normal(0.0, 0.1, ego.shape)
        ego[0] += 3.0  # one outlier to drop
        fits = [_on(p, fit_subframe, ego, velocities, collab, T @ se2_matrix(0.2, -0.1, 0.01),
                    sigma_floor_m=0.1) for p in kernel.KERNELS]
        a, b = fits
        assert a.n_used == b.n_used
        np.testing.assert_allclose([a.delta_s, a.std_s], [b.delta_s, b.std_s], rtol=0,
                                   atol=1e-9)
        np.testing.assert_allclose(a.transform, b.transform, rtol=0, atol=1e-9)
    # an ill-conditioned fit that still constrains the offset (std ~300 s): three cars that
    # move nearly alike (QR and LAPACK would differ by 1e-5 in its std)
    P = np.array([[47.63915396013067, -22.345612727683157],
                  [47.077616417211125, -22.182572880447026],
                  [46.968796149782406, -21.50341979425854]])
    V = np.array([[10.001653332516712, 1.9988439032490533],
                  [10.001221454580875, 1.9994288936556959],
                  [10.00139264687015, 1.99965148306266]])
    C = np.array([[-0.2930129991211572, -0.06826656018665969],
                  [-0.37513403330795714, -0.05658794040270045],
                  [0.2042068074993846, -0.26598325296534175]])
    T0 = np.array([[-0.8673524621509655, -0.49769439056579495, 47.73698105131409],
                   [0.49769439056579495, -0.8673524621509655, -22.217612956719], [0.0, 0.0, 1.0]])
    a, b = (_on(p, fit_subframe, P, V, C, T0, sigma_floor_m=0.05, outlier_m=1.0)
            for p in kernel.KERNELS)
    assert a.n_used == b.n_used == 3 and 10.0 < a.std_s < np.inf
    np.testing.assert_allclose([a.delta_s, a.std_s], [b.delta_s, b.std_s], rtol=0, atol=1e-9)
    np.testing.assert_allclose(a.transform, b.transform, rtol=0, atol=1e-9)
    # the fits that constrain nothing: fewer than 3 pairs left after the outliers, and
    # objects that all move together
    collab = np.array([[10.0, 0.0], [0.0, 12.0], [-9.0, 3.0], [4.0, -11.0]])
    T = se2_matrix(3.0, -2.0, 0.4)
    ego = collab @ T[:2, :2].T + T[:2, 2]
    apart = np.array([[5.0, 0.0], [0.0, 5.0], [-5.0, 2.0], [3.0, -4.0]])
    together = np.tile([4.0, -1.0], (4, 1))
    for velocities, shift, n_used in ((apart, [[0, 0], [30, 0], [0, -40], [0, 0]], 4),
                                      (together, [[0, 0]] * 4, 4),
                                      (together, [[0, 0], [0, 0], [30, 0], [0, 0]], 3)):
        # fewer than 3 pairs left: every pair with a velocity counts as used; a singular fit
        # (the objects move together): the pairs it kept
        moved = ego + np.array(shift, dtype=float)
        for p in kernel.KERNELS:
            fit = _on(p, fit_subframe, moved, velocities, collab, T, sigma_floor_m=0.1)
            assert (fit.n_used, fit.std_s, fit.delta_s) == (n_used, np.inf, 0.0), p
            np.testing.assert_array_equal(fit.transform, T)


@needs_numba
def test_the_sub_frame_refinement_agrees_on_both_paths(monkeypatch):
    """The compiled re-association rounds of the sub-frame fit: matches that grow over the
    rounds (the frame-level matches hold the parked cars and three moving ones), labels
    given or not, platoons (cars moving together, so that a refit can constrain nothing and
    the last constrained fit stands), tracks for three cars only (one of them lost to a
    label: the refit constrains nothing), one to four rounds, a start that constrains
    nothing (parked cars only)."""
    from freealign.temporal import subframe

    refits: list[float] = []  # the reference's fits after the first of each call

    def counted(*args, **kwargs):
        fit = fit_subframe(*args, **kwargs)
        refits.append(fit.std_s)
        return fit

    fit_subframe = subframe.fit_subframe
    monkeypatch.setattr(subframe, "fit_subframe", counted)
    gen = np.random.default_rng(12)
    grew = unconstrained_refits = 0
    for trial in range(150):
        n = int(gen.integers(6, 20))
        ego = gen.uniform(-30.0, 30.0, (n, 2))
        kind = trial % 3
        if kind == 1:  # two platoons
            velocities = gen.normal(0.0, 6.0, (2, 2))[gen.integers(0, 2, n)]
        else:
            velocities = gen.normal(0.0, 6.0, (n, 2))
        parked = gen.random(n) < 0.4
        velocities[parked] = 0.0
        velocities[gen.random(n) < 0.1] = np.nan
        if kind == 2:  # tracks for three moving cars only
            velocities[3:] = np.nan
            parked[:3] = False
        labels = gen.integers(0, 2, n)
        T = se2_matrix(*gen.uniform(-20.0, 20.0, 2), gen.uniform(-np.pi, np.pi))
        delta = gen.uniform(-0.15, 0.15)
        seen = ego + np.nan_to_num(velocities) * delta + gen.normal(0.0, 0.05, (n, 2))
        order = gen.permutation(n)
        collab = (seen - T[:2, 2]) @ T[:2, :2]  # T^-1 applied to the seen centres
        collab = collab[order]
        moving = np.flatnonzero(~parked & np.isfinite(velocities[:, 0]))
        start = np.union1d(np.flatnonzero(parked), moving[:3 if trial % 5 else 0])
        matches = np.stack([start, np.argsort(order)[start]], axis=1)
        labelled = trial % 4 != 0
        # the collaborator's detector calls a fifth of the moving cars the other class (with
        # three tracks only, a third of them: one fewer track constrains nothing)
        flip = gen.random(n) < (0.33 if kind == 2 else 0.2)
        collab_labels = np.where(~parked & flip, 1 - labels, labels)[order]
        out = []
        for p in kernel.KERNELS:
            refits.clear()
            out.append(_on(p, subframe.refine_subframe, ego, velocities, collab, matches,
                           T @ se2_matrix(0.3, -0.2, 0.01), gate_m=2.0, sigma_floor_m=0.1,
                           ego_labels=labels if labelled else None,
                           collab_labels=collab_labels if labelled else None,
                           max_rounds=(1, 2, 4)[trial % 5 % 3]))
            if p == "numpy":
                unconstrained_refits += int(np.isinf(refits[1:]).any())
        (a, ma), (b, mb) = out
        np.testing.assert_array_equal(ma, mb)
        assert a.n_used == b.n_used
        np.testing.assert_allclose([a.delta_s, a.std_s], [b.delta_s, b.std_s], rtol=0, atol=1e-9)
        np.testing.assert_allclose(a.transform, b.transform, rtol=0, atol=1e-9)
        grew += len(ma) > len(matches)
    assert grew > 10 and unconstrained_refits > 3


@needs_numba
def test_association_in_cells_gives_the_pairwise_partners():
    """The grid of cells large inputs are associated through finds the partners every pair's
    test finds: ties (boxes seen twice), pairs exactly at the gate, boxes far outside the
    others' extent, headings on and off."""
    compiled = kernel.compiled()
    gen = np.random.default_rng(11)
    n_partnered = 0
    for trial in range(60):
        n, m = (int(x) for x in gen.integers(1, 90, size=2))
        gate = float(gen.choice([0.5, 1.0, 2.0]))
        half_extent = float(gen.choice([3.0, 30.0])) * gate  # a grid of fine cells, or coarse
        ca = gen.uniform(-half_extent, half_extent, size=(n, 2))
        if trial % 3 == 0:  # a lattice: many distances equal, many pairs at the gate exactly
            ca = np.round(ca / gate) * gate
        T = np.stack([se2_matrix(float(gen.uniform(-3, 3)), float(gen.uniform(-3, 3)),
                                 float(gen.uniform(-np.pi, np.pi))) for _ in range(4)])
        T[0] = np.eye(3)
        take = gen.integers(0, n, size=m)
        cb = ca[take] + gen.normal(0.0, 0.3 * gate, size=(m, 2)) * (gen.random((m, 1)) < 0.7)
        if trial % 5 == 0:
            cb[0] = [5e3, -7e3]  # far outside
        theta = np.array([np.arctan2(t[1, 0], t[0, 0]) for t in T])
        theta = (theta + np.pi / 2) % np.pi - np.pi / 2
        node_ok = gen.random((n, m)) < 0.9
        reliable = gen.random((n, m)) < 0.5
        yaw_diff = gen.uniform(-np.pi / 2, np.pi / 2, size=(n, m)).astype(np.float32)
        for use_heading in (False, True):
            args = (ca, cb, T, theta, node_ok, reliable, yaw_diff, gate**2, 0.6, use_heading)
            pairwise = compiled.associate_pairwise(*args)
            np.testing.assert_array_equal(compiled.associate_in_cells(*args), pairwise)
            n_partnered += int((pairwise >= 0).sum())
    assert n_partnered > 1000


@needs_numba
def test_anchor_scores_count_alike_in_int16_and_int32():
    """The compiled anchor ranking counts in int16 while a count fits (fewer than 2^15
    collaborator boxes) and in int32 beyond: both give the reference's scores."""
    pair = make_pair(30, 10, 10, 0.1, np.random.default_rng(4))
    ego, collab = pair.ego_boxes.copy(), pair.collab_boxes.copy()
    ego[:6, 4] = ego[:6, 3]  # square footprints: headings not reliable
    collab[-6:, 4] = collab[-6:, 3]
    ga, gb = build_graph(ego), build_graph(collab)
    cfg = AlignConfig().mass_config()
    reference = _on("numpy", anchor_ranking, ga, gb, cfg)
    n_dist_bins = int(np.ceil(cfg.max_descriptor_distance_m / cfg.distance_tolerance_m)) + 1
    n_dir_bins = int(np.ceil(180.0 / cfg.heading_tolerance_deg))
    both = ga.heading_reliable[:, None] & gb.heading_reliable[None, :]
    assert both.any() and not both.all()  # both histograms are read
    for counts in (np.int16, np.int32):
        got = kernel.compiled().anchor_scores(
            ga.distance, ga.direction, gb.distance, gb.direction, both,
            float(cfg.distance_tolerance_m), float(cfg.max_descriptor_distance_m), n_dist_bins,
            np.float32(np.pi / n_dir_bins), n_dir_bins, True,
            np.zeros((n_dist_bins, gb.n_nodes), counts),
            np.zeros((n_dist_bins * n_dir_bins, gb.n_nodes), counts))
        np.testing.assert_array_equal(got, reference)


@needs_numba
def test_edges_exactly_at_the_tolerance_agree_on_both_paths():
    """Edge lengths that differ by exactly the distance tolerance agree (``<=``): the compiled
    expansion's bisection among sorted lengths keeps them, as every pair's test does. Boxes
    on a line at whole and half metres, 0.5 m tolerance, 70 x 70 node pairs."""
    ego = np.zeros((70, 7))
    ego[:, 0] = np.arange(70.0)
    ego[:, 3:6] = [4.5, 1.9, 1.6]
    collab = ego.copy()
    collab[:, 0] += 0.5 * (np.arange(70) % 2)  # every other box half a metre on
    ga, gb = build_graph(ego), build_graph(collab)
    cfg = dataclasses.replace(AlignConfig().mass, distance_tolerance_m=0.5,
                              heading_tolerance_deg=None)
    node_ok = node_compatibility(ga, gb)
    grown = [_on(p, search, ga, gb, node_ok, cfg) for p in kernel.KERNELS]
    for field in ("partner", "anchors_a", "anchors_b", "n_anchor", "discrepancy"):
        np.testing.assert_array_equal(*(getattr(g.candidates, field) for g in grown),
                                      err_msg=field)
    assert (grown[0].candidates.discrepancy == 0.5).any()  # pairs at the tolerance were kept


@needs_numba
def test_the_ranking_agrees_at_its_limits_and_when_nothing_grows():
    """The compiled ranking (one kernel call) at few candidates and one hypothesis, where its
    cuts bind, and on graphs whose edges agree nowhere (every candidate a lone anchor: no
    ranking on either path)."""
    tight = AlignConfig(max_candidates=4, mass=dataclasses.replace(AlignConfig().mass,
                                                                    max_hypotheses=1))
    n_ranked = 0
    for _, ego, collab, ego_labels, collab_labels in _pairs():
        ga, gb = build_graph(ego, labels=ego_labels), build_graph(collab, labels=collab_labels)
        node_ok = node_compatibility(ga, gb, max_size_ratio=tight.max_size_ratio)
        ranked = [_on(p, rank_hypotheses, ga, gb, node_ok, tight) for p in kernel.KERNELS]
        _same_ranking(*ranked)
        if ranked[0] is not None:
            assert len(ranked[0].hypotheses) <= 1 and len(ranked[0].candidates.partner) <= 4
            n_ranked += 1
    assert n_ranked >= 10
    boxes = np.zeros((3, 7))
    boxes[:, 3:6] = [4.5, 1.9, 1.6]
    far, near = boxes.copy(), boxes.copy()
    far[:, :2] = [[0.0, 0.0], [10.0, 0.0], [0.0, 30.0]]
    near[:, :2] = [[0.0, 0.0], [3.0, 0.0], [0.0, 7.0]]
    ga, gb = build_graph(far), build_graph(near)
    node_ok = node_compatibility(ga, gb)
    assert [_on(p, rank_hypotheses, ga, gb, node_ok, AlignConfig())
            for p in kernel.KERNELS] == [None, None]
