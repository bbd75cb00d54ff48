"""The documentation's links and limits: every reference into docs/ from the code, the
tests, the benchmarks, the README and the pages themselves names a page, a heading or an
anchor that exists; the pages stay within their sizes and never speak of issue numbers."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = sorted((ROOT / "docs").glob("*.md"))
SOURCES = sorted([*ROOT.glob("src/tlnet/**/*.py"), *ROOT.glob("tests/*.py"), *ROOT.glob("benchmarks/*"),
                  ROOT / "README.md", *PAGES, ROOT / "pyproject.toml", *ROOT.glob(".ci/*")])
# a page named in prose or code, optionally followed by the heading it points to in quotes:
#   docs/results.md, "The alignment's span"
REFERENCE = re.compile(r"docs/([\w.-]+\.md)(?:,\s*\"([^\"]+)\")?")
# a Markdown link to a local file, with an optional anchor: [text](docs/results.md#the-demo)
LINK = re.compile(r"\]\(([^)\s]+?)\)")


def headings(page: Path) -> list:
    """The text of every Markdown heading of a page (outside code blocks)."""
    out, fenced = [], False
    for line in page.read_text(encoding="utf-8").splitlines():
        if line.startswith("```"):
            fenced = not fenced
        elif not fenced and re.match(r"#{1,6} ", line):
            out.append(line.lstrip("#").strip())
    return out


def anchor(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation dropped, spaces to hyphens."""
    text = re.sub(r"[^\w\- ]", "", heading.lower().replace("`", ""))
    return text.replace(" ", "-")


def test_anchor_by_hand():
    assert anchor("Does TLNet beat mono, at equal iterations and at equal time?") == \
        "does-tlnet-beat-mono-at-equal-iterations-and-at-equal-time"
    assert anchor("The `cpu` preset's schedules") == "the-cpu-presets-schedules"
    assert anchor("Speed and precision") == "speed-and-precision"


def _references():
    """(file, page, heading or None) of every reference, a heading wrapped over lines (in a
    comment or a docstring) joined again."""
    for src in SOURCES:
        if not src.is_file():
            continue
        text = re.sub(r"\s*\n\s*(?:#+ +)?", " ", src.read_text(encoding="utf-8"))
        for m in REFERENCE.finditer(text):
            yield str(src.relative_to(ROOT)), m.group(1), m.group(2)


def test_a_reference_to_a_section_names_its_heading_in_quotes():
    # a bare section name after the page cannot be checked: the heading goes in quotes
    loose = []
    for src in SOURCES:
        if src.is_file():
            text = re.sub(r"\s*\n\s*(?:#+ +)?", " ", src.read_text(encoding="utf-8"))
            loose += [f"{src.relative_to(ROOT)}: {m.group(0)}" for m in re.finditer(r"docs/[\w.-]+\.md, (?!\")\w+", text)]
    assert not loose, loose


def test_every_named_page_and_heading_exists():
    missing = []
    for where, page, heading in _references():
        path = ROOT / "docs" / page
        if not path.exists():
            missing.append(f"{where}: docs/{page} does not exist")
        elif heading is not None and heading not in headings(path):
            missing.append(f"{where}: docs/{page} has no heading \"{heading}\"")
    assert not missing, "\n".join(missing)
    assert len(list(_references())) > 20  # the pattern still finds the references


def test_every_local_markdown_link_and_anchor_exists():
    missing = []
    for page in [ROOT / "README.md", *PAGES]:
        for n, line in enumerate(page.read_text(encoding="utf-8").splitlines(), 1):
            for m in LINK.finditer(line):
                target = m.group(1)
                if re.match(r"[a-z]+://|mailto:", target):
                    continue
                file, _, frag = target.partition("#")
                path = (page.parent / file).resolve() if file else page
                if not path.exists():
                    missing.append(f"{page.name}:{n}: {file} does not exist")
                elif frag and path.suffix == ".md" and frag not in {anchor(h) for h in headings(path)}:
                    missing.append(f"{page.name}:{n}: {file or page.name} has no heading with anchor #{frag}")
    assert not missing, "\n".join(missing)


@pytest.mark.parametrize("name, limit", [("README.md", 200), ("docs/results.md", 1000),
                                         ("docs/experiments.md", 600), ("docs/design.md", 400)])
def test_the_pages_stay_short_and_never_speak_of_issue_numbers(name, limit):
    text = (ROOT / name).read_text(encoding="utf-8")
    assert len(text.splitlines()) <= limit
    found = re.findall(r".{0,30}\b(?:[Ii]ssues? ?#?\d+|#\d{1,3}\b).{0,30}", text)
    assert not found, found
