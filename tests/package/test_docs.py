"""The documentation matches the project: the README's front door, module paths, links, citations.

* README.md is at most :data:`MAX_README_LINES` lines and opens with the two set-up commands;
* every dotted ``freealign.x.y`` name in README.md, docs/*.md and benchmarks/README.md names a
  module or attribute of the package (a name whose import needs a missing optional extra is
  skipped, with that extra named);
* every relative link in those files points to an existing file, and an ``#anchor`` to a
  heading of it;
* nothing in src/ or benchmarks/ cites a design document outside the repository, and every
  "docs/design.md section N" that code cites is a section of docs/design.md.
"""

from __future__ import annotations

import importlib
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
MAX_README_LINES = 150
SETUP_COMMANDS = (
    'python3 -m pip install -e ".[plot]" && freealign demo --out scene.png',
    'python3 -m pip install -e ".[test]" && OMP_NUM_THREADS=1 python3 -m pytest',
)
DOTTED = re.compile(r"\bfreealign(?:\.[A-Za-z_]\w*)+")
LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)\)")
HEADING = re.compile(r"^#{1,6}\s+(.*?)\s*$", re.MULTILINE)
CITATION = re.compile(r"docs/design\.md\s+section\s+(\d+)")


def _documents() -> list[Path]:
    docs = sorted((ROOT / "docs").glob("*.md"))
    return [ROOT / "README.md", ROOT / "benchmarks" / "README.md", *docs]


def _resolve(name: str) -> None:
    """Import the longest module prefix of ``name`` and look the rest up as attributes;
    raises ``LookupError`` when it names nothing, ``ModuleNotFoundError`` (another package's
    name in ``.name``) when the import needs a missing dependency."""
    parts = name.split(".")
    for i in range(len(parts), 0, -1):
        module_name = ".".join(parts[:i])
        try:
            obj = importlib.import_module(module_name)
        except ModuleNotFoundError as exc:
            if exc.name is not None and (exc.name == module_name
                                         or module_name.startswith(exc.name + ".")):
                continue  # not a module: try a shorter prefix
            raise
        for attr in parts[i:]:
            if not hasattr(obj, attr):
                raise LookupError(f"{name}: {module_name} has no attribute {attr!r}")
            obj = getattr(obj, attr)
        return
    raise LookupError(f"{name}: no such module")


def _slug(heading: str) -> str:
    """The anchor GitHub gives a Markdown heading."""
    text = heading.strip().lower()
    text = re.sub(r"[^\w\- ]", "", text)
    return text.replace(" ", "-")


def test_readme_is_a_short_front_door_that_opens_with_the_two_commands():
    lines = (ROOT / "README.md").read_text().splitlines()
    assert len(lines) <= MAX_README_LINES, f"README.md has {len(lines)} lines"
    body = [line for line in lines[1:] if line.strip()]
    assert lines[0].startswith("# "), lines[0]
    assert body[:4] == ["```bash", *SETUP_COMMANDS, "```"], body[:4]


def test_no_readme_paragraph_is_a_wall_of_text():
    paragraphs = re.split(r"\n\s*\n", (ROOT / "README.md").read_text())
    prose = [p for p in paragraphs if not p.lstrip().startswith(("```", "|", "-", "#"))]
    longest = max(len(p.splitlines()) for p in prose)
    assert longest <= 8, f"a README paragraph of {longest} lines"


def test_every_dotted_module_path_in_the_docs_exists():
    names = {(doc.relative_to(ROOT), name)
             for doc in _documents() for name in DOTTED.findall(doc.read_text())}
    assert len(names) > 20  # the pattern finds the documents' names at all
    missing, needs_extra = [], set()
    for doc, name in sorted(names):
        try:
            _resolve(name)
        except LookupError as exc:
            missing.append(f"{doc}: {exc}")
        except ModuleNotFoundError as exc:
            needs_extra.add(exc.name)
    assert missing == []
    if needs_extra:
        pytest.skip(f"some names need missing optional packages: {sorted(needs_extra)}")


def test_the_resolver_rejects_what_does_not_exist():
    _resolve("freealign.temporal.tracks")
    _resolve("freealign.align.AlignConfig")
    with pytest.raises(LookupError):
        _resolve("freealign.tracks")
    with pytest.raises(LookupError):
        _resolve("freealign.align.no_such_name")


def test_every_relative_link_in_the_docs_points_to_an_existing_file():
    broken = []
    for doc in _documents():
        for target in LINK.findall(doc.read_text()):
            if re.match(r"[a-z]+:", target):
                continue  # http(s), mailto
            path_part, _, anchor = target.partition("#")
            path = (doc.parent / path_part).resolve() if path_part else doc
            if not path.is_file():
                broken.append(f"{doc.relative_to(ROOT)}: {target} (no such file)")
            elif anchor and path.suffix == ".md":
                slugs = {_slug(h) for h in HEADING.findall(path.read_text())}
                if anchor not in slugs:
                    broken.append(f"{doc.relative_to(ROOT)}: {target} (no such heading)")
    assert broken == []


def test_the_slug_is_githubs():
    assert (_slug("`temporal.py`: the synchronization table")
            == "temporalpy-the-synchronization-table")
    assert _slug("Speed (`speed.py --worst-case`)") == "speed-speedpy---worst-case"


def test_no_file_cites_a_design_document_outside_the_repository():
    needles = ("DESIGN" + ".md", "shared/" + "DESIGN")
    offenders = []
    for folder in ("src", "benchmarks"):
        for path in (ROOT / folder).rglob("*"):
            if path.is_file() and path.suffix in {".py", ".md", ".json", ".txt", ".toml"}:
                text = path.read_text(errors="replace")
                offenders += [f"{path.relative_to(ROOT)}: {n}" for n in needles if n in text]
    assert offenders == []


def test_the_package_names_no_file_outside_the_repository():
    """The installed package never has the shared data beside it: it cites the project's docs."""
    needles = ("shared/" + "data", "../" + "shared")
    offenders = [f"{path.relative_to(ROOT)}: {n}"
                 for path in (ROOT / "src" / "freealign").rglob("*")
                 if path.is_file() and path.suffix in {".py", ".md", ".json", ".txt"}
                 for n in needles if n in path.read_text(errors="replace")]
    assert offenders == []


def test_cited_design_sections_exist():
    design = (ROOT / "docs" / "design.md").read_text()
    sections = set(re.findall(r"^## (\d+)\. ", design, re.MULTILINE))
    cited = set()
    for folder in ("src", "tests", "benchmarks"):
        for path in (ROOT / folder).rglob("*.py"):
            cited.update(CITATION.findall(path.read_text()))
    assert cited, "no code cites docs/design.md"
    assert cited <= sections, f"cited sections {sorted(cited - sections)} are not in design.md"
