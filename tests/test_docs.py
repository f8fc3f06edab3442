"""The README and the guides: short, their links resolve, every figure the README quotes is on
record in experiments/RESULTS.md, and the project speaks only of itself."""

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
RESULTS = ROOT / "experiments" / "RESULTS.md"
GUIDES = sorted((ROOT / "docs").glob("*.md"))
MAX_README_LINES = 400

# Words that point outside the repository ("the ... of work N", "ticket N"), built so that this
# file does not match itself.
OUTSIDE_WORDS = re.compile(r"\b(" + "sess" + r"ion [0-9]|" + "iss" + r"ue [0-9]|" + "iss" + r"ue's)",
                           re.I)


def prose(markdown: str) -> str:
    """The text outside fenced code blocks, inline code and HTML comments."""
    markdown = re.sub(r"```.*?```", "", markdown, flags=re.S)
    markdown = re.sub(r"<!--.*?-->", "", markdown, flags=re.S)
    return re.sub(r"`[^`\n]*`", "", markdown)


def anchors(markdown: str) -> set[str]:
    """GitHub's heading anchors: lower case, punctuation dropped, spaces to hyphens."""
    headings = re.findall(r"^#+ (.+)$", re.sub(r"```.*?```", "", markdown, flags=re.S), re.M)
    return {re.sub(r"[^\w\- ]", "", h.strip().lower()).replace(" ", "-") for h in headings}


def test_readme_is_short_and_opens_with_a_picture():
    lines = README.read_text().splitlines()
    assert len(lines) <= MAX_README_LINES, f"README.md has {len(lines)} lines"
    first_image = next(i for i, line in enumerate(lines) if line.startswith("!["))
    first_section = next(i for i, line in enumerate(lines) if line.startswith("## "))
    assert first_image < first_section, "README.md: no picture before its first section"


@pytest.mark.parametrize("page", [README, *GUIDES], ids=lambda p: p.name)
def test_every_link_resolves(page):
    text = page.read_text()
    broken = []
    for target in re.findall(r"\]\(([^)\s]+)\)", prose(text)):
        if re.match(r"[a-z]+://", target):
            continue
        path, _, anchor = target.partition("#")
        linked = (page.parent / path).resolve() if path else page
        if not linked.exists():
            broken.append(f"{target}: no such file")
        elif anchor and linked.suffix == ".md" and anchor not in anchors(linked.read_text()):
            broken.append(f"{target}: no heading #{anchor} in {linked.name}")
    assert not broken, f"{page.name}: " + "; ".join(broken)


def test_every_figure_in_the_readme_is_on_record():
    results = RESULTS.read_text()
    text = re.sub(r"arXiv:\S+", "", prose(README.read_text()))
    figures = set(re.findall(r"(?<![\w.])\d+\.\d+(?![\w.])", text))
    missing = sorted(f for f in figures if f not in results)
    assert not missing, f"README.md quotes figures that experiments/RESULTS.md does not hold: {missing}"


def test_the_project_speaks_only_of_itself():
    files = [README, RESULTS, *GUIDES]
    for folder in ("fsjax", "tests", "experiments"):
        files += [p for p in (ROOT / folder).rglob("*") if p.suffix in (".py", ".md")]
    found = [f"{p.relative_to(ROOT)}:{n}" for p in files
             for n, line in enumerate(p.read_text().splitlines(), 1) if OUTSIDE_WORDS.search(line)]
    assert not found, "lines that refer to things outside the repository: " + ", ".join(found)
