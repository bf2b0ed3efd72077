"""Pose streams out and detection streams in (docs/streams.md).

* :mod:`freealign.streams.tum`: per-link pose trajectories in the TUM format
  (:func:`write_tum`, :func:`read_tum`);
* :mod:`freealign.streams.rosbag`: ROS 2 bags through ``rosbags`` (``freealign[ros]``):
  ``vision_msgs/Detection3DArray`` detections and ``nav_msgs/Odometry`` poses, paired by time.
"""

from freealign.streams.tum import read_tum, write_tum

__all__ = ["read_tum", "write_tum"]
