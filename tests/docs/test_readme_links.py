"""Every relative link of README.md and docs/*.md leads to a file of the repository, and a
``#fragment`` to one of that page's headings (GitHub's anchors), so moving a section breaks a test,
not a newcomer's click. The README stays a front door: at most 1,500 words."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
PAGES = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]
LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)\)")


def anchor(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation but ``-`` and ``_`` dropped, spaces to ``-``."""
    text = re.sub(r"[^\w\- ]", "", heading.strip().lower())
    return text.replace(" ", "-")


def anchors(page: Path) -> set[str]:
    text = re.sub(r"^```.*?^```", "", page.read_text(), flags=re.S | re.M)
    return {anchor(m.group(1)) for m in re.finditer(r"^#{1,6} (.+)$", text, re.M)}


def links(page: Path) -> list[tuple[int, str]]:
    text = re.sub(r"^```.*?^```", lambda m: "\n" * m.group(0).count("\n"), page.read_text(), flags=re.S | re.M)
    return [(text.count("\n", 0, m.start()) + 1, m.group(1)) for m in LINK.finditer(text)]


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.name)
def test_relative_links_resolve(page):
    checked = 0
    for line, target in links(page):
        if re.match(r"[a-z]+:", target):  # https:, mailto:
            continue
        path, _, frag = target.partition("#")
        dest = (page.parent / path).resolve() if path else page
        assert dest.exists(), f"{page.name}:{line}: {target} -> {dest} does not exist"
        if frag and dest.suffix == ".md":
            assert frag in anchors(dest), f"{page.name}:{line}: {target}: no heading of {dest.name} has anchor #{frag}"
        checked += 1
    if page.name == "README.md":
        assert checked >= 8, f"README.md: only {checked} links found; did the link syntax change?"


def test_readme_is_a_front_door():
    words = len((REPO / "README.md").read_text().split())
    assert words <= 1500, f"README.md has {words} words (at most 1,500: details go to docs/)"


def test_anchor_rule():
    assert anchor("Unseen worlds (`occtens synth --unseen`)") == "unseen-worlds-occtens-synth---unseen"
    assert anchor("The shipped tokenizer and the demo's own") == "the-shipped-tokenizer-and-the-demos-own"
    page = REPO / "README.md"
    assert "two-commands" in anchors(page) and "results" in anchors(page)
