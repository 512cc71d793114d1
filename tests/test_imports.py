"""Imports sit at the top of a module, except for the heavy optional dependencies; no import cycles.

The rule (issue 23): an import inside a function is for a heavy optional dependency only, so that
``servotune run`` on the rig and ``import servotune.design`` stay light. Heavy: casadi,
matplotlib, control, nidaqmx, nptdms, scipy, pandas, or a module of this project that imports one
of them at its top (directly or through its own top-level imports). Every other import inside a
function is listed in :data:`EXCEPTIONS` with its reason; the list may only shrink. A cycle that
only exists through imports inside functions is still a cycle: :data:`KNOWN_CYCLES` lists the
ones there are, and none may be added.
"""

from __future__ import annotations

import ast
import functools
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# Import name of each source folder (pyproject.toml's package-dir).
FOLDERS = {"servotune": ROOT / "servotune", "servotune.sysid": ROOT / "sysid", "servotune.design": ROOT / "design",
           "servotune.runtime": ROOT / "runtime"}
HEAVY = frozenset({"casadi", "matplotlib", "control", "nidaqmx", "nptdms", "scipy", "pandas"})

# Reasons, shared by the entries below.
COMMAND = ("a command module: cli imports every one to build the parser, so each handler imports its "
           "own stack when it runs (servotune run loads no design or sysid module)")
APP = ("the application library behind a command (pipeline, autotune, reproduction): light targets "
       "that could move to the top; left for the orchestration refactor of issue 23")
LAYER = ("a light module of the same or a lower layer: could move to the top; left while the layer's "
         "owners change these files (issue 23 hygiene, next step)")
PLATFORM = "platform-specific (ctypes, os scheduling, signals): only on the path that needs it"
LAZY_PACKAGE = "the layer package's lazy __all__ table, imported from a module of that package"

