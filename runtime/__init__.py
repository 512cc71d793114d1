"""Running exported controllers on the CE110 (NI-DAQmx) or on a simulated plant, safely.

Numpy only on this path (``nidaqmx`` is imported lazily by the ``daq`` backend), so the rig PC
needs neither the design stack nor a plotting library. Modules:

``controllers``  controllers from controller files; PIDNN online learning with guard rails
``guard_rails``  the learning rules' shared settings, fall-back check and wrapper
``backends``     the ``Backend`` interface and the simulated plant (any kernel ``Plant``)
``daq_backend``  the NI PCIe-6321 through ``nidaqmx``
``safety``       clamp and slew limit, sensor / wiring / controller checks, signal handling
``loop``         the fixed-rate loop on sample instants, and ``run`` (loop + live log)
``pacing``       the pacing strategies (free-running, software clock, the card's sample clock) and ``Sample``
``options``      ``RigOptions``: the rig a run drives, its limits, pacing and card, built once
``timing``       which sample instant a cycle belongs to; clocks; the Windows timer resolution
``log``          the run / experiment CSV log
``reference``    set-point files for ``servotune run --reference``
``experiment``   open-loop step and staircase experiments for identification
``compensation`` dead-band and offset compensation (an inverse dead zone around a controller)

The public API is ``__all__`` (``from servotune.runtime import run, SimBackend``); each name is
imported from its module on first use, so importing the package stays numpy-only.
"""

# This folder is installed as ``servotune.runtime`` (pyproject.toml maps it). Imported under its folder
# name -- ``import runtime`` from the repository root -- it would be a second copy of every module, with
# classes that are not the installed ones (isinstance fails, two InputError types): refuse.
if __name__ != "servotune.runtime":
    raise ImportError(f"import servotune.runtime, not {__name__} "
                      f"(the folder runtime/ is the package servotune.runtime)")


from typing import TYPE_CHECKING

from servotune.kernel.exports import lazy_exports

if TYPE_CHECKING:  # for static tools; at run time each name is imported on first use
    from servotune.runtime.backends import Backend, SimBackend
    from servotune.runtime.controllers import LearningPidnn, load_controller, with_learning
    from servotune.runtime.daq_backend import DaqBackend, DaqConfig
    from servotune.runtime.experiment import StepExperiment, run_step_experiment
    from servotune.runtime.guard_rails import LearningSettings
    from servotune.runtime.learning import ModelLearningPidnn
    from servotune.runtime.log import read_log, write_log
    from servotune.runtime.loop import LoopSettings, RunResult, run, run_loop
    from servotune.runtime.options import RigOptions
    from servotune.runtime.pacing import Sample
    from servotune.runtime.reference import load_reference
    from servotune.runtime.safety import SafetyLimits, StopRequest

# The public API: each name and the module that defines it (tests/test_public_api.py checks that
# this table, the imports above and __all__ agree).
_EXPORTS = {
    "LoopSettings": "servotune.runtime.loop",
    "RunResult": "servotune.runtime.loop",
    "run": "servotune.runtime.loop",
    "run_loop": "servotune.runtime.loop",
    "RigOptions": "servotune.runtime.options",
    "Sample": "servotune.runtime.pacing",
    "SafetyLimits": "servotune.runtime.safety",
    "StopRequest": "servotune.runtime.safety",
    "Backend": "servotune.runtime.backends",
    "SimBackend": "servotune.runtime.backends",
    "DaqBackend": "servotune.runtime.daq_backend",
    "DaqConfig": "servotune.runtime.daq_backend",
    "LearningPidnn": "servotune.runtime.controllers",
    "LearningSettings": "servotune.runtime.guard_rails",
    "load_controller": "servotune.runtime.controllers",
    "with_learning": "servotune.runtime.controllers",
    "ModelLearningPidnn": "servotune.runtime.learning",
    "StepExperiment": "servotune.runtime.experiment",
    "run_step_experiment": "servotune.runtime.experiment",
    "read_log": "servotune.runtime.log",
    "write_log": "servotune.runtime.log",
    "load_reference": "servotune.runtime.reference",
}
__all__ = [
    "Backend", "DaqBackend", "DaqConfig", "LearningPidnn", "LearningSettings", "LoopSettings",
    "ModelLearningPidnn", "RigOptions", "RunResult", "SafetyLimits", "Sample", "SimBackend", "StepExperiment",
    "StopRequest",
    "load_controller", "load_reference", "read_log", "run", "run_loop", "run_step_experiment",
    "with_learning", "write_log",
]
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)

