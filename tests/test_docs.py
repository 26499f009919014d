"""The documents stay true: every command output they show is what the command prints now, every relative
link reaches a file, and the README stays a front door."""

import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
SHOWN = re.compile(r"<!-- output of: (hilservo [^>]*?) -->\n```\n(.*?)```", re.S)


def shown_outputs():
    for page in PAGES:
        for m in SHOWN.finditer(page.read_text()):
            yield pytest.param(m.group(1), m.group(2), id=f"{page.name}: {m.group(1)}")


@pytest.mark.parametrize("command,block", list(shown_outputs()))
def test_a_shown_output_is_what_the_command_prints(command, block):
    lines = [line for line in block.splitlines() if not line.startswith("$ ")]
    out = subprocess.run([sys.executable, "-m", *command.split()], capture_output=True, text=True, cwd=ROOT,
                         timeout=300)
    assert out.returncode == 0, out.stderr
    printed = out.stdout.splitlines()
    # the block is the output, or a run of its lines (a table out of a longer printout)
    starts = [i for i, line in enumerate(printed) if line == lines[0]]
    assert any(printed[i:i + len(lines)] == lines for i in starts), "\n".join(printed)


def test_there_are_shown_outputs_to_check():
    assert len(list(shown_outputs())) >= 2


def test_every_relative_link_reaches_a_file():
    for page in PAGES:
        for target in re.findall(r"\]\(([^)#:]+)(?:#[^)]*)?\)", page.read_text()):
            assert (page.parent / target).exists(), f"{page.relative_to(ROOT)} links to {target}"


def test_the_readme_is_a_front_door():
    text = (ROOT / "README.md").read_text()
    assert len(text.splitlines()) <= 250
    assert "python3 -m venv .venv && .venv/bin/pip install -e '.[test]' && .venv/bin/hilservo demo" in text
    assert "tools/run-tests" in text
    for page in (ROOT / "docs").glob("*.md"):  # every page is reachable from the front door
        assert f"docs/{page.name}" in text, page.name