# module -> (reason, the modules it imports inside functions that the rule does not allow).
EXCEPTIONS: dict[str, tuple[str, frozenset[str]]] = {
    "servotune.autotune": (APP, frozenset({"servotune.sysid.ripple",
        "servotune.design.methods", "servotune.design.metrics", "servotune.design.optimise",
        "servotune.design.search", "servotune.interrupts",
        "servotune.kernel.controller_file", "servotune.kernel.model_file",
        "servotune.kernel.scenarios", "servotune.kernel.simulate", "servotune.runtime.experiment",
        "servotune.runtime.loop", "servotune.runtime.safety", "servotune.sysid.closed_loop",
        "servotune.sysid.identify", "signal"})),
    "servotune.autotune_report": (APP, frozenset({"servotune.autotune", "numpy", "servotune.kernel.jsonfile",
                                                  "servotune.plots.style"})),
    "servotune.pipeline": (APP, frozenset({
        "servotune.design.export_mat", "servotune.design.metrics", "servotune.design.optimise",
        "servotune.design.reproduce", "servotune.kernel.controller_file", "servotune.kernel.errors",
        "servotune.kernel.jsonfile", "servotune.kernel.pid",
        "servotune.kernel.scenarios", "servotune.kernel.simulate", "servotune.outputs", "servotune.plots.fit",
        "servotune.plots.response", "servotune.plots.style", "servotune.report", "servotune.sysid.identify",
        "servotune.sysid.records"})),
    "servotune.reproduction": (APP, frozenset({
        "servotune.design.metrics", "servotune.design.optimise", "servotune.design.reproduce",
        "servotune.kernel.controller_file", "servotune.kernel.jsonfile", "servotune.kernel.kinds",
        "servotune.kernel.model", "servotune.kernel.scenarios", "servotune.kernel.simulate", "servotune.outputs",
        "servotune.plots.response"})),
    "servotune.run_setup": (APP, frozenset({"servotune.kernel.scenarios", "servotune.runtime.controllers",
                                            "servotune.runtime.reference"})),
    "servotune.validation": (APP, frozenset({"servotune.kernel.errors", "servotune.kernel.model",
                                             "servotune.runtime.log", "servotune.sysid.csvload",
                                             "servotune.sysid.records"})),
    "servotune.commands.autotune": (COMMAND, frozenset({
        "servotune.interrupts", "servotune.outputs", "servotune.autotune", "servotune.autotune_report",
        "servotune.commands.loop_options",
        "servotune.kernel.errors", "servotune.kernel.jsonfile", "servotune.kernel.model_file",
        "servotune.runtime.backends", "servotune.runtime.timing"})),
    "servotune.commands.design": (COMMAND, frozenset({"servotune.design.envelope", "servotune.design.on_rig",
    "servotune.design.windows",
        "servotune.design.export_mat", "servotune.design.methods", "servotune.kernel.controller_file",
        "servotune.kernel.errors", "servotune.kernel.jsonfile", "servotune.kernel.kinds", "servotune.kernel.model_file",
        "servotune.outputs"})),
    "servotune.commands.experiment": (COMMAND, frozenset({"json", "servotune.kernel.controller_file",
    "servotune.kernel.jsonfile", "servotune.plots.static_curve", "servotune.plots.style",
    "servotune.runtime.compensation", "servotune.sysid.csvload", "servotune.sysid.static_curve",
        "servotune.commands.loop_options", "servotune.kernel.errors", "servotune.kernel.model",
        "servotune.kernel.model_file", "servotune.outputs", "servotune.runtime.backends",
        "servotune.runtime.experiment", "servotune.runtime.log", "servotune.runtime.timing"})),
    "servotune.commands.identify": (COMMAND, frozenset({"servotune.kernel.rig",
        "servotune.kernel.controller_file", "servotune.kernel.errors", "servotune.kernel.model_file",
        "servotune.outputs", "servotune.plots.fit", "servotune.plots.fit_p2d", "servotune.plots.style",
        "servotune.runtime.log", "servotune.sysid.closed_loop", "servotune.sysid.identify",
        "servotune.sysid.identify_p2d", "servotune.sysid.records", "servotune.sysid.response"})),
    "servotune.commands.loop_options": (COMMAND, frozenset({"servotune.kernel.errors"})),
    "servotune.commands.pipeline": (COMMAND, frozenset({"servotune.design.envelope", "servotune.kernel.errors",
    "servotune.pipeline",
                                                        "servotune.report"})),
    "servotune.commands.reproduce": (COMMAND, frozenset({"servotune.design.reproduce", "servotune.reproduction"})),
    "servotune.commands.run": (COMMAND, frozenset({"servotune.runtime.compensation",
        "numpy", "servotune.commands.loop_options", "servotune.design.metrics", "servotune.kernel.errors",
        "servotune.kernel.jsonfile", "servotune.kernel.model_file", "servotune.outputs", "servotune.run_setup",
        "servotune.runtime.backends", "servotune.runtime.controllers", "servotune.runtime.options",
        "servotune.runtime.log", "servotune.runtime.loop", "servotune.runtime.safety", "servotune.runtime.timing",
        "signal"})),
    "servotune.commands.simulate": (COMMAND, frozenset({"dataclasses", "servotune.design.envelope",
    "servotune.design.margins", "servotune.design.on_rig", "servotune.kernel.model", "servotune.kernel.rig",
    "servotune.runtime.compensation", "servotune.runtime.reference",
        "servotune.commands.design", "servotune.design.metrics", "servotune.kernel.controller_file",
        "servotune.kernel.errors", "servotune.kernel.jsonfile", "servotune.kernel.kinds", "servotune.kernel.model_file",
        "servotune.kernel.scenarios", "servotune.kernel.simulate", "servotune.outputs", "servotune.plots.response",
        "servotune.plots.style"})),
    "servotune.commands.validate": (COMMAND, frozenset({"dataclasses", "servotune.design.on_rig",
    "servotune.kernel.model", "servotune.kernel.rig",
        "servotune.design.validation", "servotune.kernel.errors", "servotune.kernel.jsonfile",
        "servotune.kernel.model_file", "servotune.outputs", "servotune.plots.style", "servotune.plots.validation",
        "servotune.runtime.controllers", "servotune.validation"})),
    "servotune.commands.zero": (COMMAND, frozenset({"servotune.commands.loop_options", "servotune.kernel.errors",
                                                    "servotune.runtime.daq_backend"})),
    "servotune.kernel.exports": (LAZY_PACKAGE, frozenset({"sys"})),
    "servotune.kernel.model": (LAYER, frozenset({"numpy"})),
    "servotune.design.kuhn": (LAYER, frozenset({"servotune.kernel.pid"})),
    "servotune.design.methods": (LAYER, frozenset({
        "servotune.design.kuhn", "servotune.design.metrics", "servotune.design.optimise",
        "servotune.design.reverse_acting", "servotune.design.rules", "servotune.kernel.controller_file",
        "servotune.kernel.kinds", "servotune.kernel.model", "servotune.kernel.pidnn", "servotune.kernel.scenarios"})),
    "servotune.design.metrics": (LAYER, frozenset({"servotune.kernel.scenarios", "servotune.kernel.simulate"})),
    "servotune.design.optimise": (LAYER, frozenset({"servotune.design.metrics", "servotune.kernel.simulate"})),
    "servotune.design.reproduce": (LAYER, frozenset({"servotune.design.methods"})),
    "servotune.design.search": (LAYER, frozenset({"servotune.design.cmaes",
                                                  "servotune.design.exact_loop", "servotune.design.spaces"})),
    "servotune.design.validation": (LAYER, frozenset({"servotune.sysid.identify"})),
    "servotune.runtime.log": (LAYER, frozenset({"servotune.kernel.jsonfile"})),
    "servotune.runtime.loop": (PLATFORM, frozenset({"os", "servotune.runtime.log"})),
    "servotune.runtime.reference": (LAYER, frozenset({"servotune.kernel.jsonfile"})),
    "servotune.runtime.safety": (PLATFORM, frozenset({"ctypes"})),
    "servotune.runtime.timing": (PLATFORM, frozenset({"ctypes"})),
    "servotune.sysid.closed_loop": (LAYER, frozenset({"servotune.sysid.fit"})),
    "servotune.sysid.p2d": (LAYER, frozenset({"servotune.sysid.fit"})),
    "servotune.commands.motor": (COMMAND, frozenset({"dataclasses", "servotune.kernel.errors",
    "servotune.kernel.model_file", "servotune.kernel.motor", "servotune.outputs"})),
    "servotune.commands.rig_options": (COMMAND, frozenset({"servotune.kernel.errors"})),
    # The excepthook for a Ctrl-C before the imports: it runs before the module's own.
    "servotune.cli": (PLATFORM, frozenset({"os"})),
}

