"""Reported (GNSS) poses: Gaussian localization noise as OpenCOOD / CoAlign define it, and
localization attacks.

Noise (``opencood/utils/pose_utils.py: generate_noise`` in CoAlign): for every agent and every
frame independently, ``x += N(0, pos_std_m)``, ``y += N(0, pos_std_m)`` (metres, in the global
frame) and ``yaw += N(0, rot_std_deg)`` (degrees; a rotation about the global z axis at the
agent's position); z, roll and pitch are unchanged. CoAlign applies it to every agent,
the ego and infrastructure included; ``include_rsu=False`` leaves roadside units (surveyed
poses) exact. The noise comes from the scene's GNSS generator (seeded from the run's ``rng``).

Attacks (one attacker per scene, never the ego): ``"ego_pose"`` — the attacker broadcasts the
ego's reported pose as its own; ``"offset"`` — its reported pose is shifted by a fixed
``offset_m`` (global x, y in m) and rotated by ``offset_yaw_deg`` on top of the noise.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from freealign._validation import check_nonnegative

__all__ = ["AttackConfig", "GnssConfig", "noisy_pose", "rotate_yaw", "spoofed_pose"]

AttackMode = Literal["none", "ego_pose", "offset"]


@dataclass(frozen=True, kw_only=True)
class GnssConfig:
    """Reported-pose noise: ``pos_std_m`` (m, each of x and y) and ``rot_std_deg`` (deg,
    yaw), Gaussian with zero mean; ``include_rsu``: whether roadside units get it too."""

    pos_std_m: float = 0.2
    rot_std_deg: float = 0.2
    include_rsu: bool = True

    def __post_init__(self) -> None:
        for name in ("pos_std_m", "rot_std_deg"):
            check_nonnegative(name, getattr(self, name))


@dataclass(frozen=True, kw_only=True)
class AttackConfig:
    """Localization attack of one scene.

    Attributes:
        mode: ``"none"``, ``"ego_pose"`` (replay the ego's reported pose) or ``"offset"``.
        attacker: id of the attacking agent; None picks one non-ego agent per scene at random.
        offset_m: ``(dx, dy)`` (m, global frame) of the ``"offset"`` attack.
        offset_yaw_deg: yaw rotation (deg) of the ``"offset"`` attack.
    """

    mode: AttackMode = "none"
    attacker: str | None = None
    offset_m: tuple[float, float] = (25.0, -15.0)
    offset_yaw_deg: float = 30.0

    def __post_init__(self) -> None:
        if self.mode not in ("none", "ego_pose", "offset"):
            raise ValueError(f"mode: expected 'none', 'ego_pose' or 'offset', got {self.mode!r}")


def rotate_yaw(T: NDArray[np.float64], yaw_rad: float) -> NDArray[np.float64]:
    """``(4, 4)`` pose rotated by ``yaw_rad`` about the global z axis at its own position."""
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    out = np.array(T, dtype=np.float64, copy=True)
    out[:3, :3] = Rz @ out[:3, :3]
    return out


def noisy_pose(T_true: NDArray[np.float64], config: GnssConfig,
               rng: np.random.Generator) -> NDArray[np.float64]:
    """The ``(4, 4)`` reported pose: true pose plus x, y (m) and yaw (deg) Gaussian noise."""
    dx, dy = rng.normal(0.0, 1.0, 2) * config.pos_std_m
    dyaw = float(rng.normal(0.0, 1.0)) * config.rot_std_deg
    out = rotate_yaw(T_true, np.radians(dyaw))
    out[0, 3] += dx
    out[1, 3] += dy
    return out


def spoofed_pose(reported: NDArray[np.float64], ego_reported: NDArray[np.float64],
                 config: AttackConfig) -> NDArray[np.float64]:
    """The attacker's broadcast ``(4, 4)`` pose under ``config`` (``reported`` when none)."""
    if config.mode == "ego_pose":
        return np.array(ego_reported, dtype=np.float64, copy=True)
    if config.mode == "offset":
        out = rotate_yaw(reported, np.radians(config.offset_yaw_deg))
        out[0, 3] += config.offset_m[0]
        out[1, 3] += config.offset_m[1]
        return out
    return np.array(reported, dtype=np.float64, copy=True)
