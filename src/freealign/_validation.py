"""Input guards shared by every public function: shapes, finiteness, sizes, limits."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

BOX_COLUMNS = "[x, y, z, l, w, h, yaw]"
MAX_COORDINATE_M = 1e6
"""Box centres beyond this distance (m) from the agent are rejected: nothing is sensed that far,
and float32 edge tables would overflow."""
MAX_SIZE_M = 1e3
"""Box sizes above this (m) are rejected."""


def as_finite_array(value: ArrayLike, name: str) -> NDArray[np.float64]:
    """``value`` as a float64 array; raises ``ValueError`` if it is not numeric or not finite."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: expected a numeric array, got {type(value).__name__}") from exc
    if not np.isfinite(arr).all():
        bad = np.argwhere(~np.isfinite(arr))[:5].tolist()
        raise ValueError(f"{name}: expected finite values, got NaN or inf at {bad}")
    return arr


def _box_array(value: ArrayLike, name: str) -> NDArray[np.float64]:
    """``value`` as a finite ``(N, 7)`` array; ``(0, 7)`` for any input with no elements."""
    arr = as_finite_array(value, name)
    if arr.size == 0:
        return np.zeros((0, 7))
    if arr.ndim != 2 or arr.shape[1] != 7:
        raise ValueError(f"{name}: expected shape (N, 7) {BOX_COLUMNS}, got {arr.shape}")
    return arr


def as_boxes(value: ArrayLike, name: str, max_boxes: int | None = None) -> NDArray[np.float64]:
    """Validate ``(N, 7)`` boxes ``[x, y, z, l, w, h, yaw]``: finite, positive sizes, N bounded.

    An empty input may be given as ``[]`` or any array with zero elements.
    """
    arr = _box_array(value, name)
    if max_boxes is not None and arr.shape[0] > max_boxes:
        raise ValueError(
            f"{name}: expected at most max_boxes={max_boxes} boxes, got {arr.shape[0]}"
        )
    if arr.shape[0] == 0:
        return arr
    sizes = arr[:, 3:6]
    # min / max first (one pass each, finite values): the row-wise search only on failure
    if sizes.min() <= 0 or sizes.max() > MAX_SIZE_M:
        rows = np.flatnonzero(np.any((sizes <= 0) | (sizes > MAX_SIZE_M), axis=1))[:10].tolist()
        raise ValueError(f"{name}: expected positive sizes l, w, h; boxes {rows} are not "
                         f"(sizes must lie in (0, {MAX_SIZE_M:g}] m)")
    if np.abs(arr[:, :3]).max() > MAX_COORDINATE_M:
        far = np.any(np.abs(arr[:, :3]) > MAX_COORDINATE_M, axis=1)
        raise ValueError(f"{name}: expected centres within {MAX_COORDINATE_M:g} m of the agent; "
                         f"boxes {np.flatnonzero(far)[:10].tolist()} are not")
    return arr


def as_footprint_boxes(value: ArrayLike, name: str) -> NDArray[np.float64]:
    """Validate ``(N, 7)`` boxes for footprint geometry: finite, sizes ``>= 0`` (a zero length
    or width is allowed: a degenerate box, whose footprint has no area).

    An empty input may be given as ``[]`` or any array with zero elements.
    """
    arr = _box_array(value, name)
    if np.any(arr[:, 3:6] < 0):
        rows = np.flatnonzero(np.any(arr[:, 3:6] < 0, axis=1))[:10].tolist()
        raise ValueError(f"{name}: expected sizes l, w, h >= 0; boxes {rows} have negative ones")
    return arr


def as_per_box(value: ArrayLike | None, n: int, name: str, dtype: type) -> NDArray | None:
    """Validate an optional per-box array (scores, labels) of length ``n``."""
    if value is None:
        return None
    if dtype is float:
        arr = as_finite_array(value, name).reshape(-1) if np.size(value) else np.zeros(0)
    else:
        arr = np.asarray(value).reshape(-1)
        if arr.size and not np.issubdtype(arr.dtype, np.integer):
            if np.issubdtype(arr.dtype, np.floating) and np.all(np.isfinite(arr)) and np.all(
                arr == np.round(arr)
            ):
                arr = arr.astype(np.int64)
            else:
                raise ValueError(f"{name}: expected integer class labels, got dtype {arr.dtype}")
        arr = arr.astype(np.int64)
    if arr.shape[0] != n:
        raise ValueError(f"{name}: expected {n} values (one per box), got {arr.shape[0]}")
    return arr


def check_positive(name: str, value: float | None, *, optional: bool = False,
                   upper: float | None = None) -> None:
    """Raise ``ValueError`` unless ``value`` is a finite number > 0 (and < ``upper``), or None
    where ``optional``."""
    if value is None and optional:
        return
    ok = (not isinstance(value, bool)
          and isinstance(value, (int, float, np.integer, np.floating)) and np.isfinite(value)
          and value > 0 and (upper is None or value < upper))
    if not ok:
        bound = f" and < {upper}" if upper is not None else ""
        none = "None or " if optional else ""
        raise ValueError(f"{name}: expected {none}a finite number > 0{bound}, got {value!r}")


def check_nonnegative(name: str, value: float) -> None:
    """Raise ``ValueError`` unless ``value`` is a finite number >= 0."""
    ok = (not isinstance(value, bool)
          and isinstance(value, (int, float, np.integer, np.floating)) and np.isfinite(value)
          and value >= 0)
    if not ok:
        raise ValueError(f"{name}: expected a finite number >= 0, got {value!r}")


def check_count(name: str, value: int, minimum: int) -> None:
    """Raise ``ValueError`` unless ``value`` is an integer (not a bool) >= ``minimum``."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ValueError(f"{name}: expected an integer >= {minimum}, got {value!r}")


def finite_float(value: object, name: str) -> float:
    """``value`` as a finite float; ``ValueError`` naming ``name`` for anything else (None,
    strings, booleans, NaN, inf)."""
    try:
        number = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        number = float("nan")
    if isinstance(value, bool) or not np.isfinite(number):
        raise ValueError(f"{name}: expected a finite number, got {value!r}")
    return number


def check_sequence(value: object, name: str) -> None:
    """``ValueError`` unless ``value`` is a sized, indexable sequence (and not a string)."""
    if isinstance(value, (str, bytes)) or not hasattr(value, "__len__") or not hasattr(
            value, "__getitem__"):
        raise ValueError(f"{name}: expected a sequence (one entry per frame), got "
                         f"{type(value).__name__}")
