"""The README stays short and true: its Python blocks run as written, its command lines
parse with the installed ``torch-sh`` parser, its command table lists every subcommand, its
links lead to files of the repository, and it speaks to users (no work-item numbers, no
notes about a machine). Its measurements live on the Performance page, checked against
the JSON by tests/test_docs.py."""

import argparse
import os
import re
import shlex
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
TEXT = README.read_text(encoding="utf-8")


def test_readme_python_blocks_run(tmp_path):
    blocks = re.findall(r"```python\n(.*?)```", TEXT, re.S)
    assert blocks, "README has no python block"
    cwd = os.getcwd()
    os.chdir(tmp_path)
    try:
        for code in blocks:
            exec(compile(code, str(README), "exec"), {})
    finally:
        os.chdir(cwd)
    assert (tmp_path / "relit.png").is_file()


def test_readme_is_short_and_speaks_to_users():
    assert len(TEXT.splitlines()) <= 250
    assert not re.search(r"\b[Ii]ssues? \d", TEXT)
    for note in ("load average", "2-core", "this machine", "busy process"):
        assert note not in TEXT, note
    assert "make demo" in TEXT and "make test" in TEXT
    assert len(re.findall(r"<img |!\[", TEXT)) == 1  # one picture


def command_lines(text: str) -> list[list[str]]:
    """The ``torch-sh ...`` lines of a text's bash blocks (continuations joined, comments
    dropped), split into arguments."""
    lines = []
    for block in re.findall(r"```bash\n(.*?)```", text, re.S):
        for line in block.replace("\\\n", " ").splitlines():
            words = shlex.split(line, comments=True)
            if "torch-sh" in words:
                lines.append(words[words.index("torch-sh") + 1:])
    return lines


def _parser():
    from torch_sh.cli import build_parser

    ap = build_parser()
    sub = next(a for a in ap._actions if isinstance(a, argparse._SubParsersAction))
    return ap, list(sub.choices)


def test_readme_command_lines_parse():
    ap, _ = _parser()
    lines = command_lines(TEXT)
    assert len(lines) >= 5
    for argv in lines:
        try:
            ap.parse_args(argv)
        except SystemExit:
            pytest.fail(f"the README's `torch-sh {' '.join(argv)}` does not parse")


def test_readme_command_table_lists_every_subcommand():
    _, names = _parser()
    table = re.search(r"\| command \| does \|\n\|[-| ]+\|\n((?:\|.*\|\n)+)", TEXT)
    assert table, "no command table"
    listed = re.findall(r"^\| `([\w-]+)` \|", table.group(1), re.M)
    assert sorted(listed) == sorted(names), (listed, names)  # each once


def test_readme_links_lead_to_files_of_the_repository():
    links = re.findall(r"\]\(([^)#]+)(?:#[^)]*)?\)", TEXT) + re.findall(r'src="([^"]+)"', TEXT)
    assert any(t.startswith("docs/") and t.endswith(".md") for t in links)
    for target in links:
        assert not target.startswith(("http:", "https:", "..", "/")), target
        assert (ROOT / target).is_file(), target
