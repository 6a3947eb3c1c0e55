"""No product function over 80 lines: an orchestrator that long is doing several jobs, each of which wants
a name (the results scripts under benchmarks/results/ are records, not product code)."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FOLDERS = ["clon", "artifacts", "runtime", "onboarding", "export", "robot", "benchmarks"]
MAX_LINES = 80


def long_functions(path: Path) -> list[str]:
    tree = ast.parse(path.read_text(), str(path))
    return [f"{path.relative_to(ROOT)}:{node.lineno} {node.name} ({node.end_lineno - node.lineno + 1} lines)"
            for node in ast.walk(tree) if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef))
            and node.end_lineno - node.lineno + 1 > MAX_LINES]


def test_no_product_function_is_longer_than_80_lines():
    found = [hit for folder in FOLDERS for f in sorted((ROOT / folder).rglob("*.py")) if "results" not in f.parts
             for hit in long_functions(f)]
    assert not found, "split these by job:\n" + "\n".join(found)


def test_the_check_sees_a_long_function(tmp_path, monkeypatch):
    f = tmp_path / "m.py"
    f.write_text("def f():\n" + "    x = 1\n" * MAX_LINES + "\ndef g():\n    pass\n")
    monkeypatch.setattr(f"{__name__}.ROOT", tmp_path)
    assert long_functions(f) == [f"m.py:1 f ({MAX_LINES + 1} lines)"]
