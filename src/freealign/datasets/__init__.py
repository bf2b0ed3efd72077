"""Dataset loaders: per frame and agent, boxes in the agent's own frame plus the true pose.

Every loader yields :class:`Frame` records of :class:`AgentFrame` (docs/design.md section 2 frames
and units; :mod:`freealign.datasets.records`):

- :func:`load_v2xsim`: V2X-Sim JSON Lines (the V2X-Sim export (docs/datasets.md)) and what ``freealign
  simulate`` writes (with timestamps and GNSS poses);
- :func:`load_opv2v`: OPV2V / V2XSet (OpenCOOD YAML, CARLA's left-handed world converted);
- :func:`load_v2xsim2`: V2X-Sim 2.0 in its released nuScenes format (per-agent
  ``LIDAR_TOP_id_<k>`` channels of shared samples; saved detections or the ground truth);
- :func:`load_dair_v2x`: DAIR-V2X-C (vehicle + infrastructure JSON labels and calibrations).

Class ids are those of :mod:`freealign.datasets.labels`.
"""

from freealign.datasets.dair import load_dair_v2x
from freealign.datasets.demo import demo_path
from freealign.datasets.opv2v import load_opv2v
from freealign.datasets.records import AgentFrame, Frame, agent_pairs
from freealign.datasets.v2xsim import frame_to_record, load_v2xsim
from freealign.datasets.v2xsim2 import load_v2xsim2

__all__ = [
    "AgentFrame",
    "Frame",
    "agent_pairs",
    "demo_path",
    "frame_to_record",
    "load_dair_v2x",
    "load_opv2v",
    "load_v2xsim",
    "load_v2xsim2",
]
