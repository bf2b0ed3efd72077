"""OpenCOOD / HEAL pose correction: the CAVs' noisy ``lidar_pose`` entries corrected from their
detected boxes, the step CoAlign does with a g2o pose graph (``box_align_v2``), here by
:func:`freealign.align` on each CAV against the ego.

The layout is OpenCOOD's (docs/formats.md, "OpenCOOD pose correction"):

* ``lidar_pose``: ``[x, y, z, roll, yaw, pitch]`` (m, degrees) of a CAV's lidar in CARLA's
  **left-handed** world (x forward, y right, z up; yaw turns +x towards +y);
  :func:`x_to_world` is OpenCOOD's ``x_to_world`` (``T_world_from_lidar``, ``(4, 4)``) and
  :func:`transformation_matrix` its ``x1_to_x2(cav_pose, ego_pose)`` (``T_ego_from_cav``), the
  ``transformation_matrix`` OpenCOOD's fusion projects a CAV's data with;
* detections: corners ``(N, 8, 3)`` in the CAV's own lidar frame, also left-handed, in the order
  of OpenCOOD's ``box_utils.boxes_to_corners_3d``
  (:data:`freealign.geometry.OPENCOOD_CORNER_SIGNS`);
* a scene as OpenCOOD's ``base_data_dict``: ``{cav_id: {"ego": bool, "params": {"lidar_pose":
  [...], ...}, ...}}`` (HEAL keeps the clean pose in ``params["lidar_pose_clean"]``).

The ego's pose is trusted. Each other CAV is aligned to the ego in the left-handed lidar frames
(``align(..., left_handed=True)``, the noisy relative pose passed as ``prior`` so that the
result says whether it was consistent); an accepted alignment ``T_ego_from_cav`` gives the CAV's
planar pose in the world as the ego's planar pose composed with it, and the corrected
``lidar_pose`` takes x, y and yaw from that and keeps z, roll and pitch of the noisy pose, as
CoAlign does. A rejected CAV keeps its noisy pose and is listed with its
:class:`~freealign.reasons.ReasonCode`. Each CAV is aligned to the ego directly, never through
another CAV.
"""

from __future__ import annotations

from collections.abc import Hashable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from freealign._validation import as_finite_array
from freealign.align import AlignConfig, AlignResult, align
from freealign.datasets.carla import carla_pose_matrix_left
from freealign.geometry import se2_from_4x4
from freealign.reasons import ReasonCode

__all__ = [
    "PoseCorrection",
    "correct_base_data",
    "correct_lidar_poses",
    "lidar_poses_from_base_data",
    "transformation_matrix",
    "with_corrected_poses",
    "x_to_world",
]


def _lidar_pose(value: ArrayLike, name: str) -> NDArray[np.float64]:
    pose = as_finite_array(value, name)
    if pose.shape != (6,):
        raise ValueError(f"{name}: expected 6 numbers [x, y, z, roll, yaw, pitch] (m, deg), "
                         f"got shape {pose.shape}")
    return pose


def x_to_world(lidar_pose: ArrayLike) -> NDArray[np.float64]:
    """OpenCOOD's ``x_to_world``: ``(4, 4)`` ``T_world_from_x`` of a pose ``[x, y, z, roll,
    yaw, pitch]`` (m, deg) in CARLA's left-handed world (CARLA's ``Transform.get_matrix``)."""
    return carla_pose_matrix_left(_lidar_pose(lidar_pose, "lidar_pose"))


def transformation_matrix(cav_pose: ArrayLike, ego_pose: ArrayLike) -> NDArray[np.float64]:
    """OpenCOOD's ``x1_to_x2(cav_pose, ego_pose)``: ``(4, 4)`` ``T_ego_from_cav``, mapping
    points of the CAV's left-handed lidar frame into the ego's, from two ``lidar_pose``
    entries (m, deg); the ``transformation_matrix`` OpenCOOD's fusion uses."""
    T_world_from_ego = carla_pose_matrix_left(_lidar_pose(ego_pose, "ego_pose"))
    T_world_from_cav = carla_pose_matrix_left(_lidar_pose(cav_pose, "cav_pose"))
    return np.linalg.inv(T_world_from_ego) @ T_world_from_cav


