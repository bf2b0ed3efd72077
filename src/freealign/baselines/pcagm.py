"""PCA-GM (Wang et al., TPAMI 2020) trained from scratch as a learned-matcher baseline.

The network is pygmtools' ``pca_gm`` on the pytorch backend, always built with
``pretrain=False`` (pygmtools' own pretrained weights are for image keypoints and are never
downloaded). It is trained here with pygmtools' permutation loss on simulated pairs and its
weights ship with the package (``freealign/weights/pcagm.npz``, with ``pcagm.json`` recording the
architecture, the training data, the command, the seed and the validation results).

Inputs of the network, SE(2)-invariant only (never absolute positions):

* node features ``(N, F)`` (:func:`node_features`): log box size ``l, w, h`` relative to a car,
  the sorted distances to the ``N_NEAREST`` nearest other boxes, and a soft histogram of the
  distances of all the node's edges;
* adjacency ``(N, N)`` (:func:`adjacency`): ``exp(-d_ij / ADJACENCY_SCALE_M)`` off the diagonal.

:func:`pcagm_align` then follows the classic baselines of :mod:`freealign.baselines.graph_matching`: node
cap, label / size candidates, Hungarian on the network's doubly-stochastic output, RANSAC, and
the same minimal acceptance (at least 3 inliers within 1 m), i.e. **no safety test beyond
that**.

torch and pygmtools (``pip install 'freealign[baselines]'``) are imported on first use; the
weights are read with numpy. Nothing here changes torch's thread settings: the command line and
the benchmarks run torch on one thread (docs/design.md section 5).
"""

from __future__ import annotations

import functools
import json
import logging
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from freealign._weights import load_state
from freealign.align import AlignResult
from freealign.baselines.graph_matching import (
    GraphMatchingConfig,
    check_config,
    fit_assignment,
    prepare,
)

if TYPE_CHECKING:
    import torch

__all__ = [
    "ADJACENCY_SCALE_M",
    "HISTOGRAM_BINS_M",
    "N_FEATURES",
    "N_NEAREST",
    "PcaGmArchitecture",
    "adjacency",
    "load_pcagm",
    "match_scores",
    "node_features",
    "pcagm_align",
    "weights_path",
]

log = logging.getLogger(__name__)

N_NEAREST = 8
"""Sorted distances to this many nearest other boxes are node features."""
HISTOGRAM_BINS_M = np.arange(2.5, 80.0, 5.0)
"""Centres (m) of the soft edge-length histogram (16 bins, 5 m apart)."""
HISTOGRAM_WIDTH_M = 2.5
"""Standard deviation (m) of each soft histogram bin."""
DISTANCE_SCALE_M = 30.0
"""Distances enter the features divided by this (m); a missing neighbour is 3 (90 m)."""
ADJACENCY_SCALE_M = 20.0
"""Adjacency decay length (m)."""
CAR_SIZE_M = np.array([4.5, 1.9, 1.6])
"""Reference box size (l, w, h) of the size features (m)."""
N_FEATURES = 3 + N_NEAREST + len(HISTOGRAM_BINS_M)
"""Node feature width F."""

_WEIGHTS = "pcagm.npz"
_RECORD = "pcagm.json"


@dataclass(frozen=True, kw_only=True)
class PcaGmArchitecture:
    """The network's shape and its Sinkhorn settings (stored with the weights).

    Attributes:
        in_channel: node feature width (``N_FEATURES``).
        hidden_channel, out_channel: embedding widths.
        num_layers: graph-convolution layers (>= 2; the second last has the cross-graph step).
        sk_max_iter: Sinkhorn iterations.
        sk_tau: Sinkhorn temperature (lower is sharper).
    """

    in_channel: int = N_FEATURES
    hidden_channel: int = 64
    out_channel: int = 64
    num_layers: int = 2
    sk_max_iter: int = 20
    sk_tau: float = 0.05


# --------------------------------------------------------------------------------------------
# invariant graph inputs


