"""Helpers shared by the benchmark scripts: the machine record, number formatting, Markdown
tables, writing ``results/<name>.json`` + ``results/<name>.md``, and the rate-per-cell curves of
the calibration plots.

The scripts set ``OMP_NUM_THREADS=1`` themselves, before anything imports numpy (docs/design.md
section 5: one process, one thread); this module only records what was in effect.
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
from collections.abc import Sequence
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import scipy

import freealign
from freealign._text import MISSING, fmt, is_missing, jsonable

__all__ = [
    "DEFAULT_DATA",
    "REPO_ROOT",
    "RESULTS_DIR",
    "draw_rates",
    "fmt",
    "fmt_percent",
    "machine_info",
    "machine_markdown",
    "markdown_table",
    "shown_path",
    "verdict",
    "write_results",
]

RESULTS_DIR = Path(__file__).resolve().parent / "results"
REPO_ROOT = Path(__file__).resolve().parents[1]
DEFAULT_DATA = REPO_ROOT.parent / "shared" / "data" / "v2xsim"
"""The shared V2X-Sim detections beside the checkout (override with --data or FREEALIGN_DATA)."""


def shown_path(path: Path) -> str:
    """``path`` relative to the repository root where possible (no machine paths in results)."""
    return os.path.relpath(Path(path).resolve(), REPO_ROOT)


def _cpu_model() -> str:
    """The CPU model from /proc/cpuinfo (``platform.processor()`` is often empty on Linux)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _git(*args: str) -> str | None:
    try:
        out = subprocess.run(["git", *args], cwd=REPO_ROOT, capture_output=True, text=True,
                             check=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip()


def machine_info() -> dict:
    """Where and when a benchmark ran: CPU, kernel, core counts, versions, commit, load."""
    uname = platform.uname()
    status = _git("status", "--porcelain", "--untracked-files=no")
    return {
        "date_utc": datetime.now(UTC).isoformat(timespec="seconds"),
        "processor": platform.processor(),
        "cpu_model": _cpu_model(),
        "uname": f"{uname.system} {uname.node} {uname.release} {uname.version} {uname.machine}",
        "nproc": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity")
        else os.cpu_count(),
        "cpu_count": os.cpu_count(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "scipy": scipy.__version__,
        "freealign": freealign.__version__,
        "git_commit": _git("rev-parse", "HEAD"),
        "git_dirty": None if status is None else bool(status),
        "omp_num_threads": os.environ.get("OMP_NUM_THREADS"),
        "load_average_1_5_15_min": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
        "command": " ".join([Path(sys.argv[0]).name, *sys.argv[1:]]),
    }


def machine_markdown(info: dict) -> str:
    """A few Markdown lines naming the machine of :func:`machine_info`."""
    commit = (info["git_commit"] or "unknown")[:12] + (" (dirty)" if info["git_dirty"] else "")
    load = info["load_average_1_5_15_min"]
    load_text = "n/a" if load is None else " / ".join(f"{x:.2f}" for x in load)
    return (
        f"Machine: {info['cpu_model']} ({info['processor'] or 'processor n/a'}), "
        f"nproc {info['nproc']}, {info['uname']}  \n"
        f"Python {info['python']}, numpy {info['numpy']}, scipy {info['scipy']}, "
        f"freealign {info['freealign']} at {commit}, OMP_NUM_THREADS={info['omp_num_threads']}  \n"
        f"Date (UTC): {info['date_utc']}; load average at start (1/5/15 min): {load_text}  \n"
        f"Command: `{info['command']}`\n"
    )


def fmt_percent(x: float | None, digits: int = 1) -> str:
    """A fraction as a percentage."""
    return MISSING if is_missing(x) else f"{100.0 * x:.{digits}f} %"


def verdict(ok: bool | None) -> str:
    """``pass`` / ``MISS`` for a target; ``not judged`` when the run could not tell."""
    return "not judged" if ok is None else ("pass" if ok else "MISS")


def upper_95(k: int, n: int) -> float | None:
    """The exact (Clopper-Pearson) one-sided 95 % upper bound of a rate seen ``k`` times in
    ``n``; None when ``n`` is 0."""
    if n == 0:
        return None
    from scipy.stats import beta

    return 1.0 if k >= n else float(beta.ppf(0.95, k + 1, n - k))


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[object]]) -> str:
    """A GitHub Markdown table; cells are converted with ``str``."""
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines) + "\n"


def write_results(name: str, data: dict, markdown: str) -> tuple[Path, Path]:
    """Write ``results/<name>.json`` and ``results/<name>.md``, print the Markdown, return the
    two paths."""
    RESULTS_DIR.mkdir(parents=True, exist_ok=True)
    json_path, md_path = RESULTS_DIR / f"{name}.json", RESULTS_DIR / f"{name}.md"
    json_path.write_text(json.dumps(jsonable(data), indent=2, allow_nan=False) + "\n")
    md_path.write_text(markdown)
    print()
    print(markdown)
    print(f"wrote {json_path.relative_to(REPO_ROOT)} and {md_path.relative_to(REPO_ROOT)}")
    return json_path, md_path


def draw_rates(ax, xs: Sequence[float], rates: dict[str, Sequence[float]], floor: float, *,
               highlight: str | None = None, stated: bool = False) -> None:
    """One line per cell of observed rates against ``xs`` on a matplotlib axis, log rate axis,
    a rate of 0 drawn at ``floor`` (dotted); ``highlight`` thick and black; with ``stated``
    (the x values are stated rates) a log x axis and the diagonal observed = stated."""
    x = np.asarray(xs, dtype=float)
    for name, ys in rates.items():
        style = ({"color": "black", "lw": 2.2, "zorder": 3} if name == highlight
                 else {"lw": 1.0, "alpha": 0.7})
        ax.plot(x, np.maximum(np.asarray(ys, dtype=float), floor), marker="o", ms=3, label=name,
                **style)
    if stated:
        ax.plot([x.min(), x.max()], [x.min(), x.max()], "k--", lw=1, label="observed = stated")
        ax.set_xscale("log")
    ax.set_yscale("log")
    ax.axhline(floor, color="grey", lw=0.6, ls=":")
