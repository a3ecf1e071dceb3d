"""The README's "How to extend" examples run as written: each python block there is exec'd here.

Each example is a fenced ``python`` block whose first line is ``# example: <what it adds>`` and whose
last statement is an ``assert`` on what the example built (shapes, a loss that fell, closed-loop
metrics), so an example that no longer runs, or no longer does what it says, fails here. Deleting,
renaming or adding an example fails :func:`test_the_readme_has_exactly_the_three_examples`.
"""
from __future__ import annotations

import ast
import re
import sys
import types

import pytest

from conftest import ROOT

EXAMPLES = ("add a scenario", "add a forecaster", "add a planner")
"""The README's examples, in order, by their marker line ``# example: ...``."""

_SECTION = re.compile(r"^## How to extend\n(.*?)(?=^## )", re.S | re.M)
_BLOCK = re.compile(r"^```python\n(# example: (.+?)\n.*?)^```", re.S | re.M)


def _examples() -> dict[str, str]:
    text = (ROOT / "README.md").read_text()
    section = _SECTION.search(text)
    assert section, "README.md has no '## How to extend' section (followed by another '## ' section)"
    found = [(name.strip(), code) for code, name in _BLOCK.findall(section.group(1))]
    names = [name for name, _ in found]
    assert len(set(names)) == len(names), f"README.md repeats an example: {names}"
    outside = [m.group(2) for m in _BLOCK.finditer(text) if not section.start() <= m.start() < section.end()]
    assert not outside, f"'# example:' blocks outside '## How to extend': {outside}"
    return dict(found)


def test_the_readme_has_exactly_the_three_examples():
    assert tuple(_examples()) == EXAMPLES


@pytest.mark.parametrize("name", EXAMPLES)
def test_example_runs_as_written(name, monkeypatch):
    code = _examples().get(name)
    assert code is not None, f"README.md's 'How to extend' has no block starting '# example: {name}'"
    tree = ast.parse(code, filename=f"README.md ({name})")
    assert isinstance(tree.body[-1], ast.Assert), f"the example {name!r} must end with an assert on its result"
    assert sum(isinstance(node, ast.Assert) for node in tree.body) >= 2, f"the example {name!r} checks too little"
    module = types.ModuleType("readme_example")  # run as a script of its own: a module, no inherited __future__
    monkeypatch.setitem(sys.modules, module.__name__, module)
    exec(compile(tree, f"README.md ({name})", "exec", dont_inherit=True), module.__dict__)
