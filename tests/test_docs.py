"""The front door holds: every relative link of the README and the docs leads to a file,
and every figure of the README's headline table is in the results file it links to."""

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", ROOT / "CHANGELOG.md", ROOT / "experiments" / "README.md",
         *sorted((ROOT / "docs").glob("*.md"))]
LINK = re.compile(r"\]\(([^)#\s]+)(?:#[^)]*)?\)")
NUMBER = re.compile(r"\d+\.\d+")


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_relative_link_leads_to_a_file(page):
    targets = [t for t in LINK.findall(page.read_text()) if "://" not in t]
    assert targets or page.name != "README.md"
    missing = [t for t in targets if not (page.parent / t).exists()]
    assert not missing, f"{page.name} links to missing files: {missing}"


def _headline_rows():
    text = (ROOT / "README.md").read_text()
    table = text.split("## How well it labels", 1)[1].split("\n\n")[2]
    rows = [line for line in table.splitlines() if line.startswith("|")][2:]
    assert len(rows) >= 5, "the README's headline table is gone"
    return rows


@pytest.mark.parametrize("row", _headline_rows(), ids=lambda r: r.split("|")[1].strip()[:30])
def test_the_headline_figures_are_those_of_the_results(row):
    cells = [c.strip() for c in row.strip("|").split("|")]
    figures = NUMBER.findall(cells[1]) + NUMBER.findall(cells[2])
    assert figures, row
    source = ROOT / LINK.search(cells[-1]).group(1)
    # the figures sit in one row of the results file's tables, at N = 16 as the header says
    rows = [line for line in source.read_text().splitlines()
            if line.startswith("|") and "| 16 |" in line]
    assert any(all(re.search(rf"(?<![\d.]){re.escape(f)}(?![\d])", r) for f in figures)
               for r in rows), f"{figures} of '{cells[0]}' not in one N = 16 row of {source.name}"
