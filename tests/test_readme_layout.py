"""The README's layout table names every product module, in the row of its folder: a newcomer finds
"where is X?" from the README alone, and a module added without a line there fails here."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FOLDERS = ["clon", "artifacts", "runtime", "onboarding", "export", "robot", "benchmarks"]


def layout_rows() -> dict[str, str]:
    text = (ROOT / "README.md").read_text()
    section = text[text.index("## Layout"):]
    section = section[:section.index("\n## ", 1)]
    rows: dict[str, str] = {}
    for line in section.splitlines():
        m = re.match(r"\| \d+ \| `([a-z]+)/`", line)
        if m:
            rows[m.group(1)] = rows.get(m.group(1), "") + line
    return rows


def test_every_module_is_named_in_its_folders_row():
    rows = layout_rows()
    assert set(rows) == set(FOLDERS)
    missing = [str(f.relative_to(ROOT)) for folder in FOLDERS for f in sorted((ROOT / folder).rglob("*.py"))
               if f.name != "__init__.py" and "results" not in f.parts and f"`{f.name}`" not in rows[folder]]
    assert not missing, "modules the README's layout table leaves out:\n" + "\n".join(missing)
