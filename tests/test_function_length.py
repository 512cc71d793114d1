"""No function of the package is longer than 80 lines (issue 23), except those listed with a reason.

Lines are counted from ``def`` to the function's last line, docstring included. The list may only
shrink: a function that grew past 80 lines fails here, and one listed that is now short must be
taken off the list.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FOLDERS = ("servotune", "sysid", "design", "runtime")
LIMIT = 80

DEFERRED = ("the orchestration refactor of issue 23 (short functions of named steps), deferred: it "
            "would conflict with the parallel work on the runtime, the design, sysid and the rig")
LONG_DOC = "a long numpydoc docstring; its body alone is under 80 lines"
MERGED = ("grew past 80 lines with the units, rig and validate work of issue 22 (and the motor's plant "
          "loading), merged in parallel with this rule: to be split with the deferred refactor")
# (file, function) -> reason
EXCEPTIONS = {
    ("runtime/loop.py", "run_loop"): DEFERRED,
    ("servotune/pipeline.py", "build_pipeline"): DEFERRED,
    ("runtime/learning.py", "step"): DEFERRED,
    ("runtime/controllers.py", "step"): DEFERRED,
    ("sysid/closed_loop.py", "fit_closed_loop"): DEFERRED,
    ("sysid/identify.py", "identify"): MERGED,
    ("sysid/matload.py", "read_mat_table"): DEFERRED,
    ("servotune/kernel/simulate.py", "simulate_closed_loop"): LONG_DOC,
    ("sysid/columns.py", "resolve_columns"): LONG_DOC,
    # Grown past the limit by the work merged in parallel in 0.2.0 (issues 20-22); they join the refactor.
    ("servotune/commands/run.py", "handle"): MERGED,
    ("sysid/csvload.py", "parse_step_csv"): MERGED,
    ("sysid/csvload.py", "checked_step_record"): MERGED,
    ("design/validation.py", "validate_run"): MERGED,
    ("design/validation.py", "diagnose_replay"): MERGED,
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


def test_the_scan_finds_functions():
    assert ("runtime/loop.py", "run_loop") in LONG  # 241 lines when this test was written


def test_no_function_is_over_80_lines_unless_listed():
    unlisted = {k: v for k, v in LONG.items() if k not in EXCEPTIONS}
    assert not unlisted, f"functions over {LIMIT} lines (split them, or list them with the reason): {unlisted}"


def test_the_list_only_shrinks():
    stale = [k for k in EXCEPTIONS if k not in LONG]
    assert not stale, f"no longer over {LIMIT} lines (take them off EXCEPTIONS): {stale}"
    for key, reason in EXCEPTIONS.items():
        if reason == LONG_DOC:
            assert LONG[key][1] <= LIMIT, (key, LONG[key])
