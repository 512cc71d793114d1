"""Helpers the bench scripts load from the repository by file, not as packages.

The benches import the library by its public names, from the installed package
(``pip install -e .``), and never edit ``sys.path``. A few of them also reuse a file of the
repository that is not part of the package: the synthetic data's generator (``data/generate.py``),
the independent P2D simulation of the tests (``tests/sysid/p2d_records.py``) and the fake NI card
(``tests/runtime/fake_daqmx.py``). :func:`load` imports such a file once, by its path.
"""

from __future__ import annotations

import functools
import importlib.util
import sys
from pathlib import Path
from types import ModuleType

ROOT = Path(__file__).resolve().parents[1]


@functools.cache
def load(relative_path: str) -> ModuleType:
    """Import the repository file ``relative_path`` (e.g. ``"data/generate.py"``) once, by its path."""
    path = ROOT / relative_path
    name = "servotune_bench_" + relative_path.removesuffix(".py").replace("/", "_")
    spec = importlib.util.spec_from_file_location(name, path)
    if spec is None or spec.loader is None:
        raise ImportError(f"cannot load {path}")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # dataclasses look their module up while the file executes
    spec.loader.exec_module(module)
    return module
