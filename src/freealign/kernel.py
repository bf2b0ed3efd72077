"""Which implementation of the search's hot loops runs: the numpy reference or compiled kernels.

Two paths compute the same thing:

* ``"numpy"``: the reference, vectorized numpy (always available);
* ``"numba"``: loops compiled by numba (the ``fast`` extra, ``pip install 'freealign[fast]'``,
  :mod:`freealign._numba`) for the anchor ranking (:func:`freealign.mass.anchor_ranking`), the
  expansion of the first anchors (:func:`freealign.mass.search`), the ranking of what it grew
  (:func:`freealign.align.rank_hypotheses`, one call), the consistency pass of the
  finished subgraphs, the batched scoring (:class:`freealign.scoring.PairTables`: fit,
  association and evidence of every candidate in one call), the fit / re-association loop of
  the decision, the evidence of a known pose (:func:`freealign.align.evidence_under`: the
  pair tables, the association, that loop and the evidence in one call), the test of whether
  two transforms differ, and the short tracks (all of a frame's in one call: their one-to-one
  association, with scipy's assignment method and tie-breaks, and their lines) and the
  sub-frame fit of the temporal search
  (:func:`freealign.temporal.tracks.estimate_motion`,
  :func:`freealign.temporal.tracks.associate_frames`,
  :func:`freealign.temporal.subframe.fit_subframe`). The learned-feature
  test (``MassConfig.feature_test``) always runs on numpy.

The kernels repeat the reference's arithmetic (same floating-point types and order, numpy's
pairwise summation, the same tie-breaking) but for ``arctan2`` and ``exp``, which numpy on an
AVX-512 CPU computes with its own SIMD code and the kernels with the C library's (they differ
in the last bit on a few percent of inputs), and the rigid fit of a match list, which sums in
a loop where numpy calls BLAS. Both paths give the same matches and verdicts, and transforms
within 1e-9 (``tests/core/test_kernel.py``). numba is imported on the first call that needs
it, never by ``import freealign``; its compiled code is cached on disk, so only the first
process on a machine pays the compilation (about 35 s here; a later process loads it in
about 0.3 s).

The choice, in order: :func:`use` (in-process), else the environment variable
``FREEALIGN_KERNEL`` (``numpy``, ``numba`` or ``auto``; read once, at the first search of the
process), else ``auto``: numba when it is installed, numpy otherwise. :func:`active` says
which path runs.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from types import ModuleType

import numpy as np
from numpy.typing import NDArray

from freealign._extras import missing_extra, require

__all__ = ["ENV_VAR", "KERNELS", "active", "compiled", "compiled_labels", "describe", "use"]

ENV_VAR = "FREEALIGN_KERNEL"
"""The environment variable that picks the path: ``numpy``, ``numba`` or ``auto``."""

KERNELS = ("numpy", "numba")
"""The paths, the reference first."""

_CHOICES = (*KERNELS, "auto")
_selected: str | None = None
_numba_installed: bool | None = None
_environment: str | None = None
_resolved: tuple[tuple[str | None, str, bool | None], str] | None = None


def _check(name: object, what: str) -> str:
    if not isinstance(name, str) or name.lower() not in _CHOICES:
        raise ValueError(f"{what}: expected one of {', '.join(_CHOICES)}, got {name!r}")
    return name.lower()


def _have_numba() -> bool:
    global _numba_installed
    if _numba_installed is None:
        _numba_installed = missing_extra("fast") is None
    return _numba_installed


def active() -> str:
    """The path the search runs now: ``"numpy"`` or ``"numba"``.

    Raises:
        ValueError: ``FREEALIGN_KERNEL`` holds something other than numpy, numba or auto.
        freealign._extras.MissingExtraError: numba was asked for and is not installed.
    """
    global _resolved, _environment
    if _environment is None:
        _environment = os.environ.get(ENV_VAR) or "auto"
    key = (_selected, _environment, _numba_installed)
    if _resolved is not None and _resolved[0] == key:
        return _resolved[1]  # the search asks on every stage: answer from the last lookup
    choice = _selected if _selected is not None else _check(_environment, ENV_VAR)
    if choice == "auto":
        choice = "numba" if _have_numba() else "numpy"
    elif choice == "numba":
        require("the compiled kernel (FREEALIGN_KERNEL=numba)", "fast")
    _resolved = ((_selected, _environment, _numba_installed), choice)
    return choice


def describe() -> str:
    """The path that runs, in words, for version strings and benchmark records; never raises
    (a bad ``FREEALIGN_KERNEL`` or a missing numba is described, not raised)."""
    try:
        name = active()
    except (ValueError, ImportError) as exc:
        return f"unusable: {exc}"
    if name == "numba":
        from importlib.metadata import version

        return f"numba {version('numba')}"
    return "numpy" + ("" if _have_numba() else " (numba not installed)")


@contextmanager
def use(name: str) -> Iterator[str]:
    """Run the enclosed code on path ``name`` (``"numpy"``, ``"numba"`` or ``"auto"``),
    whatever ``FREEALIGN_KERNEL`` says; yields the path that runs (:func:`active`). Not
    thread-safe: it sets a process-wide choice.

    Raises:
        ValueError: ``name`` is not one of those.
        freealign._extras.MissingExtraError: ``"numba"`` and numba is not installed.
    """
    global _selected
    choice = _check(name, "name")
    previous = _selected
    _selected = choice
    try:
        yield active()
    finally:
        _selected = previous


def compiled() -> ModuleType:
    """The compiled kernels (:mod:`freealign._numba`), imported (and numba with them) on the
    first call."""
    import freealign._numba

    return freealign._numba


def compiled_labels(labels_a: NDArray[np.int64] | None, labels_b: NDArray[np.int64] | None
                    ) -> tuple[NDArray[np.int64], NDArray[np.int64], bool]:
    """The label arguments of the compiled kernels that compare labels
    (:func:`freealign._numba.associate_centres`, ``subframe_refine``, ``pose_judgement``):
    both ``(N,)`` / ``(M,)`` int label arrays and True when both are given, else two empty
    arrays and False (labels are used only when both sides have them)."""
    if labels_a is None or labels_b is None:
        return _NO_LABELS, _NO_LABELS, False
    return labels_a, labels_b, True


_NO_LABELS = np.zeros(0, dtype=np.int64)