@dataclass(frozen=True)
class PoseCorrection:
    """The outcome of :func:`correct_lidar_poses`.

    Attributes:
        ego_id: the ego CAV's id.
        lidar_poses: ``{cav_id: (6,)}`` corrected ``[x, y, z, roll, yaw, pitch]`` (m, deg,
            CARLA's left-handed world) of every CAV: the ego's as given, a rejected CAV's as
            given (noisy), an accepted CAV's with x, y and yaw from the alignment.
        noisy_lidar_poses: ``{cav_id: (6,)}`` the poses as given.
        results: ``{cav_id: AlignResult}`` for every CAV but the ego, in the left-handed lidar
            frames (``transform`` is ``T_ego_from_cav``, ``(3, 3)``; ``prior_check`` compares
            the noisy relative pose with it).
        rejected: ``{cav_id: ReasonCode}`` of the CAVs whose alignment was rejected.
    """

    ego_id: Hashable
    lidar_poses: dict[Hashable, NDArray[np.float64]]
    noisy_lidar_poses: dict[Hashable, NDArray[np.float64]]
    results: dict[Hashable, AlignResult]
    rejected: dict[Hashable, ReasonCode]

    @property
    def corrected(self) -> list[Hashable]:
        """The ids of the CAVs whose pose was corrected (accepted alignments)."""
        return [cav for cav, r in self.results.items() if r.success]

    def transformation_matrix(self, cav_id: Hashable) -> NDArray[np.float64]:
        """``(4, 4)`` OpenCOOD ``transformation_matrix`` (``T_ego_from_cav``, left-handed) of
        ``cav_id`` from the corrected poses (:func:`transformation_matrix`)."""
        if cav_id not in self.lidar_poses:
            raise ValueError(f"cav_id: {cav_id!r} is not a CAV of this scene")
        return transformation_matrix(self.lidar_poses[cav_id], self.lidar_poses[self.ego_id])


def _corrected_pose(ego_pose: NDArray, noisy: NDArray, T_ego_from_cav: NDArray
                    ) -> NDArray[np.float64]:
    """The CAV's pose with x, y, yaw of ``planar(x_to_world(ego)) @ T_ego_from_cav`` (left-handed
    throughout) and z, roll, pitch of ``noisy``; yaw in degrees, within 180 of the noisy yaw."""
    W = se2_from_4x4(carla_pose_matrix_left(ego_pose)) @ T_ego_from_cav
    yaw_deg = float(np.degrees(np.arctan2(W[1, 0], W[0, 0])))
    out = noisy.copy()
    out[0], out[1] = W[0, 2], W[1, 2]
    out[4] = noisy[4] + (yaw_deg - noisy[4] + 180.0) % 360.0 - 180.0
    return out


def _per_cav(values: Mapping[Hashable, ArrayLike] | None, cav: Hashable, name: str
             ) -> ArrayLike | None:
    if values is None:
        return None
    if not isinstance(values, Mapping):
        raise ValueError(f"{name}: expected None or a mapping of CAV id -> array, got "  # noqa: TRY004 (bad input is ValueError)
                         f"{type(values).__name__}")
    return values.get(cav)


def correct_lidar_poses(
    lidar_poses: Mapping[Hashable, ArrayLike],
    corners: Mapping[Hashable, ArrayLike],
    ego_id: Hashable,
    *,
    scores: Mapping[Hashable, ArrayLike] | None = None,
    labels: Mapping[Hashable, ArrayLike] | None = None,
    config: AlignConfig | None = None,
) -> PoseCorrection:
    """Correct every CAV's noisy ``lidar_pose`` relative to the trusted ego (module docstring).

    Args:
        lidar_poses: ``{cav_id: [x, y, z, roll, yaw, pitch]}`` (m, deg, CARLA's left-handed
            world), noisy; the ego's is trusted.
        corners: ``{cav_id: (N, 8, 3)}`` each CAV's detected corners in its own left-handed
            lidar frame (m), OpenCOOD's order; ``(N, 7)`` boxes ``[x, y, z, l, w, h, yaw]`` in
            that frame are accepted too. Every CAV of ``lidar_poses`` needs an entry (an empty
            one for a CAV that detected nothing).
        ego_id: the ego's key in ``lidar_poses``.
        scores, labels: optional ``{cav_id: (N,)}`` confidences and integer classes (a CAV
            missing from them has none).
        config: the :class:`~freealign.align.AlignConfig` of every alignment.

    Returns:
        :class:`PoseCorrection`.

    Raises:
        ValueError: ``ego_id`` not in ``lidar_poses``, a CAV without corners, a malformed pose
            or malformed corners (the message names the CAV).
    """
    if not isinstance(lidar_poses, Mapping) or not isinstance(corners, Mapping):
        raise ValueError("lidar_poses, corners: expected mappings of CAV id -> array, got "  # noqa: TRY004 (bad input is ValueError)
                         f"{type(lidar_poses).__name__} and {type(corners).__name__}")
    if ego_id not in lidar_poses:
        raise ValueError(f"ego_id: {ego_id!r} is not a key of lidar_poses "
                         f"({list(lidar_poses)})")
    missing = [cav for cav in lidar_poses if cav not in corners]
    if missing:
        raise ValueError(f"corners: no entry for CAVs {missing} (give an empty array for a CAV "
                         "that detected nothing)")
    noisy = {cav: _lidar_pose(pose, f"lidar_poses[{cav!r}]") for cav, pose in lidar_poses.items()}
    ego = noisy[ego_id]
    poses = {cav: pose.copy() for cav, pose in noisy.items()}
    results: dict[Hashable, AlignResult] = {}
    rejected: dict[Hashable, ReasonCode] = {}
    for cav, pose in noisy.items():
        if cav == ego_id:
            continue
        prior = se2_from_4x4(transformation_matrix(pose, ego))
        try:
            result = align(corners[ego_id], corners[cav],
                           ego_scores=_per_cav(scores, ego_id, "scores"),
                           collab_scores=_per_cav(scores, cav, "scores"),
                           ego_labels=_per_cav(labels, ego_id, "labels"),
                           collab_labels=_per_cav(labels, cav, "labels"),
                           config=config, prior=prior, left_handed=True)
        except ValueError as exc:
            raise ValueError(f"CAV {cav!r} (ego {ego_id!r}): {exc}") from exc
        results[cav] = result
        if result.success:
            poses[cav] = _corrected_pose(ego, pose, result.transform)
        else:
            rejected[cav] = result.reason_code
    return PoseCorrection(ego_id=ego_id, lidar_poses=poses, noisy_lidar_poses=noisy,
                          results=results, rejected=rejected)


