"""Small parsers shared by the dataset loaders: numbers that may be strings, fixed-shape numeric
arrays, rigid ``(4, 4)`` transforms and JSON files, each raising ``ValueError`` that names where
the bad value came from (``where``: a file, a line, a field)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

ROTATION_ATOL = 1e-2
"""Largest deviation of ``R.T @ R`` from the identity accepted for a rotation read from a file.
Loose on purpose: calibration files print rotations with few digits; a transposed, scaled or
garbled matrix is far outside it."""


def expect(value: Any, kind: type | tuple[type, ...], where: str, expected: str) -> Any:
    """``value`` if it is an instance of ``kind``, else ``ValueError`` "where: expected ...".

    A malformed file is bad input, hence ``ValueError`` rather than ``TypeError`` (docs/design.md
    section 2).
    """
    if not isinstance(value, kind):
        raise ValueError(  # noqa: TRY004 (bad input is a ValueError, docs/design.md section 2)
            f"{where}: expected {expected}, got {type(value).__name__}"
        )
    return value


def number(value: Any, where: str) -> float:
    """``value`` as a finite float; numeric strings (``"1.23"``) are accepted, booleans are not."""
    if isinstance(value, bool) or value is None:
        raise ValueError(f"{where}: expected a number, got {value!r}")
    if isinstance(value, str):
        try:
            out = float(value.strip())
        except ValueError:
            raise ValueError(f"{where}: expected a number, got the string {value!r}") from None
    elif isinstance(value, (int, float, np.integer, np.floating)):
        out = float(value)
    else:
        raise ValueError(  # noqa: TRY004 (bad input is a ValueError, docs/design.md section 2)
            f"{where}: expected a number, got {type(value).__name__}"
        )
    if not np.isfinite(out):
        raise ValueError(f"{where}: expected a finite number, got {value!r}")
    return out


def _nested(value: Any, where: str) -> Any:
    if isinstance(value, (list, tuple)):
        return [_nested(item, where) for item in value]
    if isinstance(value, np.ndarray):
        return _nested(value.tolist(), where)
    return number(value, where)


def number_array(value: Any, where: str, shape: tuple[int, ...] | None = None
                 ) -> NDArray[np.float64]:
    """A (nested) list of numbers or numeric strings as a float64 array of ``shape``.

    A ``(3,)`` shape also accepts the ``(3, 1)`` column form that calibration files use.
    """
    arr = np.asarray(_nested(value, where), dtype=np.float64)
    if shape is not None and arr.shape != shape:
        if len(shape) == 1 and arr.size == shape[0] and arr.ndim == 2 and 1 in arr.shape:
            return arr.reshape(shape)
        raise ValueError(f"{where}: expected shape {shape}, got {arr.shape}")
    return arr


def check_rotation(R: NDArray[np.float64], where: str,
                   atol: float = ROTATION_ATOL) -> NDArray[np.float64]:
    """Raise unless ``R`` ``(3, 3)`` is a proper rotation within ``atol``."""
    if R.shape != (3, 3):
        raise ValueError(f"{where}: expected a (3, 3) rotation, got shape {R.shape}")
    if not np.allclose(R.T @ R, np.eye(3), atol=atol) or np.linalg.det(R) <= 0:
        raise ValueError(
            f"{where}: expected a rotation matrix (orthonormal, det +1), got {R.tolist()}"
        )
    return R


def rigid_4x4(value: Any, where: str, atol: float = ROTATION_ATOL) -> NDArray[np.float64]:
    """A ``(4, 4)`` rigid transform: finite, proper rotation block, last row ``[0, 0, 0, 1]``."""
    T = number_array(value, where, (4, 4))
    check_rotation(T[:3, :3], where, atol)
    if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0]):
        raise ValueError(f"{where}: the last row must be [0, 0, 0, 1], got {T[3].tolist()}")
    return T


def from_rotation_translation(R: NDArray[np.float64], t: NDArray[np.float64]
                              ) -> NDArray[np.float64]:
    """``(4, 4)`` transform from a ``(3, 3)`` rotation and a ``(3,)`` translation."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def rigid_inverse(T: NDArray[np.float64]) -> NDArray[np.float64]:
    """Inverse of a ``(4, 4)`` rigid transform (transpose of the rotation)."""
    R, t = T[:3, :3], T[:3, 3]
    return from_rotation_translation(R.T, -R.T @ t)


def read_json(path: Path, where: str) -> Any:
    """Parse a JSON file; a missing or malformed file raises ``ValueError`` naming ``where``."""
    if not path.is_file():
        raise ValueError(f"{where}: file not found")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{where}:{exc.lineno}: not valid JSON ({exc.msg})") from exc
    except UnicodeDecodeError as exc:
        raise ValueError(f"{where}: not a UTF-8 text file ({exc.reason})") from exc
