"""The docs hold together: every relative link in the README and docs/ names a file that exists."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from tests.conftest import REPO

PAGES = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.name)
def test_every_relative_link_resolves(page: Path) -> None:
    links = re.findall(r"\]\(([^)\s]+)\)", page.read_text())
    local = [link.split("#")[0] for link in links if not re.match(r"[a-z]+:|#", link)]
    missing = [link for link in local if not (page.parent / link).exists()]
    assert not missing, f"{page.name} links to missing files: {missing}"


def test_the_readme_points_a_newcomer_at_the_lessons_in_both_languages() -> None:
    readme = (REPO / "README.md").read_text()
    assert "(docs/learn.md)" in readme and "(docs/learn.zh-CN.md)" in readme
    assert len(readme.splitlines()) < 120  # what a newcomer needs first; the rest is in docs/
