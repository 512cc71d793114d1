"""Write the API reference's pages from the packages' ``__all__``, so no public name can be left out.

The four layers (``servotune.kernel``, ``.sysid``, ``.design``, ``.runtime``) each name their public
API in ``__all__``; so do the application's library modules (``servotune.pipeline``,
``servotune.autotune`` ...) and a few modules inside the layers (``servotune.design.methods``,
``servotune.kernel.kinds`` ...). Every module of the package that defines ``__all__`` gets a page
with an ``autosummary`` of its names; Sphinx's autosummary then writes one stub page per name.
The pages are generated at each build (``docs/conf.py`` calls :func:`write_pages`), into
``docs/api/`` (ignored by git): a name added to an ``__all__`` appears in the reference without
any edit here, and a name that cannot be documented fails ``sphinx-build -W``.

    python3 docs/apigen.py      # print the modules and their public names
"""

from __future__ import annotations

import importlib
import pkgutil
from pathlib import Path

LAYERS = ("servotune.kernel", "servotune.sysid", "servotune.design", "servotune.runtime")
# Library modules the README's "From Python" uses that have no ``__all__`` yet: their own public
# classes and functions (what they define, not what they import).
WITHOUT_ALL = ("servotune.autotune",)
TITLES = {
    "servotune.kernel": "Kernel: model, plant, control laws, files",
    "servotune.sysid": "Identification",
    "servotune.design": "Design",
    "servotune.runtime": "Runtime",
}


def public_modules() -> dict[str, list[str]]:
    """Every module of ``servotune`` with an ``__all__``, the four layers first.

    Returns
    -------
    dict
        Module name -> its ``__all__`` (layers first, then the others sorted by name). The top
        package ``servotune`` itself is left out: its ``__all__`` names the layers.
    """
    import servotune

    found: dict[str, list[str]] = {}
    # The layers live in their own folders (pyproject.toml's package-dir): walk each one's __path__.
    names = [info.name for info in pkgutil.walk_packages(servotune.__path__, "servotune.")]
    for layer in LAYERS:
        names += [info.name for info in pkgutil.iter_modules(importlib.import_module(layer).__path__, layer + ".")]
    for name in [*LAYERS, *sorted(set(names))]:
        if name in found or name.endswith("__main__"):
            continue
        module = importlib.import_module(name)
        public = getattr(module, "__all__", None)
        if public:
            found[name] = [n for n in public if not n.startswith("__")]
        elif name in WITHOUT_ALL:
            found[name] = sorted(n for n, obj in vars(module).items() if not n.startswith("_")
                                 and getattr(obj, "__module__", None) == name and callable(obj))
    return found


def module_page(module: str, names: list[str]) -> str:
    """The reStructuredText page of one module: its docstring and an autosummary of ``names``."""
    title = f"``{module}``"
    if module in TITLES:
        title = f"{TITLES[module]} (``{module}``)"
    lines = [title, "=" * len(title), "", f".. automodule:: {module}", "   :no-members:", "",
             f".. currentmodule:: {module}", "", ".. autosummary::", "   :toctree: stubs/", ""]
    lines += [f"   {name}" for name in sorted(names, key=str.lower)]
    return "\n".join(lines) + "\n"


def write_pages(out: Path) -> dict[str, list[str]]:
    """Write ``out/index.rst`` and one page per public module; remove pages of modules gone since.

    Parameters
    ----------
    out : Path
        The folder of the API reference (``docs/api``).

    Returns
    -------
    dict
        What :func:`public_modules` found.
    """
    modules = public_modules()
    out.mkdir(parents=True, exist_ok=True)
    pages = {f"{m}.rst": module_page(m, names) for m, names in modules.items()}
    layers = [m for m in modules if m in LAYERS]
    others = [m for m in modules if m not in LAYERS]
    index = ["API reference", "=============", "",
             "Every name in the ``__all__`` of a ``servotune`` module, generated from ``__all__`` at each",
             "build (``docs/apigen.py``). The four layers import one way, kernel < sysid < design and",
             "kernel < runtime; the application's library (the functions behind the commands) comes after.",
             "", ".. toctree::", "   :caption: Layers", "   :maxdepth: 1", ""]
    index += [f"   {m}" for m in layers]
    index += ["", ".. toctree::", "   :caption: Application library and registries", "   :maxdepth: 1", ""]
    index += [f"   {m}" for m in others]
    pages["index.rst"] = "\n".join(index) + "\n"
    for stale in out.glob("*.rst"):
        if stale.name not in pages:
            stale.unlink()
    for name, text in pages.items():
        path = out / name
        # Rewrite only what changed, so an incremental build does not redo every page.
        if not path.exists() or path.read_text(encoding="utf-8") != text:
            path.write_text(text, encoding="utf-8")
    return modules


if __name__ == "__main__":
    for module, names in public_modules().items():
        print(f"{module}: {', '.join(names)}")
