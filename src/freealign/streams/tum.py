"""Pose trajectories in the TUM RGB-D format, the plain-text format that trajectory tools (evo,
the TUM benchmark scripts) read: one pose per line, ``timestamp tx ty tz qx qy qz qw``.

Here a trajectory is one link's ``T_ego_from_collab`` over time (docs/streams.md):

- ``timestamp``: seconds, on the ego's clock (the ego message the pose belongs to);
- ``tx ty tz``: the collaborator frame's origin in the ego frame (m);
- ``qx qy qz qw``: the unit quaternion of the rotation (Hamilton, scalar last), collaborator
  axes in ego axes.

freealign's poses are planar (SE(2), ``(3, 3)``): they are written with ``tz = 0`` and a
rotation about z only, ``(0, 0, sin(yaw / 2), cos(yaw / 2))``. Lines are written in the order
given; a rejected alignment has no pose, so it has no line (the JSON summary beside the
trajectory counts them). Lines starting with ``#`` are comments.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

from freealign._validation import as_finite_array

__all__ = ["TUM_COLUMNS", "read_tum", "se2_from_tum_row", "tum_row", "write_tum"]

TUM_COLUMNS = ("timestamp", "tx", "ty", "tz", "qx", "qy", "qz", "qw")
"""The eight columns of a TUM trajectory line."""

QUATERNION_NORM_ATOL = 1e-3
"""Largest deviation of a read quaternion's norm from 1 (files print few digits)."""


def _as_4x4(transform: ArrayLike, name: str) -> NDArray[np.float64]:
    T = as_finite_array(transform, name)
    if T.shape == (3, 3):
        out = np.eye(4)
        out[:2, :2] = T[:2, :2]
        out[:2, 3] = T[:2, 2]
        return out
    if T.shape == (4, 4):
        return T
    raise ValueError(f"{name}: expected a (3, 3) SE(2) or (4, 4) transform, got {T.shape}")


def _quaternion(R: NDArray[np.float64]) -> NDArray[np.float64]:
    """``(x, y, z, w)`` of a ``(3, 3)`` rotation, ``w >= 0`` (Shepperd's method)."""
    trace = float(np.trace(R))
    if trace > 0.0:
        s = 2.0 * np.sqrt(trace + 1.0)
        q = [(R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s, s / 4]
    else:
        i = int(np.argmax(np.diag(R)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(max(1.0 + R[i, i] - R[j, j] - R[k, k], 0.0))
        q = [0.0, 0.0, 0.0, (R[k, j] - R[j, k]) / s]
        q[i] = s / 4
        q[j] = (R[j, i] + R[i, j]) / s
        q[k] = (R[k, i] + R[i, k]) / s
    out = np.asarray(q, dtype=np.float64)
    out /= np.linalg.norm(out)
    return out if out[3] >= 0.0 else -out


def _rotation(q: NDArray[np.float64]) -> NDArray[np.float64]:
    x, y, z, w = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def tum_row(timestamp_s: float, transform: ArrayLike) -> NDArray[np.float64]:
    """``(8,)`` ``[timestamp, tx, ty, tz, qx, qy, qz, qw]`` of one pose.

    Args:
        timestamp_s: seconds.
        transform: ``(3, 3)`` SE(2) (written with ``tz = 0``, rotation about z) or ``(4, 4)``
            rigid transform.
    """
    t = float(timestamp_s)
    if not np.isfinite(t):
        raise ValueError(f"timestamp_s: expected a finite number of seconds, got {timestamp_s!r}")
    T = _as_4x4(transform, "transform")
    R = T[:3, :3]
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or np.linalg.det(R) <= 0:
        raise ValueError("transform: the rotation block is not a rotation (orthonormal, det +1)")
    return np.concatenate([[t], T[:3, 3], _quaternion(R)])


def write_tum(path: str | Path, timestamps_s: Sequence[float] | ArrayLike,
              transforms: Sequence[ArrayLike] | ArrayLike, *, comment: str | None = None) -> Path:
    """Write poses to ``path`` in the TUM format, one line per pose, in the order given.

    Args:
        path: the file to write (replaced if it exists).
        timestamps_s: ``(K,)`` seconds.
        transforms: ``K`` transforms, each ``(3, 3)`` SE(2) or ``(4, 4)``.
        comment: written first as ``# ...`` lines (one per line of the text), if given.

    Returns:
        ``path``.

    Raises:
        ValueError: lengths differ, a timestamp is not finite, a transform is not rigid.
    """
    stamps = np.atleast_1d(as_finite_array(timestamps_s, "timestamps_s"))
    poses = list(transforms)
    if stamps.ndim != 1 or len(stamps) != len(poses):
        raise ValueError(f"timestamps_s: expected one timestamp per transform ({len(poses)}), "
                         f"got shape {stamps.shape}")
    lines = [f"# {line}" for line in comment.splitlines()] if comment else []
    for k, (t, T) in enumerate(zip(stamps, poses, strict=True)):
        try:
            row = tum_row(float(t), T)
        except ValueError as exc:
            raise ValueError(f"transforms[{k}]: {exc}") from exc
        lines.append(f"{row[0]:.9f} " + " ".join(f"{v:.9g}" for v in row[1:]))
    path = Path(path)
    path.write_text("".join(line + "\n" for line in lines))
    return path


def read_tum(path: str | Path) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Read a TUM trajectory.

    Returns:
        ``(timestamps_s (K,), transforms (K, 4, 4))``, in file order.

    Raises:
        ValueError: a line that is not 8 numbers, or a quaternion whose norm is not 1 (the
            message names the file and line).
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: file not found")
    stamps, poses = [], []
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        text = line.strip()
        if not text or text.startswith("#"):
            continue
        fields = text.split()
        where = f"{path.name}:{number}"
        if len(fields) != len(TUM_COLUMNS):
            raise ValueError(f"{where}: expected 8 numbers {' '.join(TUM_COLUMNS)}, got "
                             f"{len(fields)} fields")
        try:
            values = np.array([float(v) for v in fields])
        except ValueError:
            raise ValueError(f"{where}: expected 8 numbers, got {text!r}") from None
        if not np.all(np.isfinite(values)):
            raise ValueError(f"{where}: expected finite numbers, got {text!r}")
        q = values[4:]
        if abs(float(np.linalg.norm(q)) - 1.0) > QUATERNION_NORM_ATOL:
            raise ValueError(f"{where}: the quaternion (qx qy qz qw) has norm "
                             f"{np.linalg.norm(q):.6f}, expected 1")
        T = np.eye(4)
        T[:3, :3] = _rotation(q / np.linalg.norm(q))
        T[:3, 3] = values[1:4]
        stamps.append(values[0])
        poses.append(T)
    return np.asarray(stamps, dtype=np.float64), np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)


def se2_from_tum_row(row: ArrayLike) -> NDArray[np.float64]:
    """``(3, 3)`` SE(2) of one ``(8,)`` TUM row: x, y and the yaw of the rotation's x axis."""
    r = as_finite_array(row, "row")
    if r.shape != (8,):
        raise ValueError(f"row: expected 8 values {' '.join(TUM_COLUMNS)}, got {r.shape}")
    R = _rotation(r[4:] / np.linalg.norm(r[4:]))
    yaw = float(np.arctan2(R[1, 0], R[0, 0]))
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, r[1]], [s, c, r[2]], [0.0, 0.0, 1.0]])
