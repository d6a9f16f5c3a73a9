"""The README and docs/ stay true to the repository: every relative link reaches a file (and, for
`#anchor` links, a heading in it), and every `clvit COMMAND [SUBCOMMAND]` they show is a command of
the real CLI parser."""

import argparse
import re
import unicodedata
from pathlib import Path

import pytest

from clvit.cli import build_parser

REPO = Path(__file__).resolve().parents[1]
PAGES = sorted([REPO / "README.md", REPO / "BENCHMARKS.md", *(REPO / "docs").glob("*.md")])

FENCE = re.compile(r"^```.*?^```", re.S | re.M)
INLINE_CODE = re.compile(r"`[^`\n]+`")
LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)\)")
HEADING = re.compile(r"^#{1,6} +(.+?) *#*$", re.M)
# `clvit` then a command word, optionally a second word (a subcommand, checked only for commands
# that have subcommands). Lower-case words only: `clvit review PROJ` names no subcommand.
COMMAND = re.compile(r"(?<![\w.-])(?<!from )(?<!import )clvit ([a-z][a-z0-9-]*)(?: ([a-z][a-z0-9-]*))?")


def _prose(text: str) -> str:
    """The text with code blocks and inline code removed (links inside code are not links)."""
    return INLINE_CODE.sub("", FENCE.sub("", text))


def _code(text: str) -> list[str]:
    """Fenced blocks and inline code spans: where the docs show commands."""
    return FENCE.findall(text) + INLINE_CODE.findall(FENCE.sub("", text))


def _slugs(heading: str) -> set[str]:
    """Anchor names of a heading as GitHub and as mkdocs (Python-Markdown's toc) make them."""
    text = re.sub(r"<[^>]+>", "", heading).replace("`", "")
    text = re.sub(r"\[([^\]]*)\]\([^)]*\)", r"\1", text)  # a link in a heading keeps its text
    github = re.sub(r"[^\w\- ]", "", text.strip().lower()).replace(" ", "-")
    ascii_text = unicodedata.normalize("NFKD", text).encode("ascii", "ignore").decode()
    mkdocs = re.sub(r"[-\s]+", "-", re.sub(r"[^\w\s-]", "", ascii_text).strip().lower())
    return {github, mkdocs}


def _anchors(page: Path) -> set[str]:
    text = FENCE.sub("", page.read_text(encoding="utf-8"))
    return set().union(*(_slugs(h) for h in HEADING.findall(text)))


def _links(page: Path) -> list[str]:
    """Relative links only: http:, https:, mailto: are not checked."""
    links = LINK.findall(_prose(page.read_text(encoding="utf-8")))
    return [t for t in links if not re.match(r"[a-z][a-z0-9+.-]*:", t)]


def test_slugs_follow_github_and_mkdocs():
    # Worked by hand from each renderer's rule.
    assert _slugs("`--json` fields") == {"--json-fields", "-json-fields"}
    assert _slugs("The paper's baselines") == {"the-papers-baselines"}
    assert "table-i-reduced-setting-clvit-experiment-table1---reduced--synthetic-data" in _slugs(
        "Table I, reduced setting (`clvit experiment table1 --reduced`) — synthetic data"
    )


def test_the_link_and_command_finders_skip_what_is_not_a_link_or_command():
    text = "[a](x.md) `[b](y.md)` ![c](img.png) [d](https://e.org)\n```\n[e](z.md) clvit weak sort P\n```\n"
    assert LINK.findall(_prose(text)) == ["x.md", "img.png", "https://e.org"]
    not_commands = "from clvit import io; clvit/models clvit.lines clvit-light in_clvit.bag"
    assert COMMAND.findall(not_commands + " -m clvit train --resume") == [("train", "")]
    assert COMMAND.findall(_code(text)[0]) == [("weak", "sort")]


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(REPO)))
def test_relative_links_reach_a_file_and_heading(page):
    broken = []
    for target in _links(page):
        path, _, anchor = target.partition("#")
        file = (page.parent / path).resolve() if path else page
        if not file.exists():
            broken.append(f"{target}: no file {file.relative_to(REPO) if file.is_relative_to(REPO) else file}")
        elif anchor and file.suffix == ".md" and anchor not in _anchors(file):
            broken.append(f"{target}: no heading #{anchor} in {file.relative_to(REPO)}")
    assert not broken, f"{page.relative_to(REPO)}: " + "; ".join(broken)


def test_docs_show_only_commands_the_cli_has():
    def subcommands(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
        for action in parser._actions:
            if isinstance(action, argparse._SubParsersAction):
                return dict(action.choices)
        return {}

    commands = subcommands(build_parser())
    seen, unknown = set(), []
    for page in PAGES:
        for snippet in _code(page.read_text(encoding="utf-8")):
            for command, sub in COMMAND.findall(snippet):
                seen.add(command)
                if command not in commands:
                    unknown.append(f"{page.relative_to(REPO)}: clvit {command}")
                    continue
                subs = subcommands(commands[command])
                if subs and sub and sub not in subs:
                    unknown.append(f"{page.relative_to(REPO)}: clvit {command} {sub}")
    assert not unknown, "commands the docs show but the CLI does not have: " + ", ".join(sorted(set(unknown)))
    # The check has teeth only if it saw the commands: the docs show every top-level one.
    assert seen >= set(commands), f"never shown in the docs: {sorted(set(commands) - seen)}"
