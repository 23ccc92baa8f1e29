"""The README stays a newcomer's page: under 8 kB, and what it points to exists."""

from __future__ import annotations

import re
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
README = REPO / "README.md"


def anchor(heading: str) -> str:
    """GitHub's anchor of a Markdown heading: lower case, punctuation dropped, spaces to hyphens."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def test_the_readme_is_under_8_kb():
    assert len(README.read_bytes()) < 8000


def test_every_local_link_and_anchor_of_the_readme_exists():
    text = README.read_text()
    links = re.findall(r"\]\(([^)#:]+)(?:#([^)]+))?\)", text)
    assert links
    for path, fragment in links:
        target = REPO / path
        assert target.exists(), path
        if fragment:
            headings = [anchor(h) for h in re.findall(r"^#+ (.+)$", target.read_text(), flags=re.M)]
            assert fragment in headings, f"{path}#{fragment}"


def test_the_ros_set_up_installs_from_the_ros_requirements():
    text = README.read_text()
    assert "pip install -r src/corr_transfer/requirements-ros.txt" in text
    assert "--system-site-packages" in text and (REPO / "requirements-ros.txt").is_file()
