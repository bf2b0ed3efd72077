"""The small V2X-Sim sample shipped inside the package (``freealign/data/demo.jsonl``).

Three frames copied verbatim from the JSON Lines export in the V2X-Sim export (docs/datasets.md) (scene 5 frame
50, scene 8 frame 70, scene 27 frame 60; 15 agents, 62 ordered agent pairs). They hold pairs that
share up to 19 detections as well as an agent that shares nothing with the others, so both a
correct alignment and a necessary rejection can be shown without the full data set. Load them
with :func:`freealign.datasets.load_v2xsim`; ``freealign/data/README.md`` names the source.
"""

from __future__ import annotations

import atexit
import shutil
import tempfile
from importlib import resources
from pathlib import Path

__all__ = ["demo_path"]

_DEMO_FILE = "demo.jsonl"
_extracted: Path | None = None


def demo_path() -> Path:
    """Path of the embedded demo file ``demo.jsonl`` (V2X-Sim JSON Lines, one frame a line).

    From a normal (or editable) install this is the file inside the package. From a zipped
    install the file is copied once to a temporary folder that is removed at interpreter exit.
    """
    global _extracted
    resource = resources.files("freealign").joinpath("data", _DEMO_FILE)
    if isinstance(resource, Path):
        return resource
    if _extracted is None or not _extracted.is_file():
        folder = Path(tempfile.mkdtemp(prefix="freealign-demo-"))
        atexit.register(shutil.rmtree, folder, ignore_errors=True)
        target = folder / _DEMO_FILE
        with resources.as_file(resource) as source:
            shutil.copyfile(source, target)
        _extracted = target
    return _extracted
