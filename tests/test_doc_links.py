"""Every relative link in the README and docs/ points to a file that exists, and every
#anchor into a markdown page names one of its headings (GitHub's heading slugs)."""
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]
LINK = re.compile(r"\]\(([^)\s]+)\)")


def _slug(heading: str) -> str:
    s = heading.strip().lower()
    s = re.sub(r"[^\w\- ]", "", s)  # GitHub drops punctuation but keeps '-' and '_'
    return s.replace(" ", "-")


def _anchors(page: Path) -> set:
    text = re.sub(r"```.*?```", "", page.read_text(encoding="utf-8"), flags=re.S)
    return {_slug(m.group(1)) for m in re.finditer(r"^#+\s+(.*)$", text, flags=re.M)}


def _links():
    for page in PAGES:
        text = re.sub(r"```.*?```", "", page.read_text(encoding="utf-8"), flags=re.S)
        for target in LINK.findall(text):
            if re.match(r"[a-z]+:", target):  # http:, https:, mailto:
                continue
            yield page, target


@pytest.mark.parametrize("page,target", list(_links()), ids=lambda x: str(x)[-60:] if isinstance(x, Path) else x)
def test_relative_links_resolve(page, target):
    path, _, anchor = target.partition("#")
    dest = (page.parent / path).resolve() if path else page
    assert dest.exists(), f"{page.relative_to(ROOT)}: link to {target!r}: no such file"
    if anchor and dest.suffix == ".md":
        assert anchor in _anchors(dest), f"{page.relative_to(ROOT)}: link to {target!r}: no such heading"


def test_the_checker_sees_the_links_and_catches_a_broken_one(tmp_path):
    assert sum(1 for _ in _links()) > 20
    assert _slug("What a flagged frame means") == "what-a-flagged-frame-means"
    assert _slug("`--camera` and the first half of each `--view`") == "--camera-and-the-first-half-of-each---view"
    page = tmp_path / "p.md"
    page.write_text("# Title\n[a](p.md#title) [b](p.md#nope)\n")
    assert "title" in _anchors(page) and "nope" not in _anchors(page)
