"""plot_alignment: the layers it draws, for accepted and rejected results, and saving."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("matplotlib", reason="draws: pip install 'freealign[plot]'")

from freealign.align import AlignResult
from freealign.geometry import box_corners_bev, se2_inverse, se2_matrix, transform_boxes
from freealign.plotting.scene import plot_alignment, save_alignment_plot


def _layout(rng: np.random.Generator, n: int) -> np.ndarray:
    boxes = np.zeros((n, 7))
    boxes[:, :2] = rng.uniform(-30.0, 30.0, size=(n, 2))
    boxes[:, 2] = -1.0
    boxes[:, 3:6] = [4.5, 1.9, 1.6]
    boxes[:, 6] = rng.uniform(-np.pi, np.pi, size=n)
    return boxes


@pytest.fixture
def planted():
    rng = np.random.default_rng(7)
    ego = _layout(rng, 9)
    T = se2_matrix(12.0, -4.0, 0.6)
    collab = transform_boxes(se2_inverse(T), ego[:6])  # the first 6 ego boxes, collab frame
    matches = np.stack([np.arange(6), np.arange(6)], axis=1).astype(np.int64)
    ok = AlignResult(success=True, transform=T, matches=matches, score=0.01, reason="ok",
                     estimate=T)
    return ego, collab, T, ok


def _by_gid(ax, gid):
    found = [c for c in ax.collections if c.get_gid() == gid]
    assert len(found) <= 1
    return found[0] if found else None


def test_accepted_draws_every_layer(planted):
    ego, collab, T, ok = planted
    fig = plot_alignment(ego, collab, ok, T_true=T, title="planted")
    ax = fig.axes[0]
    assert len(_by_gid(ax, "ego_boxes").get_paths()) == 9
    assert len(_by_gid(ax, "collab_raw").get_paths()) == 6
    assert len(_by_gid(ax, "collab_aligned").get_paths()) == 6
    assert len(_by_gid(ax, "collab_true").get_paths()) == 6
    assert len(_by_gid(ax, "correspondences").get_segments()) == 6
    assert len(_by_gid(ax, "subgraph_edges").get_segments()) == 6 * 5 // 2
    title = ax.get_title()
    assert title.startswith("planted\naligned: 6 matches")
    assert "error vs truth: 0.000 m, 0.000 deg" in title
    assert ax.get_xlabel().startswith("x (m)") and ax.get_ylabel().startswith("y (m)")
    assert ax.get_aspect() == 1.0
    assert fig.legends or ax.get_legend() is not None


def test_aligned_boxes_sit_on_the_ego_boxes(planted):
    ego, collab, _, ok = planted
    ax = plot_alignment(ego, collab, ok).axes[0]
    aligned = np.array([p.vertices[:4] for p in _by_gid(ax, "collab_aligned").get_paths()])
    np.testing.assert_allclose(aligned, box_corners_bev(ego[:6]), atol=1e-9)
    links = np.array(_by_gid(ax, "correspondences").get_segments())
    np.testing.assert_allclose(links[:, 0], links[:, 1], atol=1e-9)  # zero-length: exact fit
    raw = np.array([p.vertices[:4] for p in _by_gid(ax, "collab_raw").get_paths()])
    np.testing.assert_allclose(raw, box_corners_bev(collab), atol=1e-9)


def test_limits_cover_all_boxes(planted):
    ego, collab, _, ok = planted
    ax = plot_alignment(ego, collab, ok).axes[0]
    pts = np.concatenate([box_corners_bev(ego), box_corners_bev(collab)]).reshape(-1, 2)
    (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
    assert x0 < pts[:, 0].min() and pts[:, 0].max() < x1
    assert y0 < pts[:, 1].min() and pts[:, 1].max() < y1


def test_rejected_result_draws_no_alignment(planted):
    ego, collab, T, _ = planted
    rejected = AlignResult(success=False, transform=np.eye(3),
                           matches=np.array([[0, 0], [1, 1]], dtype=np.int64),
                           score=float("inf"), reason="too_few_matches: 2 < 3",
                           estimate=T)
    ax = plot_alignment(ego, collab, rejected).axes[0]
    assert "rejected: too_few_matches: 2 < 3" in ax.get_title()
    for gid in ("collab_aligned", "correspondences", "subgraph_edges", "collab_true"):
        assert _by_gid(ax, gid) is None, gid
    assert len(_by_gid(ax, "ego_boxes").get_paths()) == 9
    assert len(_by_gid(ax, "collab_raw").get_paths()) == 6


def test_given_axes_and_empty_boxes(planted):
    from matplotlib.figure import Figure

    _, collab, _, _ = planted
    fig = Figure()
    ax = fig.add_subplot()
    rejected = AlignResult(success=False, transform=np.eye(3),
                           matches=np.zeros((0, 2), dtype=np.int64), score=float("inf"),
                           reason="too_few_boxes: ego has 0, collaborator 6; need at least 3")
    out = plot_alignment(np.zeros((0, 7)), collab, rejected, ax=ax)
    assert out is fig
    assert len(_by_gid(ax, "ego_boxes").get_paths()) == 0
    assert ax.get_legend() is not None


def test_bad_inputs_raise(planted):
    ego, collab, _, ok = planted
    with pytest.raises(ValueError, match=r"\(N, 7\)"):
        plot_alignment(ego[:, :5], collab, ok)
    with pytest.raises(ValueError, match=r"T_true"):
        plot_alignment(ego, collab, ok, T_true=np.eye(4))


def test_save_writes_png(planted, tmp_path):
    ego, collab, T, ok = planted
    path = save_alignment_plot(tmp_path / "pair.png", ego, collab, ok, T_true=T)
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000
