"""The documentation's relative links resolve, and the front door stays a front door.

Every relative link and image in README.md, docs/*.md and models/*.md must point at a file of
the repository, and a ``#fragment`` at a heading of the target page (GitHub's anchor rule).
Links inside code (fenced blocks, inline spans) are not links and are ignored.
"""

from __future__ import annotations

import re
from pathlib import Path

import click
import pytest

from surfacenet_cli.cli import COMMANDS, main
from surfacenet_cli.conventions import OUTPUT_MAP_NAMES
from surfacenet_cli.material_files import MATERIAL_NAMES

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


def _command(name: str) -> click.Command:
    command = main.get_command(click.Context(main), name)
    assert command is not None, name
    return command


def _options(command: click.Command) -> dict[str, click.Option]:
    """Every spelling of every option of ``command`` (``-o`` and ``--output`` alike)."""
    return {name: param for param in command.params if isinstance(param, click.Option)
            for name in (*param.opts, *param.secondary_opts)}


def shown_invocations(text: str) -> list[tuple[str, list[str]]]:
    """``(command, arguments)`` of every ``surfacenet NAME ...`` written as code in ``text``.

    A command line ends at a shell comment, a pipe, ``;``, ``&&``, a redirection or the end of
    its line (``\\`` continues it); backticks inside a fenced block are part of the command.
    """
    found = []
    for match in re.finditer(r"```.*?```|`[^`\n]+`", text, re.S):
        code = match.group(0).strip("`").replace("\\\n", " ")
        for line in code.splitlines():
            for m in re.finditer(r"(?<![\w/.'$-])surfacenet (?!-)([a-z][a-z-]*)(.*)", line):
                rest = re.split(r"\s#|\s\||;|&&|\s>|\s<", m.group(2))[0]
                found.append((m.group(1), rest.split()))
    return found


def test_shown_invocations_are_parsed():
    text = ("```sh\nsurfacenet capture a.jpg -o out \\\n    --maps height   # note --not\n"
            "find . | surfacenet capture - --json | jq .\n```\nand `surfacenet train --preset paper`.")
    assert shown_invocations(text) == [("capture", ["a.jpg", "-o", "out", "--maps", "height"]),
                                       ("capture", ["-", "--json"]), ("train", ["--preset", "paper"])]


def test_options_shown_exist():
    """Every option written after ``surfacenet NAME`` in the docs is an option of that command,
    and a value shown for a choice option (``--workflow metal-rough``) or for ``--maps`` and
    ``--material`` is a valid one (placeholders in capitals and ``$VARS`` are not checked)."""
    valid_lists = {"--maps": set(OUTPUT_MAP_NAMES), "--material": set(MATERIAL_NAMES)}
    problems = []
    for page in PAGES:
        for name, args in shown_invocations(page.read_text(encoding="utf-8")):
            if name not in COMMANDS:
                continue  # test_commands_shown_exist reports it
            options = _options(_command(name))
            for k, arg in enumerate(args):
                if not arg.startswith("-") or arg == "-":
                    continue
                flag, _, inline = arg.partition("=")
                where = f"{page.relative_to(ROOT)}: surfacenet {name} {flag}"
                if flag not in options:
                    problems.append(f"{where}: no such option")
                    continue
                option = options[flag]
                if option.is_flag or option.count:
                    continue
                value = inline or (args[k + 1] if k + 1 < len(args) else "")
                if not re.fullmatch(r"[a-z0-9][a-z0-9,._-]*", value):
                    continue  # a placeholder (N, PATH, $VAR, I/N) or a path
                if isinstance(option.type, click.Choice) and value not in option.type.choices:
                    problems.append(f"{where} {value}: not one of {', '.join(option.type.choices)}")
                elif flag in valid_lists and not set(value.split(",")) <= valid_lists[flag]:
                    problems.append(f"{where} {value}: valid names are {', '.join(sorted(valid_lists[flag]))}")
    assert not problems, "\n".join(problems)


def test_the_capture_options_table_is_complete():
    """docs/capture.md's option table lists exactly the options of ``surfacenet capture``."""
    text = (ROOT / "docs" / "capture.md").read_text(encoding="utf-8")
    section = text.split("\n## Options\n", 1)[1].split("\n## ", 1)[0]
    rows = [line.split("|")[1] for line in section.splitlines() if line.startswith("| `-")]
    documented = {flag for cell in rows for flag in re.findall(r"(?<![\w-])--?[a-z][a-z-]*", cell)}
    actual = set(_options(_command("capture"))) - {"-h", "--help"}
    assert documented == actual, (sorted(actual - documented), sorted(documented - actual))


@pytest.mark.parametrize("page, limit", [("README.md", 250), ("models/surfacenet-compact.md", 150)])
def test_front_pages_stay_short(page, limit):
    lines = (ROOT / page).read_text(encoding="utf-8").count("\n")
    assert lines <= limit, f"{page} has {lines} lines; move detail to docs/ (limit {limit})"
