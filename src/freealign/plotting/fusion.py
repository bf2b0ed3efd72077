"""The paper's qualitative figure: the ego's view, a collaborator's view, and fused results,
each against its ground truth (matplotlib ``Figure``, imported lazily, no pyplot).

Every panel's layers carry a ``gid`` so tests can find them: ``gt`` (ground-truth footprints,
green outlines), ``own`` (the panel agent's own detections), ``collab`` (detections a
collaborator contributed to a fused panel).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from freealign._validation import as_boxes
from freealign.geometry import box_corners_bev

if TYPE_CHECKING:
    from matplotlib.figure import Figure

__all__ = ["FusionPanel", "plot_fusion", "save_fusion_plot"]

_GT = "#2ca02c"
_OWN = "#1f5fbf"
_COLLAB = "#e07b00"


@dataclass(frozen=True)
class FusionPanel:
    """One panel: boxes in one agent's frame.

    Attributes:
        title: the panel's caption.
        boxes: ``(N, 7)`` detections to draw.
        gt_boxes: ``(G, 7)`` ground truth in the same frame.
        source: ``(N,)`` int, 0 for the panel agent's own boxes, > 0 for a collaborator's
            (None: all own).
        agents: ``(K, 3)`` ``(x, y, yaw)`` of agents to mark (m, rad), the panel agent first.
    """

    title: str
    boxes: NDArray[np.float64]
    gt_boxes: NDArray[np.float64]
    source: NDArray[np.int64] | None = None
    agents: NDArray[np.float64] = field(default_factory=lambda: np.zeros((1, 3)))


def _draw(ax, panel: FusionPanel, limits_m: Sequence[float] | None) -> None:
    from matplotlib.collections import PolyCollection

    boxes = as_boxes(panel.boxes, "boxes")
    gt = as_boxes(panel.gt_boxes, "gt_boxes")
    source = (np.zeros(len(boxes), dtype=np.int64) if panel.source is None
              else np.asarray(panel.source))
    if source.shape != (len(boxes),):
        raise ValueError(f"source: expected ({len(boxes)},), got {source.shape}")
    if len(gt):
        ax.add_collection(PolyCollection(box_corners_bev(gt), facecolors="none",
                                         edgecolors=_GT, linewidths=1.6, gid="gt"))
    for gid, mask, colour in (("own", source == 0, _OWN), ("collab", source > 0, _COLLAB)):
        if mask.any():
            ax.add_collection(PolyCollection(box_corners_bev(boxes[mask]), facecolors=colour,
                                             alpha=0.45, edgecolors=colour, linewidths=0.8,
                                             gid=gid))
    agents = np.asarray(panel.agents, dtype=np.float64).reshape(-1, 3)
    for k, (x, y, yaw) in enumerate(agents):
        ax.plot([x], [y], marker="*", markersize=13 if k == 0 else 10,
                color=_OWN if k == 0 else _COLLAB, markeredgecolor="k")
        ax.arrow(x, y, 4 * np.cos(yaw), 4 * np.sin(yaw), width=0.4, color="k")
    ax.set_title(panel.title, fontsize=9)
    ax.set_aspect("equal")
    if limits_m is not None:
        ax.set_xlim(limits_m[0], limits_m[1])
        ax.set_ylim(limits_m[2], limits_m[3])
    else:
        shown = gt if len(gt) else boxes  # the view follows the ground truth
        pts = np.concatenate([box_corners_bev(shown).reshape(-1, 2), agents[:1, :2]])
        lo, hi = pts.min(axis=0) - 5, pts.max(axis=0) + 5
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.grid(alpha=0.25)


def plot_fusion(panels: Sequence[FusionPanel], *, limits_m: Sequence[float] | None = None,
                title: str = "") -> Figure:
    """A row of BEV panels (ground truth outlined in green, own boxes blue, collaborators'
    boxes orange); ``limits_m`` ``(x_min, x_max, y_min, y_max)`` fixes every panel's view
    (default: each panel's ground truth and its agent, 5 m margin)."""
    from matplotlib.figure import Figure
    from matplotlib.patches import Patch

    if not panels:
        raise ValueError("panels: expected at least one panel, got none")
    fig = Figure(figsize=(4.6 * len(panels), 5.0), layout="constrained")
    axes = np.atleast_1d(fig.subplots(1, len(panels)))
    for ax, panel in zip(axes, panels, strict=True):
        _draw(ax, panel, limits_m)
    fig.legend(handles=[Patch(facecolor="none", edgecolor=_GT, label="ground truth"),
                        Patch(facecolor=_OWN, alpha=0.45, label="own detections"),
                        Patch(facecolor=_COLLAB, alpha=0.45, label="collaborators' detections")],
               loc="outside lower center", ncol=3, fontsize="small")
    if title:
        fig.suptitle(title)
    return fig


def save_fusion_plot(path: str | Path, panels: Sequence[FusionPanel], *,
                     limits_m: Sequence[float] | None = None, title: str = "") -> Path:
    """:func:`plot_fusion` saved as an image (format from the suffix); returns the path."""
    path = Path(path)
    plot_fusion(panels, limits_m=limits_m, title=title).savefig(path, dpi=110)
    return path
