"""Road networks for the simulator: generated ones (``netgenerate``) and those SUMO ships.

The networks shipped with eclipse-sumo under ``tools/game/`` are SUMO's game scenarios, whose
traffic lights wait for a player (phases of 1,000-10,000 s). Any such network gets fixed-time
programs rebuilt by ``netconvert --tls.rebuild`` before it is used. Install paths come from the
``sumo`` package (``sumo.SUMO_HOME``), never from hard-coded locations. SUMO is the ``sim``
extra (``pip install 'freealign[sim]'``): nothing imports it before a simulation starts, and
:func:`require_simulator` says what to install when it is missing.
"""

from __future__ import annotations

import hashlib
import logging
import os
import subprocess
import sys
from pathlib import Path
from types import ModuleType

import numpy as np

from freealign._extras import require

__all__ = [
    "GAME_NETWORKS",
    "GENERATED_NETWORKS",
    "MAX_FIXED_PHASE_S",
    "NETWORKS",
    "import_libsumo",
    "prepare_network",
    "require_simulator",
    "sumo_binary",
    "sumo_home",
]

log = logging.getLogger(__name__)

GAME_NETWORKS: dict[str, str] = {
    "fkk_in": "fkk_in/ingolstadt.net.xml.gz",
    "bs3d": "bs3d/bs.net.xml",
    "A10KW": "A10KW/osm.net.xml",
    "fokr_bs_demo": "fokr_bs_demo/fokr_bs.net.xml.gz",
    "DRT": "DRT/osm.net.xml",
    "corridor": "corridor/corridor.net.xml",
}
"""Real networks shipped under ``tools/game/``: an Ingolstadt intersection, Braunschweig's inner
ring, the A10 motorway near Berlin, the DLR research intersection in Braunschweig, the
OpenStreetMap town of the demand-responsive-transport game (``DRT``) and an arterial with a row
of signalised junctions (``corridor``). ``DRT`` and ``corridor`` belong to the simulator's test
split only (:mod:`freealign.evaluation.splits`): no preset draws them."""

GENERATED_NETWORKS = ("grid", "spider")
"""Networks built by ``netgenerate`` with parameters drawn per scene."""

NETWORKS = (*GENERATED_NETWORKS, *GAME_NETWORKS)

MAX_FIXED_PHASE_S = 120.0
"""A traffic-light phase longer than this (s) marks a program that waits for a player."""


def require_simulator(feature: str = "freealign.sim") -> None:
    """Check that SUMO (libsumo, sumolib, eclipse-sumo) is installed, without importing it.

    Raises:
        MissingExtraError: it is not; the message starts with ``feature`` and names the extra.
    """
    require(feature, "sim")


def import_libsumo() -> ModuleType:
    """The ``libsumo`` module, imported on first use (a simulation starting).

    Raises:
        MissingExtraError: libsumo is not installed.
    """
    require("the SUMO traffic simulation", "sim", ("libsumo",))
    import libsumo

    return libsumo


def sumo_home() -> Path:
    """The eclipse-sumo install folder (``sumo.SUMO_HOME``).

    Raises:
        MissingExtraError: eclipse-sumo is not installed.
    """
    require("the SUMO tools", "sim", ("sumo",))
    import sumo

    return Path(sumo.SUMO_HOME)


def sumo_binary(name: str) -> Path:
    """Path of a SUMO executable (``netgenerate``, ``netconvert``...) of the installed wheel."""
    suffix = ".exe" if sys.platform == "win32" else ""
    path = sumo_home() / "bin" / f"{name}{suffix}"
    if not path.is_file():
        raise RuntimeError(f"SUMO executable {name!r} not found at {path}; is eclipse-sumo "
                           "installed (python3 -m pip install eclipse-sumo)?")
    return path


def _run(args: list[str]) -> None:
    env = dict(os.environ)
    env.setdefault("SUMO_HOME", str(sumo_home()))
    done = subprocess.run(args, capture_output=True, text=True, env=env, check=False)
    if done.returncode != 0:
        raise RuntimeError(f"{Path(args[0]).name} failed (exit {done.returncode}): "
                           f"{done.stderr.strip()[-2000:]}")


def _generated_args(name: str, rng: np.random.Generator) -> list[str]:
    lanes = int(rng.choice([1, 2, 2, 3]))
    common = [f"--default.lanenumber={lanes}", "--default.speed=13.89", "--tls.guess=true", "--tls.default-type=actuated",
              "--no-turnarounds=true", "--junctions.corner-detail=5"]
    if name == "grid":
        n = int(rng.integers(4, 7))
        length = float(rng.uniform(80.0, 140.0))
        return ["--grid", f"--grid.number={n}", f"--grid.length={length:.1f}",
                "--grid.attach-length=100", *common]
    arms = int(rng.integers(4, 8))
    circles = int(rng.integers(3, 6))
    radius = float(rng.uniform(60.0, 110.0))
    return ["--spider", f"--spider.arm-number={arms}", f"--spider.circle-number={circles}",
            f"--spider.space-radius={radius:.1f}", "--spider.omit-center=true", *common]


def _longest_phase_s(net: Path) -> float:
    require("reading a SUMO network", "sim", ("sumolib",))
    import sumolib

    durations = [float(p.duration) for p in sumolib.xml.parse_fast(str(net), "phase",
                                                                     ["duration"])]
    return max(durations, default=0.0)


def prepare_network(name: str, workdir: Path, rng: np.random.Generator) -> Path:
    """A SUMO ``.net.xml`` for network ``name``, built under ``workdir`` when needed.

    Args:
        name: one of :data:`NETWORKS`.
        workdir: a writable folder; built networks are cached there by their parameters.
        rng: draws the parameters of a generated network (grid size, block length, lanes).

    Returns:
        Path of the network file (the shipped file itself when it needs no change).

    Raises:
        ValueError: unknown network name.
        RuntimeError: a SUMO tool failed or is missing.
    """
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    if name in GENERATED_NETWORKS:
        args = _generated_args(name, rng)
        key = hashlib.sha1(" ".join(args).encode()).hexdigest()[:12]
        out = workdir / f"{name}_{key}.net.xml"
        if not out.is_file():
            _run([str(sumo_binary("netgenerate")), *args, "--seed=1", "--no-warnings=true",
                  f"--output-file={out}"])
            log.info("generated %s network %s", name, out.name)
        return out
    if name not in GAME_NETWORKS:
        raise ValueError(f"network: expected one of {list(NETWORKS)}, got {name!r}")
    source = sumo_home() / "tools" / "game" / GAME_NETWORKS[name]
    if not source.is_file():
        raise RuntimeError(f"network {name!r}: {source} is missing from the eclipse-sumo "
                           "install")
    if _longest_phase_s(source) <= MAX_FIXED_PHASE_S:
        return source
    out = workdir / f"{name}_fixed_tls.net.xml"
    if not out.is_file():
        _run([str(sumo_binary("netconvert")), f"--sumo-net-file={source}", "--tls.rebuild=true",
              "--tls.default-type=actuated", "--no-warnings=true", f"--output-file={out}"])
        log.info("rebuilt fixed-time traffic lights of %s -> %s", name, out.name)
    return out
