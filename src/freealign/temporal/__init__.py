"""Clock offset between two agents: the collaborator's message against the ego's frame buffer.

* :mod:`freealign.temporal.search`: :func:`align_temporal` and the streaming
  :class:`TemporalAligner` (which buffered frame the message matches, and the lag);
* :mod:`freealign.temporal.tracks`: short tracks over the ego's own frames (velocities);
* :mod:`freealign.temporal.subframe`: the pose and the sub-frame offset fitted together;
* :mod:`freealign.temporal.link`: :class:`LinkTracker`, evidence over a link's stream (a
  sequential test over a window of frames carried with both agents' odometry).
"""

from freealign.temporal.link import LinkConfig, LinkEvidence, LinkResult, LinkTracker
from freealign.temporal.search import TemporalAligner, TemporalResult, align_temporal

__all__ = ["LinkConfig", "LinkEvidence", "LinkResult", "LinkTracker", "TemporalAligner",
           "TemporalResult", "align_temporal"]
