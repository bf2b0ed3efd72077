"""Network weights as ``.npz`` files: a flat ``name -> array`` state, readable by numpy alone.

The shipped weights (``freealign/weights/gnn.npz``, ``pcagm.npz``) and what ``freealign train``
writes use this format; each file has a ``.json`` record beside it. Files are read with
``allow_pickle=False``, so loading runs no code from the file.
"""

from __future__ import annotations

import io
import zipfile
from collections.abc import Mapping
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

__all__ = ["load_state", "save_state"]


def save_state(path: str | Path, state: Mapping[str, NDArray]) -> Path:
    """Write ``state`` (parameter name -> array, e.g. a torch ``state_dict`` converted to
    numpy) to ``path`` (``.npz``, compressed); its folder is created.

    Raises:
        ValueError: ``path`` does not end in ``.npz``, or a value is not a numeric array.
    """
    path = Path(path)
    if path.suffix != ".npz":
        raise ValueError(f"path: expected a .npz file, got {path}")
    arrays = {}
    for name, value in state.items():
        array = np.asarray(value)
        if array.dtype.kind not in "biuf":
            raise ValueError(f"state[{name!r}]: expected a numeric array, got dtype {array.dtype}")
        arrays[name] = array
    path.parent.mkdir(parents=True, exist_ok=True)
    buffer = io.BytesIO()
    np.savez_compressed(buffer, **arrays)
    path.write_bytes(buffer.getvalue())
    return path


def load_state(path: str | Path) -> dict[str, NDArray]:
    """The ``name -> array`` state of an ``.npz`` file written by :func:`save_state`.

    Raises:
        FileNotFoundError: no such file.
        ValueError: not an ``.npz`` archive of plain numeric arrays.
    """
    path = Path(path)
    try:
        archive = np.load(path, allow_pickle=False)
    except FileNotFoundError:
        raise
    except (ValueError, OSError, EOFError, zipfile.BadZipFile) as exc:
        raise ValueError(f"{path}: not an .npz file of weights ({exc})") from exc
    if not isinstance(archive, np.lib.npyio.NpzFile):  # a .npy array: bad input, not a type
        raise ValueError(f"{path}: not an .npz file of weights (a single array)")  # noqa: TRY004
    with archive:
        try:
            state = {name: archive[name] for name in archive.files}
        except (ValueError, OSError, zipfile.BadZipFile) as exc:
            raise ValueError(f"{path}: not an .npz file of plain arrays ({exc})") from exc
    for name, array in state.items():
        if array.dtype.kind not in "biuf":
            raise ValueError(f"{path}: {name!r} is not a numeric array (dtype {array.dtype})")
    return state
