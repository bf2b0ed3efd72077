"""Learned edge features for MASS (FreeAlign step 2, docs/design.md section 1).

An EdgeGAT network (:mod:`freealign.gnn.layers`, DGL ``EGATConv`` equations, dense and masked)
maps each salient-object graph's frame-invariant inputs (:mod:`freealign.gnn.features`) to an
edge-feature tensor W ``(N, N, k)``; it is trained with the paper's contrastive loss
(:mod:`freealign.gnn.loss`, :mod:`freealign.gnn.train`, ``freealign train``) and MASS tests
``||W_ego[i, u] - W_collab[j, v]||`` against a calibrated threshold
(:mod:`freealign.gnn.calibrate`) when ``MassConfig(feature_test=load_pretrained())``.

The trained weights ship in the package (``freealign/weights/gnn.npz`` with ``gnn.json``, the
record of data, command, seed and validation). Loading them and inference are numpy
(:class:`LearnedEdgeFeatures`); torch is needed to train only (``pip install
'freealign[train]'``). Nothing here imports torch.
"""

from __future__ import annotations

import functools
import json
from importlib import resources
from pathlib import Path

from freealign._weights import load_state
from freealign.gnn.features import edge_inputs, feature_record, node_inputs
from freealign.gnn.model import GnnArchitecture, LearnedEdgeFeatures

__all__ = [
    "GnnArchitecture",
    "LearnedEdgeFeatures",
    "edge_inputs",
    "load_pretrained",
    "node_inputs",
    "weights_path",
]

_WEIGHTS = "gnn.npz"


def weights_path() -> Path:
    """Path of the shipped weights ``freealign/weights/gnn.npz``."""
    return Path(str(resources.files("freealign").joinpath("weights", _WEIGHTS)))


@functools.lru_cache(maxsize=4)
def _load(path: str) -> LearnedEdgeFeatures:
    weights = Path(path)
    record_file = weights.with_suffix(".json")
    if not weights.is_file() or not record_file.is_file():
        raise FileNotFoundError(f"GNN weights not found: expected {weights} and {record_file} "
                                "(train them with `freealign train --out PATH`)")
    record = json.loads(record_file.read_text())
    if record.get("features") != feature_record():
        raise ValueError(f"{record_file}: the weights were trained on other inputs "
                         f"({record.get('features')}) than this module computes "
                         f"({feature_record()}); retrain them")
    arch = GnnArchitecture(**record["architecture"])
    state = load_state(weights)
    return LearnedEdgeFeatures(arch, state, float(record["threshold"]), record)


def load_pretrained(path: str | Path | None = None, *,
                    threshold: float | None = None) -> LearnedEdgeFeatures:
    """The trained edge-feature test, from the shipped weights (or ``path`` and the ``.json``
    record beside it), offline; cached per path. Use it as
    ``MassConfig(feature_test=load_pretrained())``.

    Args:
        path: an ``.npz`` file of weights written by ``freealign train`` (None: the shipped
            one).
        threshold: overrides the calibrated threshold of the record.

    Raises:
        FileNotFoundError: the weights or their record are missing.
        ValueError: the file is not an ``.npz`` of weights, the weights do not fit the
            record's architecture, or the record's input constants differ from this module's.
    """
    loaded = _load(str(Path(path) if path is not None else weights_path()))
    return loaded if threshold is None else loaded.with_threshold(threshold)
