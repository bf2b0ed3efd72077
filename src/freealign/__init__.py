"""freealign: relative pose between two agents from the geometry of the objects both see."""

from freealign._version import __version__
from freealign.acceptance import AcceptanceConfig, Evidence
from freealign.align import AlignConfig, AlignResult, align
from freealign.geometry import SE2, boxes_from_corners, se2_from_4x4, se2_to_4x4
from freealign.mass import MassConfig
from freealign.own_box import with_own_box
from freealign.prior import PriorCheck, PriorCheckConfig
from freealign.reasons import ReasonCode
from freealign.temporal import (
    LinkConfig,
    LinkResult,
    LinkTracker,
    TemporalAligner,
    TemporalResult,
    align_temporal,
)

__all__ = [
    "SE2",
    "AcceptanceConfig",
    "AlignConfig",
    "AlignResult",
    "Evidence",
    "LinkConfig",
    "LinkResult",
    "LinkTracker",
    "MassConfig",
    "PriorCheck",
    "PriorCheckConfig",
    "ReasonCode",
    "TemporalAligner",
    "TemporalResult",
    "__version__",
    "align",
    "align_temporal",
    "boxes_from_corners",
    "se2_from_4x4",
    "se2_to_4x4",
    "with_own_box",
]
