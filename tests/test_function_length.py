"""No function of the package is longer than 80 lines (issue 23), except those listed with a reason.

Lines are counted from ``def`` to the function's last line, docstring included. The list may only
shrink: a function that grew past 80 lines fails here, and one listed that is now short must be
taken off the list.
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FOLDERS = ("servotune", "sysid", "design", "runtime")
LIMIT = 80

LONG_DOC = "a long numpydoc docstring; its body alone is under 80 lines"
# (file, function) -> reason
EXCEPTIONS = {
    ("servotune/kernel/simulate.py", "simulate_closed_loop"): LONG_DOC,
    ("sysid/columns.py", "resolve_columns"): LONG_DOC,
}


def _long_functions() -> dict[tuple[str, str], tuple[int, int]]:
    """(file, name) -> (lines, lines without the docstring) of every function over the limit."""
    found = {}
    for folder in FOLDERS:
        for path in sorted((ROOT / folder).rglob("*.py")):
            for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
                if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                    lines = node.end_lineno - node.lineno + 1
                    if lines > LIMIT:
                        doc = node.body[0]
                        is_doc = isinstance(doc, ast.Expr) and isinstance(getattr(doc, "value", None), ast.Constant)
                        body = lines - (doc.end_lineno - doc.lineno + 1 if is_doc else 0)
                        found[(path.relative_to(ROOT).as_posix(), node.name)] = (lines, body)
    return found


LONG = _long_functions()


def test_the_scan_finds_functions(tmp_path, monkeypatch):
    # run_loop (241 lines when this test was written) is now short: the scan is shown on a stand-in.
    (tmp_path / "runtime").mkdir()
    body = "".join(f"    x{i} = {i}\n" for i in range(LIMIT))
    (tmp_path / "runtime" / "long.py").write_text(f"def long_one():\n{body}\n\ndef short_one():\n    return 1\n")
    monkeypatch.setattr(sys.modules[__name__], "ROOT", tmp_path)
    assert _long_functions() == {("runtime/long.py", "long_one"): (LIMIT + 1, LIMIT + 1)}


def test_no_function_is_over_80_lines_unless_listed():
    unlisted = {k: v for k, v in LONG.items() if k not in EXCEPTIONS}
    assert not unlisted, f"functions over {LIMIT} lines (split them, or list them with the reason): {unlisted}"


def test_the_list_only_shrinks():
    stale = [k for k in EXCEPTIONS if k not in LONG]
    assert not stale, f"no longer over {LIMIT} lines (take them off EXCEPTIONS): {stale}"
    for key, reason in EXCEPTIONS.items():
        if reason == LONG_DOC:
            assert LONG[key][1] <= LIMIT, (key, LONG[key])
