"""Sphinx configuration of the servotune documentation (build: see docs/README.md or the README).

Laid out as python-control's ``doc/conf.py``: autodoc + autosummary + numpydoc for the API,
a notebook extension for the examples. Differences, and why:

- The API pages are generated from each module's ``__all__`` (``docs/apigen.py``), not listed by
  hand, so a public name cannot be missing from the reference.
- Notebooks: myst-nb executes the jupytext percent scripts of ``notebooks/`` (``docs/notebooks``
  is a link to that folder). See ``docs/notebooks.md`` for why myst-nb and not sphinx-gallery.
- No intersphinx and no linkcode: the build must work offline and from a fresh clone, with
  warnings as errors.
"""

from __future__ import annotations

import os
import re
import sys
from pathlib import Path

DOCS = Path(__file__).resolve().parent
sys.path.insert(0, str(DOCS))  # docs/apigen.py and docs/measurements.py: this folder's own scripts

import apigen  # noqa: E402
import measurements  # noqa: E402

import servotune  # noqa: E402

project = "servotune"
author = "the servotune developers"
copyright = "2026, the servotune developers"
release = servotune.__version__
version = release

extensions = [
    "sphinx.ext.autodoc",
    "sphinx.ext.autosummary",
    "sphinx.ext.mathjax",
    "numpydoc",
    "myst_nb",  # also registers myst-parser for the Markdown pages
]

# -- API reference -------------------------------------------------------------------------------
apigen.write_pages(DOCS / "api")
autosummary_generate = True
autosummary_imported_members = True
autodoc_default_options = {"members": False}
autodoc_typehints = "none"  # numpydoc's Parameters section names the types with units
numpydoc_show_class_members = False  # as python-control: no member tables on every class page
numpydoc_class_members_toctree = False
default_role = "py:obj"


_LITERAL = re.compile(r"(``.*?``)")


def _escape_bars(app, what, name, obj, options, lines):
    """|e| in a docstring is an absolute value, not a reST substitution: escape the bars.

    The docstrings write norms and absolute values as |x|, which docutils reads as substitution
    references (an error under -W). Bars inside ``literals`` and table rows are left alone.
    """
    for i, line in enumerate(lines):
        stripped = line.strip()
        if "|" not in line or stripped.startswith("+-") or (stripped.startswith("|") and stripped.endswith("|")):
            continue  # a grid-table row or border
        parts = _LITERAL.split(line)
        lines[i] = "".join(part if part.startswith("``") else part.replace("|", "\\|") for part in parts)


# What tests/test_notebooks.py asks of each notebook, checked on this build's own execution.
NOTEBOOK_LIMIT_S = 120
NOTEBOOK_MIN_FIGURES = 2


def _check_notebooks(app, exception):
    """Each executed notebook ran in under two minutes and displayed at least two figures."""
    if exception is not None or nb_execution_mode == "off":
        return
    import json

    from myst_nb.sphinx_ import NbMetadataCollector
    from sphinx.errors import ExtensionError

    problems = []
    docnames = sorted(d for d in app.env.found_docs if d.startswith("notebooks/"))
    for docname in docnames:
        data = NbMetadataCollector.get_exec_data(app.env, docname) or {}
        runtime = data.get("runtime")
        if runtime is None or runtime >= NOTEBOOK_LIMIT_S:
            problems.append(f"{docname}: ran for {runtime} s (limit {NOTEBOOK_LIMIT_S} s)")
        executed = Path(app.outdir).parent / "jupyter_execute" / f"{docname}.ipynb"
        nb = json.loads(executed.read_text(encoding="utf-8"))
        figures = sum("image/png" in o.get("data", {}) for c in nb["cells"] if c["cell_type"] == "code"
                      for o in c.get("outputs", []))
        if figures < NOTEBOOK_MIN_FIGURES:
            problems.append(f"{docname}: displayed {figures} figures (at least {NOTEBOOK_MIN_FIGURES})")
        else:
            print(f"notebook {docname}: {runtime:.1f} s, {figures} figures")
    if len(docnames) != 5 or problems:
        raise ExtensionError(f"notebooks ({len(docnames)} found): " + "; ".join(problems))


def setup(app):
    # Before numpydoc (priority 500), which turns the docstring into reST sections.
    app.connect("autodoc-process-docstring", _escape_bars, priority=400)
    app.connect("build-finished", _check_notebooks)

# -- Measurements: saved bench outputs rendered as a page (nothing typed by hand) ----------------
measurements.write_page(DOCS / "measurements.md")

# -- Markdown and notebooks ----------------------------------------------------------------------
source_suffix = {".rst": "restructuredtext", ".md": "myst-nb", ".py": "myst-nb"}
myst_enable_extensions = ["dollarmath", "amsmath", "colon_fence"]
myst_heading_anchors = 3
nb_custom_formats = {".py": ["jupytext.reads", {"fmt": "py:percent"}]}
# Executed on every build, from a clean kernel, in the notebook's own folder (they read ../data).
# This build is the notebooks' CI step (.ci/run "docs"); a notebook that fails fails the build.
# SERVOTUNE_DOCS_NB=off skips the execution for a quick look at the other pages (never in CI).
nb_execution_mode = os.environ.get("SERVOTUNE_DOCS_NB", "force")
nb_execution_timeout = 150
nb_execution_raise_on_error = True
nb_execution_show_tb = True
nb_merge_streams = True

exclude_patterns = ["_build", "Thumbs.db", ".DS_Store", "**.ipynb_checkpoints", "README.md",
                    "apigen.py", "measurements.py", "conf.py", "measurements/*",
                    # scripts the guide pages run by hand (their records), not notebooks
                    "guide/*.py"]
# Only the numbered notebooks are pages; nothing else in notebooks/ is a source.
include_patterns = ["**"]

# -- HTML ---------------------------------------------------------------------------------------
html_theme = "pydata_sphinx_theme"
html_title = f"servotune {release}"
html_theme_options = {
    "navigation_with_keys": False,
    "show_toc_level": 2,
    "secondary_sidebar_items": ["page-toc"],
}
html_static_path: list[str] = []
html_show_sourcelink = False
