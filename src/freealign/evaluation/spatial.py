"""Run aligners over many pairs with known truth and collect docs/design.md section 5 outcomes.

* :func:`frame_cases` / :func:`v2xsim_cases` turn frames (any loader's, the simulator's) into
  :class:`PairCase` s, every ordered agent pair with its true transform and ``n_common``;
* :func:`evaluate` runs one aligner over cases, each call timed;
* :data:`METHODS`, :func:`aligner_for` and :func:`evaluate_methods` run named methods side by
  side on the same cases, optionally spread over processes (each call timed in its worker);
* :func:`by_n_common` breaks outcomes down by ``n_common`` (:data:`N_COMMON_BINS`).

The metrics themselves are :mod:`freealign.evaluation.metrics`.
"""

from __future__ import annotations

import functools
import multiprocessing
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path

import numpy as np
from tqdm import tqdm

from freealign._extras import require
from freealign._validation import check_count
from freealign.align import AlignResult
from freealign.datasets.cases import PairCase
from freealign.evaluation.metrics import PairOutcome
from freealign.geometry import pose_error

__all__ = [
    "METHODS",
    "METHOD_MODULES",
    "N_COMMON_BINS",
    "aligner_for",
    "by_n_common",
    "evaluate",
    "evaluate_methods",
    "require_method",
]

Aligner = Callable[..., AlignResult]

METHODS = ("freealign", "oracle", "icp", "greedy", "rrwm", "ipfp", "sm", "pcagm")
"""Method names :func:`aligner_for` knows: :func:`freealign.align`; the baselines of
:mod:`freealign.baselines.classic` (``oracle`` on the true correspondences, ``icp`` from the identity,
``greedy``, the authors' search); the graph-matching baselines of :mod:`freealign.baselines.graph_matching`
(``rrwm``, ``ipfp``, ``sm``) and :func:`freealign.baselines.pcagm.pcagm_align` (``pcagm``)."""

METHOD_MODULES: dict[str, tuple[str, ...]] = {
    "rrwm": ("pygmtools",), "ipfp": ("pygmtools",), "sm": ("pygmtools",),
    "pcagm": ("pygmtools", "torch")}
"""The optional packages a method needs (the ``baselines`` extra); other methods need none."""

N_COMMON_BINS: tuple[tuple[str, int, int | None], ...] = (
    ("0", 0, 0), ("1", 1, 1), ("2", 2, 2), ("3", 3, 3), ("4", 4, 4), ("5", 5, 5),
    ("6-9", 6, 9), (">=10", 10, None))
"""``n_common`` bins (label, lowest, highest or None) of the histogram and breakdowns."""


def evaluate(aligner: Aligner, cases: Iterable[PairCase], *, progress: bool = True,
             **kwargs) -> list[PairOutcome]:
    """Call ``aligner(ego_boxes, collab_boxes, ego_labels=..., ...)`` on every case, timed
    (wall clock, ms)."""
    outcomes = []
    for case in tqdm(list(cases), disable=not progress, desc="pairs", unit="pair"):
        start = time.perf_counter()
        res = aligner(case.ego_boxes, case.collab_boxes, ego_labels=case.ego_labels,
                      collab_labels=case.collab_labels, ego_scores=case.ego_scores,
                      collab_scores=case.collab_scores, **kwargs)
        ms = (time.perf_counter() - start) * 1e3
        T = res.transform if res.success else res.estimate
        dt, dr = pose_error(T, case.T_true)
        outcomes.append(PairOutcome(n_common=case.n_common, accepted=res.success,
                                    translation_error_m=dt, rotation_error_deg=dr,
                                    time_ms=ms, reason=res.reason))
    return outcomes


# --------------------------------------------------------------------------------------------
# named methods side by side


def require_method(method: str, feature: str | None = None) -> None:
    """Check that the packages of ``method`` (:data:`METHOD_MODULES`) are installed.

    Args:
        method: a name of :data:`METHODS`.
        feature: what needs it, in words (default: ``method 'NAME'``).

    Raises:
        MissingExtraError: one is not; the message names the extra (``freealign[baselines]``).
    """
    modules = METHOD_MODULES.get(method, ())
    if modules:
        require(feature or f"method {method!r}", "baselines", modules)


def aligner_for(method: str, case: PairCase) -> Aligner:
    """The method (one of :data:`METHODS`) as an aligner with :func:`freealign.align`'s call
    shape; ``oracle`` is bound to the case's true correspondences (computed here, outside any
    timed call). Modules are imported on first use (pygmtools, torch).

    Raises:
        ValueError: an unknown method, or no PCA-GM weights.
        MissingExtraError: the method's packages (pygmtools, torch) are missing.
    """
    if method == "freealign":
        from freealign.align import align

        return align
    if method in ("oracle", "icp", "greedy"):
        from freealign.baselines import classic as baselines

        if method == "oracle":
            matches = baselines.true_correspondences(case.ego_boxes, case.collab_boxes,
                                                     case.T_true)
            return functools.partial(baselines.oracle_align, true_matches=matches)
        return baselines.icp_align if method == "icp" else baselines.greedy_align
    require_method(method)
    if method in ("rrwm", "ipfp", "sm"):
        from freealign.baselines import graph_matching as baselines_gm

        return {"rrwm": baselines_gm.rrwm_align, "ipfp": baselines_gm.ipfp_align,
                "sm": baselines_gm.sm_align}[method]
    if method == "pcagm":
        from freealign.baselines.pcagm import pcagm_align, weights_path

        weights = Path(weights_path())
        if not weights.is_file() or not weights.with_suffix(".json").is_file():
            raise ValueError(f"pcagm: no trained weights at {weights} (and its .json record); "
                             "train them with python -m freealign.baselines.pcagm_train")
        return pcagm_align
    raise ValueError(f"method: expected one of {', '.join(METHODS)}, got {method!r}")


