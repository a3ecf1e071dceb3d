"""Imports flow one way: envs -> modules -> data -> objectives -> trainers -> eval -> pipeline -> recipes."""
from __future__ import annotations

import ast
from pathlib import Path

LAYERS = ("envs", "modules", "data", "objectives", "trainers", "eval", "pipeline")
"""gtfp's subpackages, each importing only from its own layer, those to its left and gtfp's top-level helpers
(``gtfp/atomic.py``, ``config.py``, ``keys.py``, ...). Entry points (``__main__.py``) stand with the recipes."""
GTFP = Path(__file__).resolve().parents[1] / "gtfp"


def _layer(module: str) -> int:
    """The layer of ``gtfp.<sub>...`` (-1: a top-level helper, below every layer)."""
    parts = module.split(".")
    return LAYERS.index(parts[1]) if len(parts) > 1 and parts[1] in LAYERS else -1


def _imports(path: Path):
    """Every ``gtfp`` module ``path`` imports, at the top or inside a function, with its line."""
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names = [node.module]
        elif isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        else:
            continue
        yield from ((name, node.lineno) for name in names if name == "gtfp" or name.startswith("gtfp."))


def _violations(root: Path) -> list[str]:
    found = []
    for path in sorted(root.rglob("*.py")):
        if path.name == "__main__.py":
            continue
        module = ".".join(("gtfp", *path.relative_to(root).with_suffix("").parts))
        own = _layer(module)
        found += [f"{path.relative_to(root.parent)}:{line} imports {name}" for name, line in _imports(path)
                  if _layer(name) > own]
    return found


def test_no_module_imports_from_a_layer_to_its_right():
    assert _violations(GTFP) == []


def test_the_check_sees_an_import_from_the_right_even_inside_a_function(tmp_path):
    root = tmp_path / "gtfp"
    (root / "envs").mkdir(parents=True)
    (root / "envs" / "bad.py").write_text("def f():\n    from gtfp.pipeline.crowdnav import x\n")
    (root / "eval").mkdir()
    (root / "eval" / "good.py").write_text("from gtfp.envs import CrowdNavEnv\nimport gtfp.atomic\n")
    (root / "helper.py").write_text("import gtfp.trainers\n")
    assert _violations(root) == ["gtfp/envs/bad.py:2 imports gtfp.pipeline.crowdnav", "gtfp/helper.py:1 imports gtfp.trainers"]