def node_features(boxes: NDArray[np.float64]) -> NDArray[np.float32]:
    """SE(2)-invariant node features ``(N, F)`` of ``(N, 7)`` boxes, ``F = N_FEATURES``.

    Columns: ``log(l, w, h / CAR_SIZE_M)`` (3); the distances to the ``N_NEAREST`` nearest
    other box centres, ascending, over ``DISTANCE_SCALE_M`` (3.0 where there are fewer boxes);
    the soft histogram of the node's edge lengths (Gaussian bins at ``HISTOGRAM_BINS_M``, width
    ``HISTOGRAM_WIDTH_M``), divided by 4.
    """
    n = len(boxes)
    out = np.zeros((n, N_FEATURES), dtype=np.float32)
    if n == 0:
        return out
    out[:, :3] = np.log(boxes[:, 3:6] / CAR_SIZE_M)
    c = boxes[:, :2]
    d = np.linalg.norm(c[:, None] - c[None], axis=2)
    np.fill_diagonal(d, np.inf)
    near = np.full((n, N_NEAREST), 3.0)
    k = min(N_NEAREST, n - 1)
    if k > 0:
        near[:, :k] = np.minimum(np.sort(d, axis=1)[:, :k] / DISTANCE_SCALE_M, 3.0)
    out[:, 3:3 + N_NEAREST] = near
    bins = np.exp(-0.5 * ((d[:, :, None] - HISTOGRAM_BINS_M) / HISTOGRAM_WIDTH_M) ** 2)
    out[:, 3 + N_NEAREST:] = bins.sum(axis=1) / 4.0
    return out


def adjacency(boxes: NDArray[np.float64]) -> NDArray[np.float32]:
    """Weighted adjacency ``(N, N)``: ``exp(-d_ij / ADJACENCY_SCALE_M)``, zero diagonal."""
    c = boxes[:, :2]
    d = np.linalg.norm(c[:, None] - c[None], axis=2)
    A = np.exp(-d / ADJACENCY_SCALE_M)
    np.fill_diagonal(A, 0.0)
    return A.astype(np.float32)


# --------------------------------------------------------------------------------------------
# network


def _build_network(arch: PcaGmArchitecture) -> torch.nn.Module:
    import pygmtools

    # pretrain=False: a fresh network, nothing is downloaded
    return pygmtools.utils.get_network(
        pygmtools.pca_gm, in_channel=arch.in_channel, hidden_channel=arch.hidden_channel,
        out_channel=arch.out_channel, num_layers=arch.num_layers, pretrain=False,
        backend="pytorch")


def _forward(network: torch.nn.Module, arch: PcaGmArchitecture, feat1, feat2, A1, A2, n1, n2):
    import pygmtools

    return pygmtools.pca_gm(feat1, feat2, A1, A2, n1, n2, network=network, pretrain=False,
                            sk_max_iter=arch.sk_max_iter, sk_tau=arch.sk_tau,
                            backend="pytorch")


def weights_path() -> Path:
    """Path of the shipped weights ``freealign/weights/pcagm.npz`` (may not exist in a
    checkout that has not trained them)."""
    return Path(str(resources.files("freealign").joinpath("weights", _WEIGHTS)))


def _feature_record() -> dict:
    """The feature constants, as stored with the weights."""
    return {"n_nearest": N_NEAREST, "histogram_bins_m": HISTOGRAM_BINS_M.tolist(),
            "histogram_width_m": HISTOGRAM_WIDTH_M, "distance_scale_m": DISTANCE_SCALE_M,
            "adjacency_scale_m": ADJACENCY_SCALE_M, "car_size_m": CAR_SIZE_M.tolist(),
            "nearest_clip": 3.0}


@dataclass(frozen=True)
class _Loaded:
    network: Any
    arch: PcaGmArchitecture