def _guarded(aligner: Aligner) -> Aligner:
    """``aligner`` with a ``ValueError`` (an input a baseline refuses, e.g. more boxes than
    its ``max_boxes``) turned into a rejection whose reason starts with ``error:``."""

    def call(*args, **kwargs) -> AlignResult:
        try:
            return aligner(*args, **kwargs)
        except ValueError as exc:
            return AlignResult(success=False, transform=np.eye(3),
                               matches=np.zeros((0, 2), dtype=np.int64), score=float("inf"),
                               reason=f"error: {exc}")

    return call


def evaluate_case(task: tuple[Sequence[str], PairCase]) -> dict[str, PairOutcome]:
    """Every method of ``task = (methods, case)`` on the case, each call timed by
    :func:`evaluate` in the calling process."""
    methods, case = task
    return {m: evaluate(_guarded(aligner_for(m, case)), [case], progress=False)[0]
            for m in methods}


def evaluate_methods(
    cases: Sequence[PairCase], methods: Sequence[str], *, jobs: int = 1, progress: bool = True,
) -> dict[str, list[PairOutcome]]:
    """Outcomes per method, in case order, all methods on the same cases.

    Each process first makes one untimed warm-up call per method (imports, weight loading);
    then every case is aligned by every method in turn, each call timed where it runs. With
    ``jobs > 1`` the cases are spread over that many processes (forked, or spawned when torch
    is already loaded here: a forked child cannot use the parent's torch thread pools, and a
    spawned one needs the caller's ``__main__`` behind an ``if __name__ == "__main__"``
    guard); the outcomes equal those of ``jobs=1`` except the times (every method is
    deterministic).

    Args:
        cases: the pairs.
        methods: names from :data:`METHODS` (duplicates are dropped).
        jobs: worker processes (1: run here).
        progress: show a tqdm bar.

    Raises:
        ValueError: an unknown method, ``jobs < 1`` or no cases.
        MissingExtraError: a method's packages are not installed.
    """
    methods = tuple(dict.fromkeys(methods))
    for m in methods:
        if m not in METHODS:
            raise ValueError(f"method: expected one of {', '.join(METHODS)}, got {m!r}")
        require_method(m)
    check_count("jobs", jobs, 1)
    cases = list(cases)
    if not cases:
        raise ValueError("cases: expected at least one pair, got none")
    tasks = [(methods, case) for case in cases]
    bar = functools.partial(tqdm, total=len(tasks), desc="pairs", unit="pair",
                            disable=not progress, smoothing=0.05)
    if jobs == 1:
        evaluate_case(tasks[0])
        results = [evaluate_case(t) for t in bar(tasks)]
    else:
        # fork is cheap and needs no importable __main__; but a parent that has loaded torch
        # may hold thread pools that a forked child cannot use, so spawn then
        context = multiprocessing.get_context("spawn" if "torch" in sys.modules else "fork")
        with context.Pool(min(jobs, len(tasks)), initializer=evaluate_case,
                          initargs=(tasks[0],)) as pool:
            results = list(bar(pool.imap(evaluate_case, tasks, chunksize=4)))
    return {m: [r[m] for r in results] for m in methods}


def _in_bin(n_common: int, low: int, high: int | None) -> bool:
    return n_common >= low and (high is None or n_common <= high)


def by_n_common(outcomes: Sequence[PairOutcome]) -> list[dict]:
    """Per bin of :data:`N_COMMON_BINS`: ``n_common`` (the bin's label), ``n_pairs``,
    ``n_correct``, ``n_false_accepts``, ``n_rejected``, ``recall`` (correct / pairs, None
    for bins below 3, which are not solvable) and ``false_accept_rate`` (false accepts /
    pairs, None for an empty bin)."""
    rows = []
    for label, low, high in N_COMMON_BINS:
        sub = [o for o in outcomes if _in_bin(o.n_common, low, high)]
        n_correct = sum(o.correct for o in sub)
        n_fa = sum(o.false_accept for o in sub)
        rows.append({
            "n_common": label,
            "n_pairs": len(sub),
            "n_correct": n_correct,
            "n_false_accepts": n_fa,
            "n_rejected": sum(not o.accepted for o in sub),
            "recall": n_correct / len(sub) if sub and low >= 3 else None,
            "false_accept_rate": n_fa / len(sub) if sub else None,
        })
    return rows
