"""Clock offset between two agents: the collaborator's message against the ego's frame buffer.

* :mod:`freealign.temporal.search`: :func:`align_temporal` and the streaming
  :class:`TemporalAligner` (which buffered frame the message matches, and the lag);
* :mod:`freealign.temporal.tracks`: short tracks over the ego's own frames (velocities);
* :mod:`freealign.temporal.subframe`: the pose and the sub-frame offset fitted together.
"""

from freealign.temporal.search import TemporalAligner, TemporalResult, align_temporal

__all__ = ["TemporalAligner", "TemporalResult", "align_temporal"]
