"""The documentation's examples run, its links and figures resolve, its commands parse, and every
subcommand is documented.

Every ```python block of ``docs/*.md`` and of the README is executed, the blocks of one page in order
in one namespace (a later block may use an earlier block's names), with a fresh temporary folder as
the working directory (files an example writes land there). Every ``deftransfer ...`` line of a
```sh block is parsed by the command line's own parser. Every relative link of those pages, of
``maintainers/*.md`` and of ``assets/README.md`` names a file that exists (and, with ``#anchor``, a
heading of it), and so does every ``scripts/...py`` they name. docs/ holds at most 150 KB of Markdown.
"""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
PAGES = [*sorted(DOCS.glob("*.md")), ROOT / "README.md"]
OTHER_PAGES = [*sorted((ROOT / "maintainers").glob("*.md")), ROOT / "assets" / "README.md"]
#: The user documentation's size limit (Markdown only; figures are apart).
DOCS_MAX_BYTES = 150_000

_BLOCK = re.compile(r"^```python[ \t]*\n(.*?)^```[ \t]*$", re.S | re.M)
_IMAGE = re.compile(r"!\[[^\]]*\]\(([^)\s]+)\)")
_LINK = re.compile(r"(?<!!)\[[^\]]*\]\(([^)\s]+)\)")
_SH = re.compile(r"^```sh[ \t]*\n(.*?)^```[ \t]*$", re.S | re.M)
_CODE = re.compile(r"^```.*?^```[ \t]*$", re.S | re.M)
_NAMED = re.compile(r"`((?:docs|maintainers|assets|scripts)/[\w./-]+\.(?:md|py|txt))`")
#: A script named anywhere in a page (``python scripts/GROUP/NAME.py ...`` inside a command too).
_SCRIPT = re.compile(r"(?<![\w/.])(scripts/[a-z0-9_/]+\.py)\b")  # placeholders (NAME) are not names


def python_blocks(text: str) -> list[str]:
    """The bodies of the ```python fenced blocks of a Markdown text, in order."""
    return [m.group(1) for m in _BLOCK.finditer(text)]


def links(text: str) -> list[str]:
    """The targets of the Markdown links (not images) of a text, outside fenced code blocks."""
    return _LINK.findall(_CODE.sub("", text))


def anchors(text: str) -> set[str]:
    """The anchors of a Markdown text's headings, as GitHub makes them: lower case, punctuation
    dropped (``_`` and ``-`` kept), spaces to ``-``."""
    heads = re.findall(r"^#+[ \t]+(.+?)[ \t]*$", _CODE.sub("", text), re.M)
    return {re.sub(r"[^\w\- ]", "", h.lower().replace("`", "")).replace(" ", "-") for h in heads}


def commands(text: str) -> list[str]:
    """The ``deftransfer ...`` lines of the ```sh blocks of a text (continuation lines joined)."""
    out = []
    for block in _SH.findall(text):
        for line in block.replace("\\\n", " ").splitlines():
            if line.strip().startswith("deftransfer "):
                out.append(line.strip())
    return out


def test_script_names_are_found_inside_commands():
    text = "run `python scripts/benchmarks/bench.py --out x` and scripts/a/b.py; not src/scripts/c.py"
    assert _SCRIPT.findall(text) == ["scripts/benchmarks/bench.py", "scripts/a/b.py"]


def test_link_and_command_extraction():
    text = "# A `b` → c, d\n[x](a.md) ![i](f.png) [y](b.md#a-b--c-d)\n```sh\ndeftransfer demo -o x  # c\nls\n```\n"
    assert links(text) == ["a.md", "b.md#a-b--c-d"]
    assert anchors(text) == {"a-b--c-d"}
    assert commands(text) == ["deftransfer demo -o x  # c"]


def test_block_extraction():
    text = "a\n```python\nx = 1\n```\ntext\n```sh\nls\n```\n```python\ny = x + 1\n```\n"
    assert python_blocks(text) == ["x = 1\n", "y = x + 1\n"]


def test_there_are_docs_with_examples():
    names = {p.name for p in PAGES}
    assert {"viewing.md", "transfer.md", "correspondence.md", "cli.md"} <= names
    assert sum(len(python_blocks(p.read_text())) for p in PAGES) >= 3


@pytest.mark.parametrize("page", [p for p in PAGES if python_blocks(p.read_text())], ids=lambda p: p.name)
def test_python_examples_run(page, tmp_path, monkeypatch):
    if "import bpy" in page.read_text():
        pytest.importorskip("bpy", reason="the page's examples run in Blender: pip install -e '.[blender]'")
    monkeypatch.chdir(tmp_path)
    namespace: dict = {"__name__": f"docs.{page.stem}"}
    for i, block in enumerate(python_blocks(page.read_text())):
        code = compile(block, f"{page.name} [python block {i + 1}]", "exec")
        exec(code, namespace)


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.name)
def test_example_blocks_are_short(page):
    for block in python_blocks(page.read_text()):
        assert len(block.strip().splitlines()) <= 10, f"{page.name}: an example longer than 10 lines"


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.name)
def test_figures_exist_and_are_small(page):
    for ref in _IMAGE.findall(page.read_text()):
        if "://" in ref:
            continue
        path = (page.parent / ref).resolve()
        assert path.is_file(), f"{page.name} shows {ref}, which does not exist"
        assert path.stat().st_size < 320_000, f"{ref} is larger than ~300 KB"


def _subcommands(parser, prefix="deftransfer"):
    import argparse

    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield f"{prefix} {name}"
                yield from _subcommands(sub, f"{prefix} {name}")


def test_every_subcommand_is_in_cli_md():
    from deftransfer.cli import build_parser

    text = (DOCS / "cli.md").read_text()
    missing = [c for c in _subcommands(build_parser()) if f"`{c}`" not in text]
    assert not missing, f"docs/cli.md does not document {missing}"


def test_docs_are_small():
    total = sum(p.stat().st_size for p in DOCS.rglob("*.md"))
    assert total <= DOCS_MAX_BYTES, f"docs/ holds {total} bytes of Markdown, more than {DOCS_MAX_BYTES}"


@pytest.mark.parametrize("page", PAGES + OTHER_PAGES, ids=lambda p: f"{p.parent.name}/{p.name}")
def test_links_resolve(page):
    broken = []
    for ref in links(page.read_text()):
        if "://" in ref or ref.startswith("mailto:"):
            continue
        path, _, anchor = ref.partition("#")
        target = (page.parent / path).resolve() if path else page
        if not target.exists():
            broken.append(f"{ref} (no such file)")
        elif anchor and target.suffix == ".md" and anchor not in anchors(target.read_text()):
            broken.append(f"{ref} (no such heading)")
    broken += [
        f"`{ref}` (no such file)" for ref in _NAMED.findall(page.read_text()) if not (ROOT / ref).exists()
    ]
    broken += [
        f"{ref} (no such script)" for ref in _SCRIPT.findall(page.read_text()) if not (ROOT / ref).exists()
    ]
    assert not broken, f"{page.name} links to {broken}"


@pytest.mark.parametrize("page", [p for p in PAGES if commands(p.read_text())], ids=lambda p: p.name)
def test_commands_parse(page, capsys):
    from deftransfer.cli import build_parser

    bad = []
    for line in commands(page.read_text()):
        try:
            build_parser().parse_args(shlex.split(line, comments=True)[1:])
        except SystemExit:
            bad.append(f"{line}: {capsys.readouterr().err.strip().splitlines()[-1]}")
    assert not bad, f"{page.name}: commands the command line refuses: {bad}"
