"""servotune: from CE110 step data to a PID / PID-neuron-network controller running on the rig.

One import root with four layers, each with its public API in ``__all__``:

``servotune.kernel``   model, plant, scenarios, control laws, step contract, file formats, errors
``servotune.sysid``    identification of FOPDT / P2D models from open- and closed-loop records
``servotune.design``   tuning rules, the optimised PIDNN, limits and metrics
``servotune.runtime``  running a controller on the rig (NI-DAQmx) or a simulated plant, safely

The rest of this package is the application: the ``servotune`` command (``cli``, ``commands``),
figures (``plots``) and the pipeline report. Importing ``servotune`` imports none of the layers;
``servotune.sysid`` and the others are imported on first access.
"""

import importlib
from types import ModuleType
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from servotune import design, kernel, runtime, sysid

__version__ = "0.2.0"

_LAYERS = ("kernel", "sysid", "design", "runtime")
__all__ = ["__version__", "design", "kernel", "runtime", "sysid"]


def __getattr__(name: str) -> ModuleType:
    # `import servotune; servotune.design` works without importing every layer up front.
    if name in _LAYERS:
        return importlib.import_module(f"{__name__}.{name}")
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
