"""Feature-level integration: a collaborator's BEV feature map warped into the ego's grid.

Intermediate-fusion models (V2VNet, F-Cooper, Where2comm, CoAlign...) exchange BEV feature maps
``(C, H, W)`` instead of boxes. With ``T_ego_from_collab`` from FreeAlign, :func:`warp_bev_features`
resamples the collaborator's map onto the ego's grid (torch ``affine_grid`` / ``grid_sample``), so
the map drops into the model's fusion layer where its GNSS-warped map used to go; with a
:class:`MotionField` it also moves the moving objects' features by their velocity times the
message's latency (:func:`motion_field`).

Grid convention (:class:`BevGrid`): cell ``[i, j]`` (row ``i``, column ``j``) covers
``x in [x_min + j r, x_min + (j + 1) r)``, ``y in [y_min + i r, y_min + (i + 1) r)`` (metres,
``r = resolution_m``): columns run along +x, rows along +y, and the value of a cell is the
feature at its centre.

torch is imported inside the functions that need it, so ``import freealign`` works without it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from freealign._validation import (
    as_boxes,
    as_finite_array,
    check_count,
    check_positive,
    finite_float,
)
from freealign.geometry import box_corners_bev, se2_inverse

if TYPE_CHECKING:
    import torch

__all__ = ["BevGrid", "MotionField", "motion_field", "rasterize_boxes", "warp_bev_features"]

SampleMode = Literal["bilinear", "nearest"]


@dataclass(frozen=True, kw_only=True)
class BevGrid:
    """Geometry of a BEV feature map (see the module docstring for the cell convention).

    Attributes:
        x_min_m, y_min_m: the map's corner with the smallest coordinates (m, agent frame).
        resolution_m: cell size (m).
        height: rows (along +y).
        width: columns (along +x).
    """

    x_min_m: float
    y_min_m: float
    resolution_m: float
    height: int
    width: int

    def __post_init__(self) -> None:
        check_positive("resolution_m", self.resolution_m)
        for name in ("x_min_m", "y_min_m"):
            if not np.isfinite(getattr(self, name)):
                raise ValueError(f"{name}: expected a finite number (m), got "
                                 f"{getattr(self, name)!r}")
        for name in ("height", "width"):
            check_count(f"{name} (cells)", getattr(self, name), 1)

    @classmethod
    def from_limits(cls, limits_m: tuple[float, float, float, float],
                    resolution_m: float) -> BevGrid:
        """The grid covering ``(x_min, x_max, y_min, y_max)`` (m) at ``resolution_m``."""
        x0, x1, y0, y1 = (float(v) for v in limits_m)
        if not (x0 < x1 and y0 < y1):
            raise ValueError(f"limits_m: expected min < max, got {limits_m}")
        check_positive("resolution_m", resolution_m)
        return cls(x_min_m=x0, y_min_m=y0, resolution_m=float(resolution_m),
                   height=max(1, round((y1 - y0) / resolution_m)),
                   width=max(1, round((x1 - x0) / resolution_m)))

    def cell_centres(self) -> NDArray[np.float64]:
        """``(H, W, 2)`` metric ``(x, y)`` of every cell centre (m)."""
        xs = self.x_min_m + (np.arange(self.width) + 0.5) * self.resolution_m
        ys = self.y_min_m + (np.arange(self.height) + 0.5) * self.resolution_m
        X, Y = np.meshgrid(xs, ys)
        return np.stack([X, Y], axis=-1)

    def normalised_from_metric(self) -> NDArray[np.float64]:
        """``(3, 3)`` affine map from metric ``(x, y)`` to ``grid_sample``'s normalised
        coordinates (``align_corners=False``: -1 and 1 are the map's outer edges)."""
        half_w = self.width * self.resolution_m / 2.0
        half_h = self.height * self.resolution_m / 2.0
        return np.array([[1.0 / half_w, 0.0, -(self.x_min_m + half_w) / half_w],
                         [0.0, 1.0 / half_h, -(self.y_min_m + half_h) / half_h],
                         [0.0, 0.0, 1.0]])


def rasterize_boxes(boxes: ArrayLike, grid: BevGrid, values: ArrayLike | None = None
                    ) -> NDArray[np.float64]:
    """Render ``(N, 7)`` boxes into a ``(C, H, W)`` map: every cell whose centre lies inside a
    box's footprint takes that box's ``(N, C)`` ``values`` (default: one channel of 1);
    later boxes overwrite earlier ones where they overlap."""
    B = as_boxes(boxes, "boxes")
    V = np.ones((len(B), 1)) if values is None else as_finite_array(values, "values")
    if V.ndim == 1:
        V = V[:, None]
    if V.shape[0] != len(B):
        raise ValueError(f"values: expected ({len(B)}, C), got {V.shape}")
    out = np.zeros((V.shape[1], grid.height, grid.width))
    if len(B) == 0:
        return out
    centres = grid.cell_centres()
    corners = box_corners_bev(B)
    for k in range(len(B)):
        inside = _inside(centres, corners[k])
        out[:, inside] = V[k][:, None]
    return out


def _inside(points: NDArray[np.float64], quad: NDArray[np.float64]) -> NDArray[np.bool_]:
    """``points`` ``(..., 2)`` inside the counter-clockwise convex ``quad`` ``(4, 2)``."""
    ok = np.ones(points.shape[:-1], dtype=bool)
    for a in range(4):
        p, q = quad[a], quad[(a + 1) % 4]
        cross = (q[0] - p[0]) * (points[..., 1] - p[1]) - (q[1] - p[1]) * (points[..., 0] - p[0])
        ok &= cross >= 0
    return ok


@dataclass(frozen=True)
class MotionField:
    """Where each cell of a source map should fetch its feature from after latency
    compensation (source grid, source frame).

    Attributes:
        displacement_m: ``(2, H, W)`` ``(dx, dy)`` (m): the cell's content is taken from
            ``centre - displacement`` of the map as sensed (zero where nothing moved).
        vacated: ``(H, W)`` bool: cells a moving object has left (and no object has moved
            into); their feature is cleared.
    """

    displacement_m: NDArray[np.float64]
    vacated: NDArray[np.bool_]


def motion_field(boxes: ArrayLike, velocities_mps: ArrayLike, latency_s: float,
                 grid: BevGrid) -> MotionField:
    """The :class:`MotionField` moving each of the ``(N, 7)`` boxes (source frame) by its
    ``(N, 2)`` velocity (m/s, source frame; NaN rows stay put) times ``latency_s`` (s).

    Cells inside a box's compensated footprint fetch from the box as sensed; cells inside
    its sensed footprint that no compensated footprint covers are vacated.
    """
    B = as_boxes(boxes, "boxes")
    V = np.asarray(velocities_mps, dtype=np.float64).reshape(-1, 2) if len(B) else np.zeros((0, 2))
    if V.shape != (len(B), 2) or np.any(np.isinf(V)):
        raise ValueError(f"velocities_mps: expected shape ({len(B)}, 2) (m/s, finite or NaN), "
                         f"got {np.asarray(velocities_mps).shape}")
    latency_s = finite_float(latency_s, "latency_s (s)")
    shift = np.where(np.isfinite(V), V, 0.0) * float(latency_s)
    moving = np.any(shift != 0.0, axis=1)
    moved = B.copy()
    moved[:, :2] += shift
    disp = np.zeros((2, grid.height, grid.width))
    if not moving.any():
        return MotionField(disp, np.zeros((grid.height, grid.width), dtype=bool))
    before = rasterize_boxes(B[moving], grid)[0] > 0
    after_map = rasterize_boxes(moved[moving], grid, shift[moving])
    after = rasterize_boxes(moved[moving], grid)[0] > 0
    disp[:, after] = after_map[:, after]
    return MotionField(disp, before & ~after)


def warp_bev_features(features: ArrayLike | torch.Tensor, T_dst_from_src: ArrayLike,
                      src_grid: BevGrid, dst_grid: BevGrid, *,
                      motion: MotionField | None = None,
                      mode: SampleMode = "bilinear") -> torch.Tensor:
    """Resample a source agent's BEV feature map onto a destination agent's grid.

    Args:
        features: ``(C, H_s, W_s)`` or ``(B, C, H_s, W_s)`` (numpy or torch; float).
        T_dst_from_src: ``(3, 3)`` SE(2), e.g. FreeAlign's ``T_ego_from_collab``.
        src_grid: geometry of ``features``.
        dst_grid: geometry of the output.
        motion: optional latency compensation in the source grid (:func:`motion_field`).
        mode: ``"bilinear"`` or ``"nearest"`` interpolation.

    Returns:
        torch tensor ``(C, H_d, W_d)`` (or ``(B, C, H_d, W_d)``), zero where the destination
        cell falls outside the source map, dtype and device of the input.
    """
    import torch
    import torch.nn.functional as F

    if mode not in ("bilinear", "nearest"):
        raise ValueError(f"mode: expected 'bilinear' or 'nearest', got {mode!r}")
    x = features if isinstance(features, torch.Tensor) else torch.as_tensor(
        np.asarray(features, dtype=np.float32))
    if not torch.is_floating_point(x):
        x = x.float()
    batched = x.dim() == 4
    if x.dim() == 3:
        x = x[None]
    if x.dim() != 4 or tuple(x.shape[-2:]) != (src_grid.height, src_grid.width):
        raise ValueError(f"features: expected (C, {src_grid.height}, {src_grid.width}) or "
                         f"(B, C, {src_grid.height}, {src_grid.width}) for the source grid, got "
                         f"{tuple(x.shape)}")
    if not torch.isfinite(x).all():
        raise ValueError("features: expected finite values, got NaN or inf")
    T_src_from_dst = se2_inverse(T_dst_from_src)
    dst_metric_from_norm = np.linalg.inv(dst_grid.normalised_from_metric())
    theta = src_grid.normalised_from_metric() @ T_src_from_dst @ dst_metric_from_norm
    theta_t = torch.as_tensor(theta[:2], dtype=x.dtype, device=x.device)[None].expand(
        x.shape[0], 2, 3)
    coords = F.affine_grid(theta_t, [x.shape[0], x.shape[1], dst_grid.height, dst_grid.width],
                           align_corners=False)
    keep = None
    if motion is not None:
        coords, keep = _apply_motion(coords, motion, src_grid)
    out = F.grid_sample(x, coords, mode=mode, padding_mode="zeros", align_corners=False)
    if keep is not None:
        out = out * keep
    return out if batched else out[0]


def _apply_motion(coords: torch.Tensor, motion: MotionField, src_grid: BevGrid
                  ) -> tuple[torch.Tensor, torch.Tensor]:
    """Shift normalised source sampling positions by the motion field (read at each position,
    nearest cell) and the mask that clears vacated cells."""
    import torch
    import torch.nn.functional as F

    disp = np.asarray(motion.displacement_m, dtype=np.float64)
    vac = np.asarray(motion.vacated, dtype=bool)
    if disp.shape != (2, src_grid.height, src_grid.width) or vac.shape != disp.shape[1:]:
        raise ValueError(f"motion: expected displacement (2, {src_grid.height}, "
                         f"{src_grid.width}) and vacated ({src_grid.height}, {src_grid.width}), "
                         f"got {disp.shape} and {vac.shape}")
    scale = np.array([2.0 / (src_grid.width * src_grid.resolution_m),
                      2.0 / (src_grid.height * src_grid.resolution_m)])
    field = np.concatenate([disp * scale[:, None, None], vac[None].astype(np.float64)])
    field_t = torch.as_tensor(field, dtype=coords.dtype, device=coords.device)[None].expand(
        coords.shape[0], -1, -1, -1)
    read = F.grid_sample(field_t, coords, mode="nearest", padding_mode="zeros",
                         align_corners=False)
    shifted = coords - read[:, :2].permute(0, 2, 3, 1)
    keep = (read[:, 2:3] < 0.5).to(coords.dtype)
    return shifted, keep
