"""The README and docs/ stay connected: every relative link (and its #anchor) resolves, the
README stays a door, both maps of the docs list every doc, and the README's verdict table is
the one in docs/results.md."""

from __future__ import annotations

import re
import unicodedata
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
PAGES = [ROOT / "README.md", *sorted(DOCS.rglob("*.md"))]

#: a markdown link or image: [text](target) / ![alt](target); the target has no spaces
_LINK = re.compile(r"!?\[(?:[^\]\[]|\[[^\]]*\])*\]\(([^)\s]+)\)")
_FENCE = re.compile(r"^\s*(```|~~~)")
_HEADING = re.compile(r"^(#{1,6})\s+(.*?)\s*#*\s*$")
_HTML_ANCHOR = re.compile(r"<a\s+(?:id|name)=\"([^\"]+)\"")


def _prose_lines(path: Path) -> list[tuple[int, str]]:
    """(line number, line) outside fenced code blocks."""
    out, fenced = [], False
    for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        if _FENCE.match(line):
            fenced = not fenced
            continue
        if not fenced:
            out.append((n, line))
    return out


def slug(heading: str) -> str:
    """GitHub's anchor of a heading: markup dropped, lower case, punctuation removed, spaces
    to hyphens."""
    text = re.sub(r"!?\[([^\]]*)\]\([^)]*\)", r"\1", heading)  # links: keep their text
    text = text.replace("`", "").replace("*", "")
    text = unicodedata.normalize("NFC", text).strip().lower()
    text = "".join(c for c in text if c.isalnum() or c in " -_")
    return text.replace(" ", "-")


def anchors(path: Path) -> set[str]:
    """Every heading anchor of a markdown file (repeated headings get -1, -2, … as on GitHub)."""
    seen: dict[str, int] = {}
    out: set[str] = set()
    for _, line in _prose_lines(path):
        out.update(_HTML_ANCHOR.findall(line))
        m = _HEADING.match(line)
        if not m:
            continue
        base = slug(m.group(2))
        k = seen.get(base, 0)
        seen[base] = k + 1
        out.add(base if k == 0 else f"{base}-{k}")
    return out


def links(path: Path) -> list[tuple[int, str]]:
    return [(n, m.group(1)) for n, line in _prose_lines(path) for m in _LINK.finditer(line)]


def test_slug_matches_github() -> None:
    assert slug("Why the Transformer collapses: a diagnosis") == \
        "why-the-transformer-collapses-a-diagnosis"
    assert slug("Fig. 3: convergence") == "fig-3-convergence"
    assert slug("Conversion (`envs/maps/opendrive.py`)") == "conversion-envsmapsopendrivepy"
    assert slug("History: the CasADi MPC's benchmark") == "history-the-casadi-mpcs-benchmark"


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_relative_link_resolves(page: Path) -> None:
    broken = []
    for n, target in links(page):
        if re.match(r"^[a-z][a-z0-9+.-]*:", target):  # http:, https:, mailto:, …
            continue
        path_part, _, anchor = target.partition("#")
        dest = (page.parent / path_part).resolve() if path_part else page
        where = f"{page.relative_to(ROOT)}:{n}: {target}"
        if not dest.exists():
            broken.append(f"{where} (no such file)")
        elif anchor and dest.suffix == ".md" and anchor not in anchors(dest):
            broken.append(f"{where} (no heading with anchor #{anchor})")
    assert not broken, "\n".join(broken)


def test_the_readme_is_a_door() -> None:
    n = len((ROOT / "README.md").read_text(encoding="utf-8").splitlines())
    assert n <= 300, f"README.md has {n} lines; move the detail into docs/"


@pytest.mark.parametrize("index", [ROOT / "README.md", DOCS / "README.md"],
                         ids=["README.md", "docs/README.md"])
def test_both_maps_list_every_doc(index: Path) -> None:
    linked = {(index.parent / t.partition("#")[0]).resolve() for _, t in links(index)}
    missing = [str(p.relative_to(ROOT)) for p in sorted(DOCS.glob("*.md"))
               if p.name != "README.md" and p.resolve() not in linked]
    assert not missing, f"{index.relative_to(ROOT)} does not link {missing}"