@functools.lru_cache(maxsize=4)
def _load(path: str) -> _Loaded:
    import torch

    weights = Path(path)
    record_file = weights.with_suffix(".json")
    if not weights.is_file() or not record_file.is_file():
        raise FileNotFoundError(
            f"PCA-GM weights not found: expected {weights} and {record_file} (train them "
            "with freealign.baselines.pcagm_train.train_pcagm)")
    record = json.loads(record_file.read_text())
    if "features" in record and record["features"] != _feature_record():
        raise ValueError(f"{record_file}: the weights were trained on other node features "
                         f"({record['features']}) than this module computes "
                         f"({_feature_record()}); retrain them")
    arch = PcaGmArchitecture(**record["architecture"])
    network = _build_network(arch)
    state = load_state(weights)
    network.load_state_dict({k: torch.from_numpy(v) for k, v in state.items()})
    network.eval()
    return _Loaded(network, arch)


def load_pcagm(path: str | Path | None = None) -> tuple[Any, PcaGmArchitecture]:
    """The trained network (``torch.nn.Module`` in eval mode) and its architecture, from the
    shipped weights (or ``path`` and the ``.json`` record beside it). Cached per path; works
    offline.

    Raises:
        FileNotFoundError: the weights or their record are missing.
        ValueError: the record's feature constants differ from this module's.
    """
    loaded = _load(str(Path(path) if path is not None else weights_path()))
    return loaded.network, loaded.arch


def match_scores(network: Any, arch: PcaGmArchitecture, ego_boxes: NDArray[np.float64],
                 collab_boxes: NDArray[np.float64]) -> NDArray[np.float64]:
    """The network's doubly-stochastic matching matrix ``(N, M)`` for ``(N, 7)`` ego and
    ``(M, 7)`` collaborator boxes (higher is more alike)."""
    import torch

    with torch.no_grad():
        X = _forward(network, arch,
                     torch.from_numpy(node_features(ego_boxes))[None],
                     torch.from_numpy(node_features(collab_boxes))[None],
                     torch.from_numpy(adjacency(ego_boxes))[None],
                     torch.from_numpy(adjacency(collab_boxes))[None],
                     torch.tensor([len(ego_boxes)]), torch.tensor([len(collab_boxes)]))
    return X[0].numpy().astype(np.float64)


def pcagm_align(
    ego_boxes: ArrayLike,
    collab_boxes: ArrayLike,
    *,
    ego_scores: ArrayLike | None = None,
    collab_scores: ArrayLike | None = None,
    ego_labels: ArrayLike | None = None,
    collab_labels: ArrayLike | None = None,
    config: GraphMatchingConfig | None = None,
    weights: str | Path | None = None,
) -> AlignResult:
    """Align by the trained PCA-GM: node cap and candidates as in
    :func:`freealign.baselines.graph_matching.graph_matching_align`, the network's matching matrix,
    Hungarian, RANSAC, at least ``min_inliers`` inliers within ``inlier_threshold_m``.

    Args:
        ego_boxes: ``(N, 7)`` ``[x, y, z, l, w, h, yaw]`` in the ego's frame (m, rad).
        collab_boxes: ``(M, 7)`` in the collaborator's frame.
        ego_scores, collab_scores: optional ``(N,)`` / ``(M,)`` confidences (node cap only).
        ego_labels, collab_labels: optional ``(N,)`` / ``(M,)`` integer classes.
        config: :class:`~freealign.baselines.graph_matching.GraphMatchingConfig` (``sigma_m`` and
            ``max_iterations`` are unused).
        weights: an ``.npz`` file with its ``.json`` record; the shipped weights by default.

    Returns:
        :class:`~freealign.align.AlignResult`, see
        :func:`freealign.baselines.graph_matching.fit_assignment`.

    Raises:
        ValueError: bad boxes, scores, labels or config.
        FileNotFoundError: no weights.
    """
    cfg = check_config(config)
    sub = prepare(ego_boxes, collab_boxes, ego_scores, collab_scores, ego_labels,
                  collab_labels, cfg)
    if isinstance(sub, AlignResult):
        return sub
    network, arch = load_pcagm(weights)
    X = match_scores(network, arch, sub.ego, sub.collab)
    return fit_assignment(X, sub.candidates, sub.ego[:, :2], sub.collab[:, :2],
                          sub.ego_index, sub.collab_index, cfg)
