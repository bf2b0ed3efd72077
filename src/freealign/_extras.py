"""The optional extras of the package and the check that names the one to install.

``pip install freealign`` is the core (numpy, scipy, shapely, tqdm, pyyaml); these extras add:

* ``plot``: matplotlib (pictures: ``freealign demo``, :mod:`freealign.plotting`);
* ``sim``: the SUMO traffic simulator (:mod:`freealign.sim`, ``freealign simulate``);
* ``baselines``: pygmtools and torch (graph-matching baselines, PCA-GM);
* ``train``: torch (``freealign train``, training PCA-GM);
* ``ros``: rosbags (ROS 2 bags: :mod:`freealign.streams.rosbag`, ``freealign align-bag``);
* ``live``: Eclipse Zenoh (the live runtime: :mod:`freealign.live`, ``freealign node``,
  ``freealign replay``, ``freealign view``);
* ``fast``: numba (the compiled kernels of the search, :mod:`freealign.kernel`).
"""

from __future__ import annotations

import importlib.util

__all__ = ["EXTRAS", "MODULE_EXTRAS", "MissingExtraError", "missing_extra", "require"]

EXTRAS: dict[str, tuple[str, tuple[str, ...]]] = {
    "plot": ("matplotlib", ("matplotlib",)),
    "sim": ("the simulator (SUMO)", ("libsumo", "sumolib", "sumo")),
    "baselines": ("the graph-matching baselines (pygmtools, torch)", ("pygmtools", "torch")),
    "train": ("torch", ("torch",)),
    "ros": ("rosbags", ("rosbags",)),
    "live": ("eclipse-zenoh", ("zenoh",)),
    "fast": ("numba", ("numba",)),
}
"""Extra name -> (what it provides, in words; the top-level modules it installs)."""

MODULE_EXTRAS: dict[str, str] = {"matplotlib": "plot", "libsumo": "sim", "sumolib": "sim",
                                 "sumo": "sim", "pygmtools": "baselines", "torch": "train",
                                 "rosbags": "ros", "zenoh": "live",
                                 "numba": "fast"}
"""Top-level module -> the extra that installs it (torch: also in ``baselines``)."""


class MissingExtraError(ImportError):
    """An optional dependency is not installed; the message names the extra, in one line:
    ``freealign simulate needs the simulator (SUMO): pip install 'freealign[sim]'``.

    Attributes:
        extra: the extra to install (a key of :data:`EXTRAS`).
    """

    def __init__(self, feature: str, extra: str, module: str | None = None) -> None:
        what = EXTRAS[extra][0]
        super().__init__(f"{feature} needs {what}: pip install 'freealign[{extra}]'",
                         name=module)
        self.extra = extra


def _installed(module: str) -> bool:
    try:
        return importlib.util.find_spec(module) is not None
    except (ImportError, ValueError):
        return False


def missing_extra(extra: str, modules: tuple[str, ...] | None = None) -> str | None:
    """The first of ``modules`` (default: all of ``extra``'s) that is not installed, or None."""
    if extra not in EXTRAS:
        raise ValueError(f"extra: expected one of {sorted(EXTRAS)}, got {extra!r}")
    for module in EXTRAS[extra][1] if modules is None else modules:
        if not _installed(module):
            return module
    return None


def require(feature: str, extra: str, modules: tuple[str, ...] | None = None) -> None:
    """Check, without importing them, that ``modules`` (default: all of ``extra``'s) are
    installed.

    Args:
        feature: what needs them, in words (starts the message).
        extra: the extra that installs them (a key of :data:`EXTRAS`).
        modules: top-level module names; None: every module of ``extra``.

    Raises:
        MissingExtraError: one is not installed.
    """
    module = missing_extra(extra, modules)
    if module is not None:
        raise MissingExtraError(feature, extra, module)