def _table_rows(text: str, first_cell: str) -> list[str]:
    """The rows of the first markdown table whose first data row starts with first_cell."""
    lines = text.splitlines()
    for i, line in enumerate(lines):
        if line.startswith(first_cell):
            j = i
            while j < len(lines) and lines[j].startswith("|"):
                j += 1
            k = i
            while k > 0 and lines[k - 1].startswith("|"):
                k -= 1
            return lines[k:j]
    return []


def test_the_readme_verdict_table_is_the_results_table() -> None:
    """The main table is copied into the README: both copies must stay the same."""
    first = "| `actn:2` | — | 100 |"
    readme = _table_rows((ROOT / "README.md").read_text(encoding="utf-8"), first)
    results = _table_rows((DOCS / "results.md").read_text(encoding="utf-8"), first)
    assert readme, "the README has no verdict table"
    assert readme == results


_CODE_REF = re.compile(r"docs/([\w/-]+\.md)(?:#([\w-]+))?")


def test_code_points_at_docs_that_exist() -> None:
    """A docstring, comment or message that names a doc (and an #anchor) names a real one."""
    broken = []
    for path in sorted(ROOT.rglob("*.py")):
        rel = path.relative_to(ROOT)
        if rel.parts[0].startswith(".") or "site-packages" in rel.parts:
            continue
        for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
            for m in _CODE_REF.finditer(line):
                doc = DOCS / m.group(1)
                if not doc.exists():
                    broken.append(f"{rel}:{n}: docs/{m.group(1)} (no such file)")
                elif m.group(2) and m.group(2) not in anchors(doc):
                    broken.append(f"{rel}:{n}: docs/{m.group(1)}#{m.group(2)} (no such heading)")
    assert not broken, "\n".join(broken)


_PACKAGES = ("envs", "controllers", "analysis", "toolkit", "paper_repro", "sleepcruise")
#: `envs/kernel/road.py` or `envs/kernel/road.py::braking_gap_m` in a doc
_ALT = "|".join(_PACKAGES)
_DOC_PATH_REF = re.compile(rf"`((?:{_ALT})/[\w/]+\.py)(?:::(\w+))?")
#: `envs.sim.scenario.build_scenario` (a whole code span, optionally called)
_DOC_DOTTED_REF = re.compile(rf"`((?:{_ALT})(?:\.\w+)+)(?:\(\))?`")
#: dotted names that are not code: the entry-point group of controller plugins
_NOT_CODE = {"sleepcruise.controllers"}


def _resolves(dotted: str) -> bool:
    """The longest importable module prefix of ``dotted`` has the remaining attributes."""
    import importlib

    parts = dotted.split(".")
    for i in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:i]))
        except ImportError:
            continue
        try:
            for name in parts[i:]:
                obj = getattr(obj, name)
        except AttributeError:
            return False
        return True
    return False


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_code_named_in_docs_exists(page: Path) -> None:
    """A doc that names a module file, a file's definition or a dotted name names a real one,
    so a move of code cannot leave the docs pointing at nothing."""
    text = page.read_text(encoding="utf-8")
    broken = []
    for m in _DOC_PATH_REF.finditer(text):
        path = ROOT / m.group(1)
        if not path.is_file():
            broken.append(f"{m.group(0)}` (no such file)")
        elif m.group(2) and not re.search(
                rf"^\s*(?:def|class)\s+{m.group(2)}\b|^\s*{m.group(2)}\s*[:=]",
                path.read_text(encoding="utf-8"), re.M):
            broken.append(f"{m.group(0)}` ({m.group(2)} is not defined there)")
    for m in _DOC_DOTTED_REF.finditer(text):
        if m.group(1) not in _NOT_CODE and not _resolves(m.group(1)):
            broken.append(f"`{m.group(1)}` (does not resolve)")
    assert not broken, f"{page.relative_to(ROOT)}:\n" + "\n".join(broken)
