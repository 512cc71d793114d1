"""``Any`` is kept where the array-or-float contract needs it, a Protocol or a TypeAlias elsewhere (issue 23).

Every use of ``typing.Any`` in the package (an ``Any`` name, or ``typing.Any``) is counted per file.
A file may use it only as often as :data:`ALLOWED` says, each allowance with its reason, so the
count cannot grow back silently; a file whose count fell must have its allowance lowered (the
list only shrinks). The named aliases say the contract once instead of ``Any`` at every use:
``servotune.kernel.contract.FloatOrArray`` (float or numpy array, the step contract),
``Symbolic`` (float, array or CasADi symbol: ``Any``, the one place it is named) and
``servotune.kernel.jsonfile.JsonObject``.
"""

from __future__ import annotations

import ast
import sys
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FOLDERS = ("servotune", "sysid", "design", "runtime")

DYNAMIC = "a PEP 562 / delegating __getattr__: the attribute's type is the looked-up object's"
# file -> (uses of Any allowed, reason)
ALLOWED: dict[str, tuple[int, str]] = {
    "servotune/kernel/contract.py": (1, "array-or-float contract: Symbolic = Any (CasADi symbols; the kernel "
                                        "never imports casadi, so their types cannot be named)"),
    "servotune/kernel/jsonfile.py": (2, "JSON object: JsonObject = dict[str, Any]; json_safe returns any JSON value"),
    "servotune/kernel/exports.py": (2, DYNAMIC),
    "runtime/options.py": (1, DYNAMIC),
    "servotune/kernel/rig.py": (1, "controller_scaled probes a controller's fields by name (PID gains or a "
                                   "PIDNN's y_scale_v) before dataclasses.replace"),
    "design/metrics.py": (1, "keyword arguments shared by SegmentMetrics' two constructions (str and float fields)"),
    "design/learning_bound.py": (1, "casadi's stubs type nlpsol's problem dict for SX only; this NLP is MX"),
    "runtime/daq_backend.py": (1, "nidaqmx's error code: an int or an enum with .value, by version"),
    "design/envelope.py": (2, "envelope_in_rig_units takes any JSON value and returns the same kind"),
    "servotune/kernel/controller_file.py": (1, "controller_to_dict's extra file keys: any JSON value"),
}


def count_any(source: str) -> int:
    """Uses of ``typing.Any`` in ``source``: ``Any`` names and ``typing.Any`` attributes.

    An ``import ... Any as X`` would hide the uses from the count, so it is refused outright.
    """
    tree = ast.parse(source)
    n = 0
    for node in ast.walk(tree):
        if isinstance(node, ast.Name) and node.id == "Any":
            n += 1
        elif isinstance(node, ast.Attribute) and node.attr == "Any":
            n += 1
        elif isinstance(node, ast.ImportFrom) and node.module in ("typing", "typing_extensions"):
            renamed = [a.asname for a in node.names if a.name == "Any" and a.asname not in (None, "Any")]
            if renamed:
                raise ValueError(f"typing.Any imported as {renamed[0]}: the count would not see its uses")
    return n


def _counts() -> Counter[str]:
    found: Counter[str] = Counter()
    for folder in FOLDERS:
        for path in sorted((ROOT / folder).rglob("*.py")):
            n = count_any(path.read_text(encoding="utf-8"))
            if n:
                found[path.relative_to(ROOT).as_posix()] = n
    return found


COUNTS = _counts()


def test_the_count_sees_every_form_of_any(tmp_path, monkeypatch):
    source = ("from typing import Any\nimport typing\n\n"
              "def f(x: Any, y: typing.Any) -> dict[str, Any]:\n    z: Any = x\n    return {}\n")
    assert count_any(source) == 4  # the import itself is not a use
    (tmp_path / "design").mkdir()
    (tmp_path / "design" / "m.py").write_text(source)
    (tmp_path / "design" / "clean.py").write_text("def g(x: float) -> float:\n    return x\n")
    monkeypatch.setattr(sys.modules[__name__], "ROOT", tmp_path)
    assert _counts() == Counter({"design/m.py": 4})


def test_an_aliased_import_of_any_is_refused():
    try:
        count_any("from typing import Any as Anything\n")
    except ValueError as exc:
        assert "Anything" in str(exc)
    else:
        raise AssertionError("an aliased Any was not refused")


def test_the_scan_sees_the_project():
    # A scan that found nothing would pass everything: the alias of the contract must be seen.
    assert COUNTS["servotune/kernel/contract.py"] == 1
    assert len(list((ROOT / "servotune" / "kernel").glob("*.py"))) > 10


def test_no_file_uses_any_beyond_its_allowance():
    over = {f: (n, ALLOWED.get(f, (0, ""))[0]) for f, n in COUNTS.items() if n > ALLOWED.get(f, (0, ""))[0]}
    assert not over, ("files using Any beyond their allowance (file: (uses, allowed)); use FloatOrArray, Symbolic, "
                      f"JsonObject, a Protocol or the concrete type, or raise the allowance with a reason: {over}")


def test_the_allowances_only_shrink():
    stale = {f: (COUNTS.get(f, 0), n) for f, (n, _) in ALLOWED.items() if COUNTS.get(f, 0) < n}
    assert not stale, f"fewer uses of Any than allowed (file: (uses, allowed)): lower the allowance: {stale}"
    assert all(reason for _, reason in ALLOWED.values())


def test_the_total_stays_well_under_the_issue_s_count():
    # 104 when issue 23 was filed, 260 when this test was written.
    assert sum(COUNTS.values()) < 104
