"""Stable reason codes: what every ``reason`` string of the library starts with.

A result's ``reason`` is free text for people (``"ambiguous: margin 4.2 nats < 9.0 over a
different transform"``); its :class:`ReasonCode` is the stable, machine-readable part: the
word before the first colon (``"ok"`` has none). :meth:`ReasonCode.of` is the one place that
maps a reason to its code; docs/formats.md ("Reason codes") lists every code.
"""

from __future__ import annotations

import enum

__all__ = ["ReasonCode"]


class ReasonCode(str, enum.Enum):
    """Why a result was accepted or rejected; the value is the reason's leading word.

    A ``str`` subclass: ``ReasonCode.AMBIGUOUS == "ambiguous"`` and ``json.dumps`` writes the
    plain string.
    """

    OK = "ok"
    """Accepted: every acceptance test passed."""
    TOO_FEW_BOXES = "too_few_boxes"
    """Fewer than 3 boxes on a side: nothing to align."""
    NO_COMMON_SUBGRAPH = "no_common_subgraph"
    """The search found no two agreeing node pairs, or the best subgraph did not survive the
    fit."""
    TOO_FEW_MATCHES = "too_few_matches"
    """Fewer associated common objects than ``AcceptanceConfig.min_matches``."""
    HIGH_RESIDUAL = "high_residual"
    """The matched centres' RMSE exceeds ``max_rmse_noise`` times the centre noise."""
    INCONSISTENT_HEADINGS = "inconsistent_headings"
    """The matched boxes' median heading disagreement exceeds ``max_heading_residual_deg``."""
    WEAK_EVIDENCE = "weak_evidence"
    """The evidence (nats) is below ``min_log_likelihood_ratio``."""
    AMBIGUOUS = "ambiguous"
    """A different transform explains the boxes almost as well (margin below
    ``min_margin``)."""
    LIKE_DECOY = "like_decoy"
    """The evidence does not lead what the mirrored decoy of the pair finds by the margin the
    decoy test asks for (``decoy_level``)."""
    NO_CANDIDATES = "no_candidates"
    """Graph-matching baselines: too few compatible or distance-consistent candidate pairs."""
    TOO_FEW_INLIERS = "too_few_inliers"
    """Graph-matching baselines: too few assigned pairs within the inlier gate."""
    NO_FRAME_ALIGNS = "no_frame_aligns"
    """Temporal alignment: no buffered frame of the collaborator aligns."""
    NO_HYPOTHESIS = "no_hypothesis"
    """Link tracker: no hypothesis is tracked (none found, or every one dropped)."""
    UNCONFIRMED = "unconfirmed"
    """Link tracker: the newest frame does not confirm the tracked pose yet."""
    DROPPED = "dropped"
    """Link tracker: the pose accepted before was dropped (the text says why)."""
    STALE = "stale"
    """Link tracker: the objects that move in the common view do not agree under the pose
    (the static ones do): a replayed or long-delayed message (``LinkConfig.stale_nats``)."""
    RESET = "reset"
    """Link tracker: the link started afresh, every hypothesis forgotten (a motion that is
    unknown, not finite or implausibly long, a gap or a step back in time; the text says
    which)."""
    ERROR = "error"
    """Evaluation: the aligner raised on this pair (its message follows)."""

    @classmethod
    def of(cls, reason: str) -> ReasonCode:
        """The code of a ``reason`` string: its text before the first ``:`` or ``;``.

        Raises:
            ValueError: ``reason`` is not a string or starts with no known code.
        """
        if not isinstance(reason, str):
            raise ValueError(f"reason: expected a string, got {type(reason).__name__}")  # noqa: TRY004 (bad input is ValueError)
        head = reason.split(":", 1)[0].split(";", 1)[0].strip()
        try:
            return cls(head)
        except ValueError:
            raise ValueError(f"reason: {reason!r} starts with no ReasonCode "
                             f"(expected one of {[c.value for c in cls]})") from None

    def __str__(self) -> str:
        return self.value
