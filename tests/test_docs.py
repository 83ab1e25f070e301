"""Every Markdown file the code and docs cite exists in the repository, and every cited section
(``docs/odometry.md §2.5``, ``§1.1, §1.3``, ``§2-3``) is a numbered heading of that file, so a
reader of a fresh clone can follow each reference."""
from __future__ import annotations

import os
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SKIP_DIRS = {"build", "dist", "ws", "out", "node_modules"}
# Markdown files that tomgs writes into a workspace or output folder (not documents of the repo).
GENERATED_NAMES = {"metrics.md"}      # tomgs eval writes WS/eval/metrics.md
GENERATED_PATHS = {"OUT/README.md"}   # tomgs simulate writes a README into its output folder

MD_TOKEN = re.compile(r"(?<![\w./-])(\w[\w./-]*\.md)\b")
_NUM = r"\d+(?:\.\d+)*"
_ONE = rf"§\s*{_NUM}(?:\s*[-–]\s*{_NUM})?(?:\s*\(\d+\))?"
SECTIONS = re.compile(rf"\s*(?:{_ONE})(?:\s*(?:,|and)\s*(?:{_ONE}))*")
HEADING = re.compile(rf"^#{{1,6}}\s+({_NUM})\.?(?:\s|$)", re.M)


def _files() -> list[Path]:
    out = []
    for d, dirs, files in os.walk(ROOT):
        dirs[:] = [x for x in dirs if not x.startswith(".") and x not in SKIP_DIRS
                   and not x.endswith(".egg-info") and x != "__pycache__"]
        out += [Path(d) / f for f in files if f.endswith((".py", ".md"))]
    return sorted(out)


FILES = _files()
MD_FILES = [p for p in FILES if p.suffix == ".md"]


def _resolve(token: str, citing: Path) -> Path | None:
    for base in (ROOT, citing.parent):
        p = (base / token).resolve()
        if p.is_file() and ROOT in p.parents:
            return p
    if "/" not in token:
        hits = [p for p in MD_FILES if p.name == token]
        if len(hits) == 1:
            return hits[0]
        if hits and (ROOT / token).is_file():
            return ROOT / token
    return None


def _headings(doc: Path) -> set[str]:
    return set(HEADING.findall(doc.read_text(encoding="utf-8")))


def _cited_sections(chain: str) -> list[str]:
    chain = re.sub(r"\(\d+\)", "", chain)  # "§1.1 (5)": (5) is a step inside section 1.1
    return re.findall(_NUM, chain)


def _citations():
    """(citing file, line, md token, resolved path or None, cited section numbers)."""
    for f in FILES:
        text = f.read_text(encoding="utf-8", errors="replace")
        for m in MD_TOKEN.finditer(text):
            token = m.group(1)
            if token in GENERATED_PATHS or Path(token).name in GENERATED_NAMES:
                continue
            line = text.count("\n", 0, m.start()) + 1
            chain = SECTIONS.match(text, m.end())
            secs = _cited_sections(chain.group(0)) if chain else []
            yield f, line, token, _resolve(token, f), secs


CITATIONS = list(_citations())


def test_scan_sees_the_reference_docs():
    """The scan itself works: the docs exist and are cited with sections from code."""
    docs = {p.name for p in (ROOT / "docs").glob("*.md")}
    assert {"odometry.md", "thermal.md", "splatting.md", "packages.md", "ARCHITECTURE.md"} <= docs
    cited = {(c[2], s) for c in CITATIONS for s in c[4]}
    assert ("docs/odometry.md", "2.5") in cited and ("docs/thermal.md", "1.1") in cited
    assert len(CITATIONS) > 50


def test_every_cited_markdown_file_exists():
    missing = [f"{f.relative_to(ROOT)}:{line}: {token}" for f, line, token, p, _ in CITATIONS if p is None]
    assert not missing, "cited .md files not in the repository:\n" + "\n".join(missing)


def test_every_cited_section_is_a_heading():
    bad = []
    heads: dict[Path, set[str]] = {}
    for f, line, token, p, secs in CITATIONS:
        if p is None or not secs:
            continue
        h = heads.setdefault(p, _headings(p))
        bad += [f"{f.relative_to(ROOT)}:{line}: {token} §{s}" for s in secs if s not in h]
    assert not bad, "cited sections that are no heading of the cited doc:\n" + "\n".join(bad)


@pytest.mark.parametrize("doc", sorted((ROOT / "docs").glob("*.md")), ids=lambda p: p.name)
def test_bare_section_references_inside_a_doc_exist(doc):
    """Inside a doc, a '§N.M' not preceded by a file name points into the doc itself."""
    text = doc.read_text(encoding="utf-8")
    spans = []
    for m in MD_TOKEN.finditer(text):
        c = SECTIONS.match(text, m.end())
        if c:
            spans.append((c.start(), c.end()))
    h = _headings(doc)
    bad = []
    for m in re.finditer(_ONE, text):
        if any(a <= m.start() < b for a, b in spans):
            continue
        bad += [f"{doc.name}: §{s}" for s in _cited_sections(m.group(0)) if s not in h]
    assert not bad, "\n".join(bad)


def test_no_reference_outside_the_repository():
    """The team's collected notes outside the checkout are never cited (data paths are allowed)."""
    bad = []
    for f in FILES:
        for i, line in enumerate(f.read_text(encoding="utf-8", errors="replace").splitlines(), 1):
            if "shared/" + "reference" in line:
                bad.append(f"{f.relative_to(ROOT)}:{i}")
    assert not bad, "\n".join(bad)


def test_checker_catches_a_dangling_citation():
    """The matcher finds the forms used in the code."""
    sample = "see docs/odometry.md §2.5 and docs/thermal.md §1.1 (5), §1.3 or splatting.md §2-3"
    toks = [(m.group(1), _cited_sections(SECTIONS.match(sample, m.end()).group(0)))
            for m in MD_TOKEN.finditer(sample)]
    assert toks == [("docs/odometry.md", ["2.5"]), ("docs/thermal.md", ["1.1", "1.3"]),
                    ("splatting.md", ["2", "3"])]
    assert _resolve("docs/nonexistent" + ".md", ROOT / "README.md") is None
    assert "9.9" not in _headings(ROOT / "docs" / "odometry.md")
