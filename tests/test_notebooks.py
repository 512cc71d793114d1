"""Every notebook runs end to end from a clean kernel, as a user would open it.

The notebooks are kept as jupytext "percent" scripts (``notebooks/*.py``) so they diff like code
and store no outputs; here each is converted to a notebook and executed with nbclient in a fresh
kernel started in ``notebooks/`` (they read ``../data`` and write only into temp dirs).
"""

import os
import time
from pathlib import Path

import pytest

# Outside the default run (``pytest -m notebooks``). CI executes the notebooks once, in the docs
# build (.ci/run "docs", docs/conf.py checks the same time limit and figure count there).
pytestmark = pytest.mark.notebooks

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOKS = sorted((ROOT / "notebooks").glob("[0-9][0-9]_*.py"))
# The issue allows each notebook "well under two minutes"; the kernel gets a little more
# before nbclient gives up, and the test asserts the real limit itself.
CELL_TIMEOUT_S = 150
NOTEBOOK_LIMIT_S = 120


def test_there_are_notebooks():
    assert [p.name for p in NOTEBOOKS] == ["01_identification.py", "02_design_and_reproduction.py",
                                           "03_robustness.py", "04_runtime.py", "05_autotune.py"]


def test_notebooks_store_no_outputs():
    """Percent scripts only: no execution counts or outputs committed."""
    for path in NOTEBOOKS:
        text = path.read_text(encoding="utf-8")
        assert "format_name: percent" in text, path.name
        assert '"outputs"' not in text and "execution_count" not in text, path.name


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_runs(path, monkeypatch, tmp_path):
    jupytext = pytest.importorskip("jupytext")
    nbclient = pytest.importorskip("nbclient")
    # The kernel is a subprocess: give it the checkout on its path as an installed package would be.
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(ROOT)] + [p for p in [os.environ.get("PYTHONPATH")] if p]))
    monkeypatch.setenv("MPLBACKEND", "Agg")
    # Temp dirs of the notebook go under pytest's tmp_path, so nothing is left behind.
    monkeypatch.setenv("TMPDIR", str(tmp_path))
    notebook = jupytext.read(path)
    notebook.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
    client = nbclient.NotebookClient(notebook, timeout=CELL_TIMEOUT_S, kernel_name="python3",
                                     resources={"metadata": {"path": str(path.parent)}})
    start = time.perf_counter()
    client.execute()
    elapsed = time.perf_counter() - start
    errors = [o for cell in notebook.cells if cell.cell_type == "code"
              for o in cell.get("outputs", []) if o.get("output_type") == "error"]
    assert not errors
    images = sum("image/png" in o.get("data", {}) for cell in notebook.cells if cell.cell_type == "code"
                 for o in cell.get("outputs", []))
    assert images >= 2, f"{path.name} displayed {images} figures"
    assert elapsed < NOTEBOOK_LIMIT_S, f"{path.name} took {elapsed:.0f} s"
    # Nothing written next to the notebooks or into the data folder.
    assert sorted(p.name for p in path.parent.iterdir() if not p.name.startswith(".")) == sorted(
        p.name for p in NOTEBOOKS) + [p for p in ["README.md"] if (path.parent / p).exists()]
