"""Bird's-eye-view pictures of an alignment (matplotlib, imported lazily, no pyplot).

The figure is built on :class:`matplotlib.figure.Figure` directly, so no GUI backend is touched
and nothing is shown: save it (``fig.savefig`` renders with Agg) or use
:func:`save_alignment_plot`.

Every layer carries a ``gid`` so callers and tests can find it:

========================  =========================================================  ==========
gid                       what                                                       artist
========================  =========================================================  ==========
``ego_boxes``             ego footprints, ego frame                                  PolyCollection
``collab_raw``            collaborator footprints in its own frame, as-is (faded)    PolyCollection
``collab_aligned``        collaborator footprints under ``result.transform``         PolyCollection
                          (only when ``result.success``)
``collab_true``           collaborator footprints under ``T_true`` (if given)        PolyCollection
``correspondences``       matched ego centre -> aligned collaborator centre          LineCollection
                          (only when ``result.success``)
``subgraph_edges``        edges of the common subgraph among matched ego centres     LineCollection
                          (only when ``result.success``)
========================  =========================================================  ==========
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike, NDArray

from freealign._validation import as_boxes
from freealign.geometry import box_corners_bev, pose_error, transform_boxes

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

    from freealign.align import AlignResult

__all__ = ["plot_alignment", "save_alignment_plot"]

_EGO = "#1f5fbf"
_COLLAB = "#e07b00"
_TRUE = "#2ca02c"
_MATCH = "#c8102e"


def _describe(result: AlignResult, T_true: NDArray | None) -> str:
    if not result.success:
        return f"rejected: {result.reason}"
    T = np.asarray(result.transform, dtype=np.float64)
    yaw = float(np.degrees(np.arctan2(T[1, 0], T[0, 0])))
    text = (f"aligned: {result.n_matches} matches, x {T[0, 2]:.2f} m, y {T[1, 2]:.2f} m, "
            f"yaw {yaw:.2f} deg")
    if T_true is not None:
        dt, dr = pose_error(T, T_true)
        text += f"\nerror vs truth: {dt:.3f} m, {dr:.3f} deg"
    return text


def plot_alignment(
    ego_boxes: ArrayLike,
    collab_boxes: ArrayLike,
    result: AlignResult,
    *,
    T_true: ArrayLike | None = None,
    ax: Axes | None = None,
    title: str | None = None,
) -> Figure:
    """Draw the ego's boxes, the collaborator's boxes before and after alignment, and the match.

    Args:
        ego_boxes: ``(N, 7)`` ``[x, y, z, l, w, h, yaw]`` in the ego's frame (m, rad).
        collab_boxes: ``(M, 7)`` in the collaborator's frame; drawn faded as given, and, when
            ``result.success``, moved into the ego frame by ``result.transform``.
        result: the :class:`~freealign.align.AlignResult` of aligning these two box sets. Its
            ``matches`` ``(K, 2)`` (ego index, collaborator index) are highlighted only when it
            succeeded: a line per match between the ego centre and the aligned collaborator
            centre, and the ``K (K - 1) / 2`` subgraph edges among the matched ego centres.
        T_true: optional true ``(3, 3)`` ``T_ego_from_collab``; the collaborator's boxes are then
            also outlined where the truth puts them and the title reports the pose error.
        ax: axes to draw into; a new figure (9 x 7 in) is made when None.
        title: a first title line; the outcome ("aligned: ..." or "rejected: <reason>") is
            always added below it.

    Returns:
        The :class:`matplotlib.figure.Figure` holding the axes (x and y in metres, equal aspect,
        legend outside the data area on the right).

    Raises:
        ValueError: boxes not ``(N, 7)`` or not finite, ``T_true`` not ``(3, 3)``.
    """
    from matplotlib.collections import LineCollection, PolyCollection
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D

    ego = as_boxes(ego_boxes, "ego_boxes")
    collab = as_boxes(collab_boxes, "collab_boxes")
    truth = None
    if T_true is not None:
        truth = np.asarray(T_true, dtype=np.float64)
        if truth.shape != (3, 3):
            raise ValueError(f"T_true: expected a (3, 3) SE(2) matrix, got shape {truth.shape}")
    own_figure = ax is None
    if ax is None:
        fig = Figure(figsize=(10.0, 7.0), layout="constrained")
        ax = fig.add_subplot()
    else:
        fig = ax.figure

    extent: list[NDArray[np.float64]] = [np.zeros((1, 2))]

    def boxes_layer(boxes: NDArray, gid: str, label: str, **style) -> None:
        corners = box_corners_bev(boxes)
        layer = PolyCollection(list(corners), label=label, **style)
        layer.set_gid(gid)
        ax.add_collection(layer)
        extent.append(corners.reshape(-1, 2))

    boxes_layer(collab, "collab_raw", f"collaborator, own frame ({len(collab)})",
                facecolors="none", edgecolors=_COLLAB, linewidths=0.8, linestyles="--",
                alpha=0.35, zorder=1)
    if truth is not None:
        boxes_layer(transform_boxes(truth, collab), "collab_true", "collaborator, true pose",
                    facecolors="none", edgecolors=_TRUE, linewidths=2.2, alpha=0.6, zorder=2)
    boxes_layer(ego, "ego_boxes", f"ego ({len(ego)})", facecolors=_EGO, edgecolors=_EGO,
                linewidths=1.0, alpha=0.45, zorder=3)

    origin_handles = [Line2D([], [], marker="*", color=_EGO, markersize=12, linestyle="none",
                             label="ego agent")]
    ax.plot([0.0], [0.0], marker="*", color=_EGO, markersize=12, zorder=6)
    if truth is not None:
        ax.plot([truth[0, 2]], [truth[1, 2]], marker="x", color=_TRUE, markersize=10,
                markeredgewidth=2, zorder=6)
        origin_handles.append(Line2D([], [], marker="x", color=_TRUE, markersize=10,
                                     markeredgewidth=2, linestyle="none",
                                     label="collaborator agent, true"))
        extent.append(truth[None, :2, 2])

    if result.success:
        T = np.asarray(result.transform, dtype=np.float64)
        aligned = transform_boxes(T, collab)
        boxes_layer(aligned, "collab_aligned", f"collaborator, aligned ({len(collab)})",
                    facecolors=_COLLAB, edgecolors=_COLLAB, linewidths=1.0, alpha=0.45,
                    zorder=4)
        matches = np.asarray(result.matches, dtype=np.int64).reshape(-1, 2)
        ego_c = ego[matches[:, 0], :2]
        collab_c = aligned[matches[:, 1], :2]
        iu, ju = np.triu_indices(len(matches), k=1)
        edges = LineCollection(list(np.stack([ego_c[iu], ego_c[ju]], axis=1)),
                               colors=_MATCH, linewidths=0.5, alpha=0.18, zorder=2,
                               label=f"common subgraph edges ({len(iu)})")
        edges.set_gid("subgraph_edges")
        ax.add_collection(edges)
        links = LineCollection(list(np.stack([ego_c, collab_c], axis=1)), colors=_MATCH,
                               linewidths=1.6, zorder=5,
                               label=f"matches ({len(matches)})")
        links.set_gid("correspondences")
        ax.add_collection(links)
        ax.scatter(ego_c[:, 0], ego_c[:, 1], s=14, color=_MATCH, zorder=5)
        ax.plot([T[0, 2]], [T[1, 2]], marker="^", color=_COLLAB, markersize=10, zorder=6)
        origin_handles.append(Line2D([], [], marker="^", color=_COLLAB, markersize=10,
                                     linestyle="none", label="collaborator agent, aligned"))
        extent.append(T[None, :2, 2])

    points = np.concatenate(extent)
    low, high = points.min(axis=0), points.max(axis=0)
    pad = 0.05 * float(max(high - low)) + 3.0
    ax.set_xlim(low[0] - pad, high[0] + pad)
    ax.set_ylim(low[1] - pad, high[1] + pad)
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("x (m), ego frame")
    ax.set_ylabel("y (m), ego frame")
    ax.grid(True, linewidth=0.4, alpha=0.4)
    outcome = _describe(result, truth)
    ax.set_title(outcome if title is None else f"{title}\n{outcome}", fontsize=10)
    handles, _ = ax.get_legend_handles_labels()
    if own_figure:
        fig.legend(handles=handles + origin_handles, loc="outside right upper", fontsize=8,
                   frameon=False)
    else:
        ax.legend(handles=handles + origin_handles, loc="upper left",
                  bbox_to_anchor=(1.01, 1.0), fontsize=8, frameon=False, borderaxespad=0.0)
    return fig


def save_alignment_plot(
    path: str | Path,
    ego_boxes: ArrayLike,
    collab_boxes: ArrayLike,
    result: AlignResult,
    *,
    T_true: ArrayLike | None = None,
    title: str | None = None,
    dpi: int = 150,
) -> Path:
    """Draw :func:`plot_alignment` into a new figure and save it to ``path`` (format from the
    suffix, e.g. ``.png``, ``.pdf``, ``.svg``); returns the path written.

    Raises:
        ValueError: as :func:`plot_alignment`, or a suffix matplotlib cannot write.
        OSError: the file cannot be written.
    """
    path = Path(path)
    fig = plot_alignment(ego_boxes, collab_boxes, result, T_true=T_true, title=title)
    fig.savefig(path, dpi=dpi)
    return path
