"""The documentation's relative links resolve, and the front door stays a front door.

Every relative link and image in README.md, docs/*.md and models/*.md must point at a file of
the repository, and a ``#fragment`` at a heading of the target page (GitHub's anchor rule).
Links inside code (fenced blocks, inline spans) are not links and are ignored.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from surfacenet_cli.cli import COMMANDS

ROOT = Path(__file__).resolve().parents[1]
PAGES = sorted([ROOT / "README.md", *(ROOT / "docs").glob("*.md"), *(ROOT / "models").glob("*.md")])

FENCE = re.compile(r"^(```|~~~).*?^\1[ \t]*$", re.S | re.M)
INLINE_CODE = re.compile(r"`+[^`\n]*`+")
LINK = re.compile(r"!?\[(?:[^\[\]]|\[[^\]]*\])*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
HEADING = re.compile(r"^(#{1,6})[ \t]+(.+?)[ \t]*#*[ \t]*$", re.M)


def _prose(text: str) -> str:
    """The page without its fenced code blocks (inline code is kept for headings)."""
    return FENCE.sub("", text)


def github_anchor(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation dropped, spaces to hyphens.

    Backticks and emphasis markers go, the text inside them stays; letters, digits, ``_`` and
    ``-`` are kept, so "`--json` records" is ``--json-records``.
    """
    text = re.sub(r"\[([^\]]*)\]\([^)]*\)", r"\1", heading)  # a link in a heading: its text
    text = text.replace("`", "").strip().lower()
    text = re.sub(r"[^\w\- ]", "", text)
    return text.replace(" ", "-")


def anchors(page: Path) -> set[str]:
    """All heading anchors of a Markdown page, with GitHub's -1, -2 suffixes for repeats."""
    seen: dict[str, int] = {}
    out = set()
    for match in HEADING.finditer(_prose(page.read_text(encoding="utf-8"))):
        slug = github_anchor(match.group(2))
        count = seen.get(slug, 0)
        seen[slug] = count + 1
        out.add(slug if count == 0 else f"{slug}-{count}")
    return out


def relative_links(page: Path) -> list[str]:
    """The link targets of a page that are not URLs (http, https, mailto)."""
    text = INLINE_CODE.sub("", _prose(page.read_text(encoding="utf-8")))
    targets = [m.group(1) for m in LINK.finditer(text)]
    return [t for t in targets if not re.match(r"^[a-z][a-z0-9+.-]*:", t)]


def test_the_link_pattern_finds_links_and_skips_code(tmp_path):
    page = tmp_path / "p.md"
    page.write_text(
        "See [a](a.md), ![pic](img/x.jpg), [b](b.md#part \"title\") and [c](https://x.org).\n"
        "`[not](code.md)`\n```\n[nor](block.md)\n```\n",
        encoding="utf-8",
    )
    assert relative_links(page) == ["a.md", "img/x.jpg", "b.md#part"]


@pytest.mark.parametrize(
    "heading, anchor",
    [
        ("`--json` records", "--json-records"),
        ("Fidelity (`make fidelity`)", "fidelity-make-fidelity"),
        ("0.2.0: steps 1,400–4,600", "020-steps-14004600"),
        ("The model's status", "the-models-status"),
        ("Training data (`surfacenet_cli/training/datasets.py`)", "training-data-surfacenet_clitrainingdatasetspy"),
    ],
)
def test_github_anchor(heading, anchor):
    assert github_anchor(heading) == anchor


def test_repeated_headings_get_numbered_anchors(tmp_path):
    page = tmp_path / "p.md"
    page.write_text("# Notes\n## Usage\n## Usage\n```\n# not a heading\n```\n", encoding="utf-8")
    assert anchors(page) == {"notes", "usage", "usage-1"}


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_relative_links_resolve(page):
    broken = []
    for target in relative_links(page):
        path_part, _, fragment = target.partition("#")
        dest = (page.parent / path_part).resolve() if path_part else page
        if not dest.exists():
            broken.append(f"{target}: no such file")
        elif fragment and dest.suffix == ".md" and fragment not in anchors(dest):
            broken.append(f"{target}: no heading #{fragment} in {dest.relative_to(ROOT)}")
    assert not broken, f"{page.relative_to(ROOT)}: " + "; ".join(broken)


def test_every_page_in_docs_is_linked_from_the_readme():
    linked = {(ROOT / t.partition("#")[0]).resolve() for t in relative_links(ROOT / "README.md")}
    orphans = [p.name for p in sorted((ROOT / "docs").glob("*.md")) if p.resolve() not in linked]
    assert not orphans, f"docs pages not linked from README.md: {orphans}"


def test_commands_shown_exist():
    """Every ``surfacenet NAME`` written as code in the docs is a subcommand of the CLI."""
    code = "".join(
        m.group(0)
        for page in PAGES
        for m in re.finditer(r"```.*?```|`[^`\n]+`", page.read_text(encoding="utf-8"), re.S)
    )
    shown = set(re.findall(r"(?<![\w/.'-])surfacenet (?!-)([a-z][a-z-]*)", code))
    assert {"capture", "train", "eval"} <= shown
    unknown = sorted(shown - set(COMMANDS))
    assert not unknown, f"commands shown in the docs but not in the CLI: {unknown}"


@pytest.mark.parametrize("page, limit", [("README.md", 250), ("models/surfacenet-compact.md", 150)])
def test_front_pages_stay_short(page, limit):
    lines = (ROOT / page).read_text(encoding="utf-8").count("\n")
    assert lines <= limit, f"{page} has {lines} lines; move detail to docs/ (limit {limit})"
