"""docs/SAFETY.md's fault tables name the tests that show each reaction: those tests must exist, every row
must name one, and every test of tests/test_robustness.py must be in the tables (the doc and the suite
cannot drift apart)."""

from __future__ import annotations

import ast
import re
from pathlib import Path

ROOT = Path(__file__).parents[1]
DOC = ROOT / "docs" / "SAFETY.md"
TEST_REF = re.compile(r"`(tests/[\w/]+\.py)::(\w+)`")


def table_rows(text: str) -> list[str]:
    """Body rows of every markdown table whose header has a Test column."""
    rows, in_table = [], False
    for line in text.splitlines():
        if not line.startswith("|"):
            in_table = False
            continue
        cells = [c.strip() for c in line.strip("|").split("|")]
        if not in_table:
            in_table = "Test" in cells
            continue
        if not set(line) <= set("|-: "):
            rows.append(line)
    return rows


def defined_tests(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(encoding="utf-8"))
    return {node.name for node in tree.body if isinstance(node, ast.FunctionDef) and node.name.startswith("test_")}


def test_the_tables_exist_and_every_row_names_a_test():
    rows = table_rows(DOC.read_text(encoding="utf-8"))
    assert len(rows) >= 30, len(rows)
    for row in rows:
        assert TEST_REF.search(row), f"a row of docs/SAFETY.md names no test: {row[:80]}"


def test_every_test_the_tables_name_exists():
    missing = []
    for row in table_rows(DOC.read_text(encoding="utf-8")):
        for file, name in TEST_REF.findall(row):
            path = ROOT / file
            if not path.is_file() or name not in defined_tests(path):
                missing.append(f"{file}::{name}")
    assert not missing, f"docs/SAFETY.md names tests that do not exist: {missing}"


def test_every_robustness_test_is_in_the_tables():
    named = {name for row in table_rows(DOC.read_text(encoding="utf-8"))
             for file, name in TEST_REF.findall(row) if file == "tests/test_robustness.py"}
    unlisted = defined_tests(ROOT / "tests" / "test_robustness.py") - named
    assert not unlisted, f"tests/test_robustness.py has tests docs/SAFETY.md does not list: {sorted(unlisted)}"
