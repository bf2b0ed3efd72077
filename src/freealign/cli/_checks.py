"""Checks every command runs before its work: output paths and optional extras."""

from __future__ import annotations

import os
from pathlib import Path

from freealign._extras import require

__all__ = ["check_output_dir", "check_output_file", "require_extra"]


def check_output_file(path: str | Path, option: str) -> Path:
    """``path`` as a file that can be written: its folder exists and is writable, and the path
    itself is not a folder (nor a read-only file).

    Raises:
        ValueError: it cannot be written; the message starts with ``option``.
    """
    path = Path(path)
    folder = path.parent if str(path.parent) else Path(".")
    if path.is_dir():
        raise ValueError(f"{option}: {path} is a folder, expected a file to write")
    if folder.exists() and not folder.is_dir():
        raise ValueError(f"{option}: {folder} is a file, expected the folder of {path}")
    if not folder.is_dir():
        raise ValueError(f"{option}: the folder {folder} of {path} does not exist")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise ValueError(f"{option}: the folder {folder} is not writable")
    if path.exists() and not os.access(path, os.W_OK):
        raise ValueError(f"{option}: {path} exists and is not writable")
    return path


def check_output_dir(path: str | Path, option: str) -> Path:
    """``path`` as a folder that exists and is writable, or that can be created (its nearest
    existing parent is a writable folder).

    Raises:
        ValueError: it cannot be created or written; the message starts with ``option``.
    """
    path = Path(path)
    existing = path
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    if not existing.is_dir():
        raise ValueError(f"{option}: {existing} is a file, expected a folder")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise ValueError(f"{option}: the folder {existing} is not writable")
    return path


def require_extra(command: str, extra: str, modules: tuple[str, ...] | None = None) -> None:
    """:func:`freealign._extras.require` for ``freealign COMMAND``: the message reads
    ``freealign COMMAND needs ...: pip install 'freealign[EXTRA]'``.

    Raises:
        MissingExtraError: a module of the extra is not installed.
    """
    require(f"freealign {command}", extra, modules)
