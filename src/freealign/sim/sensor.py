"""Detector model: what one agent's 3D detector reports, from the true boxes around it.

Pipeline per agent and frame, in the agent's sensor frame:

1. *Field of view*: boxes whose centre lies inside ``bev_limits_m`` (the detector's BEV grid),
   within ``range_m`` and within ``fov_deg`` of the sensor's +x axis.
2. *Occlusion*: :func:`freealign.sim.occlusion.visible_fraction` (with ``occlusion`` off,
   every box in the field of view counts as fully visible).
3. *Misses*: a box is detected with probability ``recall_max * f(visibility) * g(distance)``
   (``f`` ramps from 0 at ``min_visible_fraction`` to 1 at ``full_visible_fraction``; ``g`` is a
   logistic fall-off at ``recall_half_range_m``), and when its score clears
   ``score_threshold``.
4. *Noise*, growing with distance ``d`` (m): centre ``N(0, s(d))`` per axis with
   ``s(d) = centre_noise_m * (1 + d / noise_growth_range_m)``; heading Laplace with scale
   ``heading_noise_deg * (1 + d / heading_growth_range_m)``; a heading flipped by pi with
   ``flip_probability``; sizes Gaussian; class confusion.
5. *False positives*: Poisson(``false_positives_per_frame``) boxes of car-like size, uniform
   over the sensed area, with low scores.
6. *Scores*: ``sigmoid(N(score_logit_near - score_logit_slope_per_m * d
   - score_logit_occlusion * (1 - visibility), score_logit_std))``.

The defaults are calibrated to the V2X-Sim detector of the V2X-Sim export (docs/datasets.md) (README there): centre
error median 0.08 m and 90th percentile 0.14 m (per-axis Rayleigh-like errors, 1.7x larger at
35 m than at 5 m as measured there), heading error modulo pi median 1.4 deg and 95th percentile
5.6 deg (a Laplace), flips 1.5 %, recall 0.97 inside its 64 m x 64 m grid, 1.3 false positives
per frame with scores around 0.3, true-positive scores falling from 0.95 near to 0.56 at 35 m.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from freealign._validation import as_boxes, check_positive
from freealign.geometry import wrap_angle
from freealign.sim.occlusion import visible_fraction

__all__ = ["Detections", "SensorModel", "detect", "in_field_of_view"]


@dataclass(frozen=True, kw_only=True)
class SensorModel:
    """What an agent's sensor and detector can see and how well (units in the names).

    Attributes:
        range_m: BEV distance limit (m) from the sensor.
        bev_limits_m: ``(x_min, x_max, y_min, y_max)`` of the detector's grid in the sensor
            frame (m), or None for no box limit.
        fov_deg: horizontal field of view (deg) centred on +x; 360 for a spinning lidar.
        recall_max: detection probability of a fully visible, near object.
        recall_half_range_m: distance (m) at which range alone halves the recall; None: no
            range fall-off (beyond ``range_m``/``bev_limits_m``).
        recall_falloff_m: width (m) of that logistic fall-off.
        min_visible_fraction, full_visible_fraction: visibility ramp of the recall.
        target_height_fraction: aim point for the occlusion test (fraction of the height).
        occlusion: whether boxes hidden behind others are missed (False: every box in the field
            of view is fully visible, the misses come from the other terms alone).
        n_rays: occlusion rays per box.
        centre_noise_m: per-axis centre noise (m) at distance 0.
        noise_growth_range_m: the centre noise doubles at this distance (m).
        z_noise_m: noise of the centre height (m).
        size_noise_m: ``(length, width, height)`` noise (m).
        heading_noise_deg: Laplace scale of the heading error (deg) at distance 0.
        heading_growth_range_m: the heading scale doubles at this distance (m).
        flip_probability: probability that a detection's heading is off by pi.
        label_confusion: probability that a detection gets the other class.
        false_positives_per_frame: mean number of false positives.
        score_threshold: detections scoring lower are dropped (as a detector's threshold).
        score_logit_near, score_logit_slope_per_m, score_logit_occlusion, score_logit_std:
            true-positive score model (logits).
        false_positive_logit_mean, false_positive_logit_std: false-positive score model.
    """

    range_m: float = 70.0
    bev_limits_m: tuple[float, float, float, float] | None = (-32.0, 32.0, -32.0, 32.0)
    fov_deg: float = 360.0
    recall_max: float = 0.97
    recall_half_range_m: float | None = None
    recall_falloff_m: float = 8.0
    min_visible_fraction: float = 0.15
    full_visible_fraction: float = 0.5
    target_height_fraction: float = 0.5
    occlusion: bool = True
    n_rays: int = 12
    centre_noise_m: float = 0.045
    noise_growth_range_m: float = 40.0
    z_noise_m: float = 0.06
    size_noise_m: tuple[float, float, float] = (0.16, 0.06, 0.056)
    heading_noise_deg: float = 1.7
    heading_growth_range_m: float = 150.0
    flip_probability: float = 0.015
    label_confusion: float = 0.005
    false_positives_per_frame: float = 1.3
    score_threshold: float = 0.2
    score_logit_near: float = 3.45
    score_logit_slope_per_m: float = 0.09
    score_logit_occlusion: float = 1.5
    score_logit_std: float = 1.0
    false_positive_logit_mean: float = -0.9
    false_positive_logit_std: float = 0.6

    def __post_init__(self) -> None:
        positive = ("range_m", "fov_deg", "recall_falloff_m", "noise_growth_range_m",
                    "heading_growth_range_m", "score_logit_std", "false_positive_logit_std")
        for name in positive:
            check_positive(name, getattr(self, name))
        for name in ("recall_max", "flip_probability", "label_confusion", "score_threshold"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"{name}: expected a probability in [0, 1], got {value!r}")
        if not 0.0 <= self.min_visible_fraction < self.full_visible_fraction <= 1.0:
            raise ValueError("expected 0 <= min_visible_fraction < full_visible_fraction <= 1, "
                             f"got {self.min_visible_fraction}, {self.full_visible_fraction}")
        if self.bev_limits_m is not None:
            x0, x1, y0, y1 = self.bev_limits_m
            if not (x0 < x1 and y0 < y1):
                raise ValueError(f"bev_limits_m: expected (x_min, x_max, y_min, y_max) with "
                                 f"min < max, got {self.bev_limits_m}")
        for name in ("centre_noise_m", "z_noise_m", "heading_noise_deg",
                     "false_positives_per_frame"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name}: expected >= 0, got {getattr(self, name)!r}")
        if min(self.size_noise_m) < 0:
            raise ValueError(f"size_noise_m: expected values >= 0, got {self.size_noise_m}")

    def centre_sigma_m(self, distance_m: ArrayLike) -> NDArray[np.float64]:
        """Per-axis centre noise (m) at BEV distance ``distance_m`` (m)."""
        d = np.asarray(distance_m, dtype=np.float64)
        return self.centre_noise_m * (1.0 + d / self.noise_growth_range_m)


@dataclass(frozen=True)
class Detections:
    """One agent's detector output in its sensor frame.

    Attributes:
        boxes: ``(D, 7)`` detected boxes.
        scores: ``(D,)`` confidences in ``(0, 1)``, highest first.
        labels: ``(D,)`` classes.
        source: ``(D,)`` row of the true box each detection came from, -1 for false positives.
        visibility: ``(G,)`` visible fraction of every input box (0 outside the field of view).
    """

    boxes: NDArray[np.float64]
    scores: NDArray[np.float64]
    labels: NDArray[np.int64]
    source: NDArray[np.int64]
    visibility: NDArray[np.float64]


def in_field_of_view(centres: ArrayLike, model: SensorModel) -> NDArray[np.bool_]:
    """``(N,)``: whether ``(N, 2)`` BEV centres (m, sensor frame) lie in the sensed area."""
    P = np.asarray(centres, dtype=np.float64).reshape(-1, 2)
    d = np.hypot(P[:, 0], P[:, 1])
    ok = d <= model.range_m
    if model.bev_limits_m is not None:
        x0, x1, y0, y1 = model.bev_limits_m
        ok &= (P[:, 0] >= x0) & (P[:, 0] <= x1) & (P[:, 1] >= y0) & (P[:, 1] <= y1)
    if model.fov_deg < 360.0:
        az = np.degrees(np.abs(np.arctan2(P[:, 1], P[:, 0])))
        ok &= az <= model.fov_deg / 2.0
    return ok


def _sample_area(n: int, model: SensorModel, rng: np.random.Generator) -> NDArray[np.float64]:
    """``(n, 2)`` points uniform over the sensed area (rejection sampling)."""
    r = model.range_m
    x0, x1, y0, y1 = model.bev_limits_m if model.bev_limits_m is not None else (-r, r, -r, r)
    x0, x1, y0, y1 = max(x0, -r), min(x1, r), max(y0, -r), min(y1, r)
    out = np.zeros((0, 2))
    for _ in range(50):
        if len(out) >= n:
            break
        cand = np.column_stack([rng.uniform(x0, x1, 4 * n + 8), rng.uniform(y0, y1, 4 * n + 8)])
        cand = cand[in_field_of_view(cand, model) & (np.hypot(cand[:, 0], cand[:, 1]) > 3.0)]
        out = np.concatenate([out, cand])
    return out[:n]


def _sigmoid(x: NDArray[np.float64]) -> NDArray[np.float64]:
    return 1.0 / (1.0 + np.exp(-x))


def detect(
    boxes: ArrayLike,
    labels: ArrayLike,
    model: SensorModel,
    rng: np.random.Generator,
) -> Detections:
    """Simulate the detector of one agent.

    Args:
        boxes: ``(G, 7)`` true boxes in the sensor frame (z relative to the sensor).
        labels: ``(G,)`` their classes (1 vehicle, 2 other).
        model: the sensor and detector model.
        rng: the random generator (consumed).

    Returns:
        :class:`Detections`, sorted by score, highest first.
    """
    B = as_boxes(boxes, "boxes")
    L = np.asarray(labels, dtype=np.int64).reshape(-1)
    if len(L) != len(B):
        raise ValueError(f"labels: expected {len(B)} values, got {len(L)}")
    visibility = np.zeros(len(B))
    fov = in_field_of_view(B[:, :2], model)
    idx = np.flatnonzero(fov)
    if len(idx) and not model.occlusion:
        visibility[idx] = 1.0
    elif len(idx):
        # occluders may sit just outside the field of view: use every box within range
        near = np.flatnonzero(np.hypot(B[:, 0], B[:, 1]) <= model.range_m + 10.0)
        vis = visible_fraction(B[near], n_rays=model.n_rays,
                               target_height_fraction=model.target_height_fraction)
        visibility[near] = vis
        visibility[~fov] = 0.0
    d = np.hypot(B[idx, 0], B[idx, 1])
    v = visibility[idx]
    ramp = np.clip((v - model.min_visible_fraction)
                   / (model.full_visible_fraction - model.min_visible_fraction), 0.0, 1.0)
    p = model.recall_max * ramp
    if model.recall_half_range_m is not None:
        p = p * _sigmoid((model.recall_half_range_m - d) / model.recall_falloff_m)
    logit = rng.normal(model.score_logit_near - model.score_logit_slope_per_m * d
                       - model.score_logit_occlusion * (1.0 - v), model.score_logit_std)
    score = _sigmoid(logit)
    hit = (rng.random(len(idx)) < p) & (score >= model.score_threshold)
    src, d, score = idx[hit], d[hit], score[hit]
    det = B[src].copy()
    k = len(src)
    sigma = model.centre_sigma_m(d)
    det[:, 0:2] += rng.normal(0.0, 1.0, (k, 2)) * sigma[:, None]
    det[:, 2] += rng.normal(0.0, model.z_noise_m, k)
    det[:, 3:6] = np.maximum(det[:, 3:6] + rng.normal(0.0, 1.0, (k, 3))
                             * np.asarray(model.size_noise_m), 0.2)
    b = np.radians(model.heading_noise_deg) * (1.0 + d / model.heading_growth_range_m)
    det[:, 6] += rng.laplace(0.0, 1.0, k) * b
    det[:, 6] += np.pi * (rng.random(k) < model.flip_probability)
    det[:, 6] = wrap_angle(det[:, 6])
    det_labels = L[src].copy()
    confused = rng.random(k) < model.label_confusion
    det_labels[confused] = np.where(det_labels[confused] == 1, 2, 1)

    n_fp = int(rng.poisson(model.false_positives_per_frame))
    fp_xy = _sample_area(n_fp, model, rng)
    n_fp = len(fp_xy)
    fp = np.zeros((n_fp, 7))
    fp[:, :2] = fp_xy
    ground_z = float(np.median(B[:, 2] - B[:, 5] / 2.0)) if len(B) else -1.8
    fp[:, 3] = rng.uniform(1.5, 4.8, n_fp)
    fp[:, 4] = rng.uniform(0.8, 2.0, n_fp)
    fp[:, 5] = rng.uniform(1.0, 1.8, n_fp)
    fp[:, 2] = ground_z + fp[:, 5] / 2.0
    fp[:, 6] = rng.uniform(-np.pi, np.pi, n_fp)
    fp_logit = rng.normal(model.false_positive_logit_mean, model.false_positive_logit_std, n_fp)
    fp_score = np.maximum(_sigmoid(fp_logit), model.score_threshold)
    fp_labels = np.where(rng.random(n_fp) < 0.85, 1, 2).astype(np.int64)

    boxes_out = np.concatenate([det, fp]).reshape(-1, 7)
    scores_out = np.concatenate([score, fp_score])
    order = np.argsort(-scores_out, kind="stable")
    return Detections(
        boxes=boxes_out[order],
        scores=scores_out[order],
        labels=np.concatenate([det_labels, fp_labels]).astype(np.int64)[order],
        source=np.concatenate([src, -np.ones(n_fp, dtype=np.int64)]).astype(np.int64)[order],
        visibility=visibility,
    )
