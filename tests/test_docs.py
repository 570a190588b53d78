"""The documentation stays true to the repository: every relative link in README.md and docs/ resolves, the
README's quick-start commands (and every command docs/cli.md shows) are real `ogpo` commands that the parser
accepts, and the README stays a short landing page that starts with the two `make` commands."""

from __future__ import annotations

import re
import shlex
from pathlib import Path
from urllib.parse import unquote

import pytest

from ogpo.cli import build_parser

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
DOCS = sorted([README, *(ROOT / "docs").rglob("*.md")])
QUICK_START = "## Quick start"
FIRST_LINES = (
    "make demo   # creates .venv, installs ogpo (CPU torch), runs demos -> clip-BC -> OGPO+ -> eval on robomimic lift",
    "make test   # creates .venv, installs ogpo with test extras, runs the test suite",
)
MAX_README_LINES = 200

# [text](target) and ![alt](target), with an optional "title"; the target has no spaces or parentheses.
LINK = re.compile(r"!?\[(?P<text>[^\]]*)\]\((?P<target>[^)\s]+)(?:\s+\"[^\"]*\")?\)")
FENCE = re.compile(r"^\s*(```|~~~)")
INLINE_CODE = re.compile(r"`[^`\n]*`")
SHELL_OPERATORS = {">", ">>", "<", "|", "||", "&&", ";", "&", "2>", "2>&1"}


def prose_lines(text: str) -> list[tuple[int, str]]:
    """(line number, line) outside fenced code blocks, with inline code spans removed."""
    out, fenced = [], False
    for number, line in enumerate(text.splitlines(), 1):
        if FENCE.match(line):
            fenced = not fenced
            continue
        if not fenced:
            out.append((number, INLINE_CODE.sub("", line)))
    return out


def relative_links(path: Path) -> list[tuple[int, str]]:
    """(line number, target without #fragment) of every relative link in the markdown file."""
    links = []
    for number, line in prose_lines(path.read_text()):
        for match in LINK.finditer(line):
            target = match.group("target").strip("<>")
            if re.match(r"^(https?:|mailto:)", target, re.IGNORECASE) or target.startswith("#"):
                continue
            target = unquote(target.split("#", 1)[0])
            if target:
                links.append((number, target))
    return links


def fenced_blocks(text: str, heading: str | None = None) -> list[list[str]]:
    """The lines of each fenced code block (under `heading` only, up to the next heading of its level or above)."""
    lines = text.splitlines()
    if heading is not None:
        level = len(heading) - len(heading.lstrip("#"))
        start = next((i for i, line in enumerate(lines) if line.strip() == heading), None)
        assert start is not None, f"no {heading!r} heading"
        end = next((i for i in range(start + 1, len(lines))
                    if re.match(rf"^#{{1,{level}}}\s", lines[i])), len(lines))
        lines = lines[start + 1:end]
    blocks, current = [], None
    for line in lines:
        if FENCE.match(line):
            if current is None:
                current = []
            else:
                blocks.append(current)
                current = None
        elif current is not None:
            current.append(line)
    return blocks


def ogpo_commands(blocks: list[list[str]]) -> list[list[str]]:
    """The argv of every `ogpo ...` command line in the blocks (continuations joined, comments and redirections
    dropped)."""
    commands = []
    for block in blocks:
        joined, pending = [], ""
        for line in block:
            if line.rstrip().endswith("\\"):
                pending += line.rstrip()[:-1] + " "
                continue
            joined.append(pending + line)
            pending = ""
        for line in joined:
            if not line.strip().startswith("ogpo "):
                continue
            words = shlex.split(line, comments=True)
            cut = next((i for i, word in enumerate(words) if word in SHELL_OPERATORS), len(words))
            commands.append(words[1:cut])
    return commands


def subcommands() -> set[str]:
    parser = build_parser()
    action = next(a for a in parser._actions if a.dest == "command")
    return set(action.choices)


def assert_parses(argv: list[str], where: str) -> None:
    assert argv, f"{where}: an `ogpo` line without a subcommand"
    assert argv[0] in subcommands(), f"{where}: `ogpo {argv[0]}` is not a subcommand ({', '.join(sorted(subcommands()))})"
    try:
        build_parser(argv).parse_args(argv)
    except SystemExit as err:
        pytest.fail(f"{where}: `ogpo {shlex.join(argv)}` does not parse (exit {err.code})")


