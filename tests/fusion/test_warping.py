"""BEV feature warping: the warped collaborator map equals the map rendered in the ego frame."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")
torch.set_num_threads(1)

from freealign.fusion.warping import BevGrid, motion_field, rasterize_boxes, warp_bev_features
from freealign.geometry import se2_inverse, se2_matrix, transform_boxes

GRID = BevGrid(x_min_m=-40.0, y_min_m=-30.0, resolution_m=0.25, height=240, width=320)
EGO_GRID = BevGrid(x_min_m=-35.0, y_min_m=-25.0, resolution_m=0.2, height=250, width=350)


def _scene() -> tuple[np.ndarray, np.ndarray]:
    """Boxes in the collaborator's frame and T_ego_from_collab."""
    boxes = np.array([
        [5.0, 3.0, 0.0, 4.5, 1.9, 1.5, 0.3],
        [-12.0, 8.0, 0.0, 4.2, 1.8, 1.5, 1.7],
        [15.0, -10.0, 0.0, 8.0, 2.5, 3.0, -0.6],
        [0.0, -15.0, 0.0, 4.0, 2.0, 1.5, 2.9],
    ])
    return boxes, se2_matrix(3.0, -2.0, np.radians(25.0))


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.logical_and(a, b).sum() / max(np.logical_or(a, b).sum(), 1))


def test_warp_matches_direct_rendering_in_ego_frame() -> None:
    boxes, T = _scene()
    values = np.arange(1.0, 1.0 + len(boxes))[:, None] * np.array([[1.0, -2.0]])
    src = rasterize_boxes(boxes, GRID, values)
    warped = warp_bev_features(src, T, GRID, EGO_GRID, mode="nearest").numpy()
    direct = rasterize_boxes(transform_boxes(T, boxes), EGO_GRID, values)
    assert warped.shape == (2, EGO_GRID.height, EGO_GRID.width)
    for k in range(len(boxes)):
        assert _iou(np.isclose(warped[0], k + 1), np.isclose(direct[0], k + 1)) > 0.85
    # channel content is carried, not just occupancy
    occupied = direct[0] != 0
    agree = np.isclose(warped[1][occupied], direct[1][occupied]).mean()
    assert agree > 0.9


def test_identity_warp_on_same_grid_is_exact_and_batched_agrees() -> None:
    rng = np.random.default_rng(0)
    x = rng.normal(size=(3, GRID.height, GRID.width)).astype(np.float32)
    out = warp_bev_features(x, np.eye(3), GRID, GRID).numpy()
    np.testing.assert_allclose(out, x, atol=1e-3)  # float32 sampling positions
    T = se2_matrix(1.3, 0.4, 0.2)
    single = warp_bev_features(x, T, GRID, EGO_GRID).numpy()
    batched = warp_bev_features(np.stack([x, x]), T, GRID, EGO_GRID).numpy()
    np.testing.assert_allclose(batched[1], single, atol=1e-6)


def test_round_trip_recovers_interior() -> None:
    boxes, T = _scene()
    src = rasterize_boxes(boxes, GRID)
    there = warp_bev_features(src, T, GRID, GRID, mode="nearest")
    back = warp_bev_features(there, se2_inverse(T), GRID, GRID, mode="nearest").numpy()
    assert _iou(back[0] > 0.5, src[0] > 0.5) > 0.85


def test_latency_compensated_warp_matches_moved_boxes() -> None:
    boxes, T = _scene()
    velocities = np.array([[10.0, 0.0], [0.0, -8.0], [np.nan, np.nan], [-5.0, 5.0]])
    latency = 0.4
    values = np.arange(1.0, 1.0 + len(boxes))[:, None]
    src = rasterize_boxes(boxes, GRID, values)
    field = motion_field(boxes, velocities, latency, GRID)
    warped = warp_bev_features(src, T, GRID, EGO_GRID, motion=field, mode="nearest").numpy()[0]
    moved = boxes.copy()
    known = np.isfinite(velocities[:, 0])
    moved[known, :2] += velocities[known] * latency
    direct = rasterize_boxes(transform_boxes(T, moved), EGO_GRID, values)[0]
    stale = rasterize_boxes(transform_boxes(T, boxes), EGO_GRID, values)[0]
    for k in range(len(boxes)):
        got, want = np.isclose(warped, k + 1), np.isclose(direct, k + 1)
        assert _iou(got, want) > 0.85, k
        if known[k]:  # uncompensated warping puts the moving object elsewhere
            assert _iou(np.isclose(stale, k + 1), want) < 0.5


def test_bad_input_raises() -> None:
    with pytest.raises(ValueError, match="source grid"):
        warp_bev_features(np.zeros((2, 10, 10)), np.eye(3), GRID, EGO_GRID)
    with pytest.raises(ValueError, match="mode"):
        warp_bev_features(np.zeros((1, GRID.height, GRID.width)), np.eye(3), GRID, GRID,
                          mode="cubic")
    with pytest.raises(ValueError, match="resolution_m"):
        BevGrid(x_min_m=0.0, y_min_m=0.0, resolution_m=0.0, height=2, width=2)
    with pytest.raises(ValueError, match="velocities_mps"):
        motion_field(np.array([[0.0, 0, 0, 4, 2, 1.5, 0]]), np.zeros((2, 2)), 0.1, GRID)


def test_import_freealign_does_not_import_torch() -> None:
    import subprocess
    import sys

    code = "import sys, freealign, freealign.fusion.warping; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
