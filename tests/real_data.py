"""Where the tests find the real V2X-Sim export (``../shared/data`` beside the checkout, or
``FREEALIGN_DATA``); tests that need it skip with a message when it is absent."""

from __future__ import annotations

import os
from pathlib import Path


def real_data_folder() -> Path:
    """The folder of the V2X-Sim ``scene_*.jsonl`` files (it may not exist)."""
    root = Path(os.environ.get(
        "FREEALIGN_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"
    ))
    return root / "v2xsim" if (root / "v2xsim").is_dir() else root