# Cycles through imports inside functions (there is none through top-level imports alone): none
# left; a new one fails test_no_new_import_cycles.
KNOWN_CYCLES: list[set[str]] = []


def _modules() -> dict[str, Path]:
    found = {}
    for package, folder in FOLDERS.items():
        for path in sorted(folder.rglob("*.py")):
            parts = [p for p in path.relative_to(folder).with_suffix("").parts if p != "__init__"]
            if package == "servotune" and parts and parts[0] in ("sysid", "design", "runtime"):
                continue
            found[".".join([package, *parts])] = path
    return found


MODULES = _modules()


def _imports(name: str) -> tuple[set[str], set[str]]:
    """(imported at the top, imported inside a function) by module ``name``: project modules by
    their full name, others by their top-level package. ``if TYPE_CHECKING:`` imports are left out."""
    tree = ast.parse(MODULES[name].read_text(encoding="utf-8"))
    top: set[str] = set()
    inner: set[str] = set()

    def targets(node: ast.Import | ast.ImportFrom) -> set[str]:
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        else:
            base = node.module or ""
            names = [f"{base}.{a.name}" if f"{base}.{a.name}" in MODULES else base for a in node.names]
        return {n if n in MODULES else n.split(".")[0] for n in names} - {name}

    def visit(node: ast.AST, in_function: bool) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.If) and getattr(child.test, "id", None) == "TYPE_CHECKING":
                continue
            if isinstance(child, (ast.Import, ast.ImportFrom)):
                (inner if in_function else top).update(targets(child))
            visit(child, in_function or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)))

    visit(tree, False)
    return top, inner


IMPORTS = {name: _imports(name) for name in MODULES}


@functools.cache
def _heavy_at_top(name: str) -> bool:
    """Whether importing ``name`` imports a heavy dependency (through top-level imports only)."""
    if name not in MODULES:
        return name in HEAVY
    return any(_heavy_at_top(t) for t in IMPORTS[name][0])


def _disallowed(name: str) -> set[str]:
    return {t for t in IMPORTS[name][1] if not _heavy_at_top(t) and t != "__future__"}


def test_the_scan_sees_the_project():
    # A scan that found nothing would pass everything: the known heavy imports must be seen.
    assert len(MODULES) > 80
    assert "casadi" in IMPORTS["servotune.design._casadi"][0]
    assert _heavy_at_top("servotune.design._casadi") and not _heavy_at_top("servotune.kernel.plant")
    assert "servotune.design.optimise" in IMPORTS["servotune.autotune"][1]


def test_imports_inside_functions_are_for_heavy_dependencies():
    problems = []
    for name in sorted(MODULES):
        extra = _disallowed(name) - EXCEPTIONS.get(name, ("", frozenset()))[1]
        if extra:
            problems.append(f"{name}: {', '.join(sorted(extra))}")
    assert not problems, ("imports inside functions of light modules (move them to the top, or list them in "
                          "EXCEPTIONS with the reason):\n" + "\n".join(problems))


def test_the_exceptions_only_shrink():
    stale = [f"{name}: {', '.join(sorted(mods - _disallowed(name)))}" for name, (_, mods) in EXCEPTIONS.items()
             if name not in MODULES or mods - _disallowed(name)]
    assert not stale, "no longer imported inside a function (remove from EXCEPTIONS):\n" + "\n".join(stale)


def _cycles(graph: dict[str, set[str]]) -> list[set[str]]:
    """Strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[set[str]] = []

    def connect(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                connect(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = set()
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.add(w)
                if w == v:
                    break
            if len(component) > 1:
                out.append(component)

    for v in sorted(graph):
        if v not in index:
            connect(v)
    return out


def test_the_cycle_finder_finds_a_cycle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [{"a", "b", "c"}]


def test_no_import_cycle_at_the_top():
    graph = {name: {t for t in IMPORTS[name][0] if t in MODULES} for name in MODULES}
    assert _cycles(graph) == []


@pytest.mark.parametrize("through", ["functions"])
def test_no_new_import_cycle_through_functions(through):
    graph = {name: {t for t in IMPORTS[name][0] | IMPORTS[name][1] if t in MODULES} for name in MODULES}
    found = _cycles(graph)
    new = [sorted(c) for c in found if c not in KNOWN_CYCLES]
    gone = [sorted(c) for c in KNOWN_CYCLES if c not in found]
    assert not new, f"new import cycles: {new}"
    assert not gone, f"cycles no longer there (remove from KNOWN_CYCLES): {gone}"
