"""One scene per fresh interpreter: ``python -m freealign.sim.worker REQUEST REPLY``.

libsumo holds one simulation per process and cannot be restarted reliably in the same process
(SUMO 1.28 crashes at random on a second ``start`` after ``close``), so every scene runs in a
new ``python`` process. A new interpreter (not ``fork``) inherits no threads or libsumo state
of the caller and needs no ``if __name__ == "__main__"`` guard in the caller's script. The
request and the reply are pickle files in the run's private temporary folder; log records of
the child are replayed through the parent's loggers.
"""

from __future__ import annotations

import logging
import pickle
import subprocess
import sys
import traceback
from pathlib import Path

import numpy as np

from freealign.sim.presets import SimConfig
from freealign.sim.records import SimFrame
from freealign.sim.scene import SceneSetupError, run_scene

__all__ = ["main", "run_scene_isolated"]

log = logging.getLogger(__name__)


class _Collect(logging.Handler):
    def __init__(self) -> None:
        super().__init__(level=logging.DEBUG)
        self.records: list[tuple[str, int, str]] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.records.append((record.name, record.levelno, record.getMessage()))


def run_scene_isolated(config: SimConfig, scene: int, n_frames: int, rng: np.random.Generator,
                       workdir: Path) -> list[SimFrame]:
    """:func:`freealign.sim.scene.run_scene` in a fresh Python process.

    Raises:
        SceneSetupError: the scene cannot host its agents, or SUMO crashed on it.
        RuntimeError: any other failure in the child (its traceback in the message).
    """
    request = Path(workdir) / f"scene_{scene}_request.pkl"
    reply = Path(workdir) / f"scene_{scene}_reply.pkl"
    reply.unlink(missing_ok=True)
    request.write_bytes(pickle.dumps((config, scene, n_frames, rng, str(workdir))))
    done = subprocess.run([sys.executable, "-m", "freealign.sim.worker", str(request),
                           str(reply)], capture_output=True, text=True, check=False)
    request.unlink(missing_ok=True)
    if done.stderr.strip():
        log.debug("scene %d worker stderr: %s", scene, done.stderr.strip()[-2000:])
    if done.returncode != 0 or not reply.is_file():
        raise SceneSetupError(f"the SUMO process died (exit {done.returncode}): "
                              f"{done.stderr.strip()[-500:]}")
    status, payload, records = pickle.loads(reply.read_bytes())
    reply.unlink(missing_ok=True)
    for name, level, message in records:
        logging.getLogger(name).log(level, message)
    if status == "ok":
        return payload
    if status == "setup":
        raise SceneSetupError(payload)
    if status == "value":
        raise ValueError(payload)
    raise RuntimeError(f"scene {scene} failed in its worker process:\n{payload}")


def main(argv: list[str] | None = None) -> int:
    """Entry point of the child: run the pickled request, write the pickled reply."""
    request, reply = (argv if argv is not None else sys.argv[1:])[:2]
    collect = _Collect()
    root = logging.getLogger("freealign")
    root.addHandler(collect)
    root.setLevel(logging.DEBUG)
    root.propagate = False
    config, scene, n_frames, rng, workdir = pickle.loads(Path(request).read_bytes())
    try:
        result = ("ok", run_scene(config, scene, n_frames, rng, Path(workdir)))
    except SceneSetupError as exc:
        result = ("setup", str(exc))
    except ValueError as exc:
        result = ("value", str(exc))
    except Exception:  # noqa: BLE001 (reported to the parent with its traceback)
        result = ("error", traceback.format_exc())
    Path(reply).write_bytes(pickle.dumps((*result, collect.records)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