def lidar_poses_from_base_data(base_data_dict: Mapping[Hashable, Mapping[str, Any]]
                               ) -> tuple[dict[Hashable, NDArray[np.float64]], Hashable]:
    """The ``lidar_pose`` of every CAV of an OpenCOOD ``base_data_dict``
    (``{cav_id: {"ego": bool, "params": {"lidar_pose": [...]}}}``) and the ego's id.

    Raises:
        ValueError: an entry without ``params`` / ``lidar_pose``, or not exactly one CAV with
            ``"ego": True``.
    """
    if not isinstance(base_data_dict, Mapping):
        raise ValueError("base_data_dict: expected a mapping of CAV id -> entry, got "  # noqa: TRY004 (bad input is ValueError)
                         f"{type(base_data_dict).__name__}")
    poses: dict[Hashable, NDArray[np.float64]] = {}
    egos = []
    for cav, entry in base_data_dict.items():
        where = f"base_data_dict[{cav!r}]"
        params = entry.get("params") if isinstance(entry, Mapping) else None
        if not isinstance(params, Mapping) or "lidar_pose" not in params:
            raise ValueError(f"{where}: expected a mapping with 'params': {{'lidar_pose': "
                             "[x, y, z, roll, yaw, pitch], ...}")
        poses[cav] = _lidar_pose(params["lidar_pose"], f"{where}['params']['lidar_pose']")
        if entry.get("ego", False):
            egos.append(cav)
    if len(egos) != 1:
        raise ValueError(f"base_data_dict: expected exactly one CAV with 'ego': True, got "
                         f"{egos}")
    return poses, egos[0]


def with_corrected_poses(base_data_dict: Mapping[Hashable, Mapping[str, Any]],
                         correction: PoseCorrection) -> dict[Hashable, dict[str, Any]]:
    """A copy of ``base_data_dict`` whose ``params["lidar_pose"]`` are the corrected poses (as
    lists of 6 floats); each entry and its ``params`` are copied, everything else (point
    clouds, labels) is shared, and the input is left as it was."""
    out: dict[Hashable, dict[str, Any]] = {}
    for cav, entry in base_data_dict.items():
        if cav not in correction.lidar_poses:
            raise ValueError(f"correction: has no pose for CAV {cav!r} of base_data_dict")
        params = dict(entry["params"])
        params["lidar_pose"] = [float(v) for v in correction.lidar_poses[cav]]
        out[cav] = {**entry, "params": params}
    return out


def correct_base_data(
    base_data_dict: Mapping[Hashable, Mapping[str, Any]],
    corners: Mapping[Hashable, ArrayLike],
    *,
    scores: Mapping[Hashable, ArrayLike] | None = None,
    labels: Mapping[Hashable, ArrayLike] | None = None,
    config: AlignConfig | None = None,
) -> tuple[dict[Hashable, dict[str, Any]], PoseCorrection]:
    """The drop-in: :func:`lidar_poses_from_base_data`, :func:`correct_lidar_poses` with the
    CAVs' detected ``corners`` (``{cav_id: (N, 8, 3)}``, own left-handed lidar frames), then
    :func:`with_corrected_poses`. Returns the corrected copy of ``base_data_dict`` and the
    :class:`PoseCorrection`."""
    poses, ego_id = lidar_poses_from_base_data(base_data_dict)
    correction = correct_lidar_poses(poses, corners, ego_id, scores=scores, labels=labels,
                                     config=config)
    return with_corrected_poses(base_data_dict, correction), correction
