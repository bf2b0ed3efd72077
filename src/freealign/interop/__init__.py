"""Drop-in steps for other frameworks' pipelines: :mod:`freealign.interop.opencood` corrects
OpenCOOD / HEAL ``lidar_pose`` entries from the CAVs' detected boxes."""

from freealign.interop.opencood import (
    PoseCorrection,
    correct_base_data,
    correct_lidar_poses,
    lidar_poses_from_base_data,
    transformation_matrix,
    with_corrected_poses,
    x_to_world,
)

__all__ = [
    "PoseCorrection",
    "correct_base_data",
    "correct_lidar_poses",
    "lidar_poses_from_base_data",
    "transformation_matrix",
    "with_corrected_poses",
    "x_to_world",
]