@pytest.mark.parametrize("path", DOCS, ids=lambda p: str(p.relative_to(ROOT)))
def test_relative_links_resolve(path):
    broken = [f"{path.relative_to(ROOT)}:{number}: {target}" for number, target in relative_links(path)
              if not (path.parent / target).exists()]
    assert not broken, "links to files that do not exist:\n" + "\n".join(broken)


def test_link_finder_sees_links_and_images_but_not_code_or_urls(tmp_path):
    page = tmp_path / "page.md"
    page.write_text("[a](b.md#x) ![img](fig.png \"t\") [web](https://x.org) [top](#here) `[no](code.md)`\n"
                    "```\n[no](fenced.md)\n```\n[m](mailto:a@b.c) [dir](sub/)\n")
    assert [target for _, target in relative_links(page)] == ["b.md", "fig.png", "sub/"]


def test_readme_is_a_short_landing_page_starting_with_the_two_make_commands():
    lines = README.read_text().splitlines()
    assert len(lines) <= MAX_README_LINES, f"README.md has {len(lines)} lines; at most {MAX_README_LINES}"
    body = lines[1:] if lines and lines[0].startswith("# ") else lines  # an optional title line
    body = [line for line in body if line.strip()][:4]
    assert body[0].strip() == "```bash", "README.md must open with the fenced `make demo` / `make test` block"
    assert tuple(body[1:3]) == FIRST_LINES
    assert body[3].strip() == "```"


def test_readme_links_every_docs_page():
    linked = {(README.parent / target).resolve() for _, target in relative_links(README)}
    pages = [p for p in sorted((ROOT / "docs").glob("*.md"))] + [ROOT / "docs" / "results" / "README.md"]
    missing = [str(p.relative_to(ROOT)) for p in pages if p.resolve() not in linked]
    assert not missing, f"README.md does not link: {', '.join(missing)}"


def test_quick_start_commands_are_real_ogpo_commands():
    commands = ogpo_commands(fenced_blocks(README.read_text(), QUICK_START))
    assert commands, f"no `ogpo` commands in README.md's {QUICK_START!r} blocks"
    for argv in commands:
        assert_parses(argv, f"README.md {QUICK_START!r}")


def test_cli_page_shows_every_subcommand_and_each_command_parses():
    commands = ogpo_commands(fenced_blocks((ROOT / "docs" / "cli.md").read_text()))
    for argv in commands:
        assert_parses(argv, "docs/cli.md")
    shown = {argv[0] for argv in commands}
    assert shown == subcommands(), f"docs/cli.md shows no example of: {', '.join(sorted(subcommands() - shown))}"


PUBLIC = {"load_policy", "export_policy", "Policy", "pretrain", "finetune", "demo", "generate_demos", "get_task"}


def test_the_public_names_are_listed_and_each_says_what_it_takes_and_returns():
    """`dir(ogpo)`, `help(ogpo)` and IDEs see the lazily imported names (dir() without importing torch); every
    public function and class documents each of its arguments, its return value and an example."""
    import inspect
    import pydoc
    import subprocess
    import sys

    import ogpo

    assert PUBLIC <= set(ogpo.__all__) and set(ogpo.__all__) <= set(dir(ogpo))
    code = "import sys, ogpo; assert {'load_policy', 'get_task'} <= set(dir(ogpo)) and 'torch' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True)
    text = pydoc.render_doc(ogpo, renderer=pydoc.plaintext)
    for name in PUBLIC:
        value = getattr(ogpo, name)
        assert f"\n    {name}(" in text or f"class {name}" in text, f"help(ogpo) does not show {name}"
        doc = inspect.getdoc(value) or ""
        assert "Returns" in doc and "Example:" in doc, f"{name}'s docstring lacks its return value or an example"
        arguments = inspect.signature(value.__init__ if inspect.isclass(value) else value).parameters
        undocumented = [a for a in arguments if a != "self" and f"`{a}`" not in doc]
        assert not undocumented, f"{name}'s docstring does not name its arguments {undocumented}"


def test_a_committed_reports_run_records_are_not_git_ignored():
    """`ogpo report --keep-records` writes OUT/runs/...; under docs/results they must reach the repository, or
    the report cannot be rebuilt once its machine is gone."""
    import shutil
    import subprocess

    from ogpo.report import RECORDS_DIR

    if shutil.which("git") is None or not (ROOT / ".git").exists():
        pytest.skip("not a git checkout")
    record = f"docs/results/some-report/{RECORDS_DIR}/lift/ogpo+/seed0/metrics.jsonl"
    ignored = subprocess.run(["git", "check-ignore", "-q", record], cwd=ROOT)
    assert ignored.returncode == 1, f"{record} is git-ignored: see .gitignore"
