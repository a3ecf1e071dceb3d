"""The README's test command is what CI runs, so the two cannot drift apart."""
from __future__ import annotations

import re

from conftest import ROOT


def _readme_block(title: str) -> str:
    text = (ROOT / "README.md").read_text()
    match = re.search(rf"{re.escape(title)}.*?```(?:bash|sh)?\n(.*?)```", text, re.S)
    assert match, f"README.md has no code block after {title!r}"
    return match.group(1).strip()


def test_ci_runs_the_readme_test_command():
    ci_lines = [
        line.strip()
        for line in (ROOT / ".ci" / "run").read_text().splitlines()
        if line.strip() and not line.lstrip().startswith(("#", "set ", "cd ", "export "))
    ]
    assert ci_lines == [_readme_block("Run the tests")]
