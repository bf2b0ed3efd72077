"""Text and JSON output shared by the reports (command line, benchmarks): numbers with a fixed
number of decimals, and plain JSON values."""

from __future__ import annotations

import math

import numpy as np

MISSING = "–"
"""What a missing number (None, NaN, inf) is shown as."""


def is_missing(x: object) -> bool:
    """Whether ``x`` is None or a float that is not finite."""
    return x is None or (isinstance(x, (float, np.floating)) and not math.isfinite(x))


def fmt(x: float | None, digits: int = 2, unit: str = "", *, missing: str = MISSING) -> str:
    """``x`` with ``digits`` decimals and an optional unit; ``missing`` when it is None, NaN or
    inf."""
    if is_missing(x):
        return missing
    return f"{x:.{digits}f}{unit}"


def jsonable(x: object) -> object:
    """``x`` as plain JSON values: dict keys become strings, tuples lists, numpy scalars and
    arrays Python ones, NaN / inf null."""
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return jsonable(x.tolist())
    if isinstance(x, np.generic):
        return jsonable(x.item())
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x
