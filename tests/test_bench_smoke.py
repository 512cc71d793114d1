"""Every bench script runs, with tiny budgets, from the installed package's public names.

Each script is run as a user runs it (``python bench/NAME.py ...`` from the repository root, in a
child process). The budgets here only show that the script runs to its end and prints its
comparison; the figures themselves come from the full budgets (the site's Measurements page).
The fast one runs in the default suite; the others take 5 s to minutes each and are slow tests.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BENCHES = sorted(p for p in (ROOT / "bench").glob("*.py") if p.name != "repo_files.py")

# name -> (arguments with tiny budgets, a text the output must hold, timeout [s], slow)
RUNS = {
    "float_paths": (["--samples", "200", "--repeats", "1"], "samples identical: True", 60, False),
    "identify": (["--quick"], "curve_fit", 120, True),
    "simulate": (["--plants", "200", "--subset", "20"], "ratio (forced_response only)", 300, True),
    "p2d": (["--seeds", "1"], "time ratio baseline/ours", 300, True),
    "heldout_bound": (["--plants", "1", "--starts", "1", "--candidates", "500"], "out of reach", 300, True),
    "runtime": (["--quick"], "load average", 600, True),
    "design_opt": (["--sections", "nominal"], "pidnn", 900, True),
    "learning": (["--quick", "--reps", "2"], "frozen", 1800, True),
    "learning_bound": (["--quick", "--starts", "2", "--boxes", "guard", "--learned-reps", "1"], "frozen", 3600, True),
    "autotune": (["--quick"], "K", 1800, True),
    "motor": (["--seeds", "1"], "dead band error", 600, True),
    "follow_check": (["--quick"], "fault-free runs", 1200, True),
    "envelope": (["--nominal", "--random-steps", "2"], "pipeline time: baseline", 1800, True),
    "envelope_level": (["--levels", "5", "--candidates", "300", "--starts", "1", "--generations", "3"],
                       "linear regime on the grid model", 600, True),
    "envelope_bound": (["--grid", "2", "--refine", "1", "--iterations", "3", "--bisect", "1"],
                       "the smallest R any set-point path reaches", 600, True),
    "envelope_path": (["--path-s", "0.3", "--kt", "5"], "27-grid paper step worst ratio", 900, True),
}


def test_every_bench_script_has_a_smoke_run():
    assert sorted(p.stem for p in BENCHES) == sorted(RUNS)


@pytest.mark.parametrize("path", BENCHES, ids=[p.stem for p in BENCHES])
def test_bench_uses_public_names_and_leaves_sys_path_alone(path):
    tree = ast.parse(path.read_text(encoding="utf-8"))
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("servotune"):
            private = [p for p in node.module.split(".") if p.startswith("_")]
            private += [a.name for a in node.names if a.name.startswith("_")]
            assert not private, f"{path.name}:{node.lineno} imports private names {private}"
        if isinstance(node, ast.Import):
            assert not any(a.name.startswith(("servotune._", "tests")) for a in node.names), path.name
        if isinstance(node, ast.ImportFrom):
            assert not (node.module or "").startswith("tests"), f"{path.name}:{node.lineno} imports the tests package"
        if isinstance(node, ast.Attribute) and node.attr == "path" and getattr(node.value, "id", None) == "sys":
            raise AssertionError(f"{path.name}:{node.lineno} touches sys.path")
        if isinstance(node, ast.Attribute) and node.attr.startswith("_") and not node.attr.startswith("__"):
            # The one allowed: nidaqmx's interpreter hook, which the fake card replaces as the tests do.
            root = node.value
            while isinstance(root, ast.Attribute):
                root = root.value
            assert getattr(root, "id", None) == "nidaqmx", (
                f"{path.name}:{node.lineno} reaches into a private name .{node.attr}")


def _run(name: str) -> None:
    args, expected, timeout, _ = RUNS[name]
    proc = subprocess.run([sys.executable, f"bench/{name}.py", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-4000:]
    assert expected in proc.stdout, proc.stdout[-2000:]


@pytest.mark.parametrize("name", [n for n, r in RUNS.items() if not r[3]])
def test_fast_bench_runs(name):
    _run(name)


@pytest.mark.slow
@pytest.mark.parametrize("name", [n for n, r in RUNS.items() if r[3]])
def test_bench_runs_with_a_tiny_budget(name):
    _run(name)
