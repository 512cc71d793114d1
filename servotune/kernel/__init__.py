"""The kernel beneath identification, design and the runtime: what all three share.

``model``            FopdtModel and P2dModel, units and plausibility limits
``plant``            the Plant protocol; the exact ZOH discretisation of an FOPDT (and a P2D)
``motor``            a physical CE110: armature, friction, drive, tacho, converters
``scenarios``        the paper's test scenarios (set-point steps, profile, load)
``contract``         the step contract every controller follows
``pid``, ``pidnn``   the control laws (PID; the 2-3-1 PID-neuron network and Shu's rule)
``simulate``         closed-loop simulation of a controller on one or many plants
``model_file``, ``controller_file``   the JSON file formats, validated on load
``jsonfile``         schema'd JSON, written atomically
``errors``           InputError, the one error bad input raises
``exports``          the lazy public names of each layer's ``__init__``

Numpy only, and it imports nothing from ``servotune.sysid``, ``servotune.design`` or
``servotune.runtime`` (tests/test_layers.py checks it). The names in ``__all__`` are the public
API (``from servotune.kernel import FopdtModel``); each is imported from its module on first use.
"""

from typing import TYPE_CHECKING

from servotune.kernel.exports import lazy_exports

if TYPE_CHECKING:  # for static tools; at run time each name is imported on first use
    from servotune.kernel.contract import Controller, RangedController
    from servotune.kernel.controller_file import (
        controller_from_dict,
        controller_to_dict,
        load_controller_file,
        write_controller_file,
    )
    from servotune.kernel.errors import InputError
    from servotune.kernel.jsonfile import read_json, write_atomic, write_json
    from servotune.kernel.model import PAPER_MODEL, RPM_PER_VOLT, FopdtModel, P2dModel, check_plausible
    from servotune.kernel.model_file import load_model, load_model_file, write_model_file
    from servotune.kernel.pid import PidController, PidState
    from servotune.kernel.pidnn import PidnnController, PidnnState
    from servotune.kernel.plant import DiscreteFopdt, discretise
    from servotune.kernel.scenarios import Scenario, Segment, make_scenario
    from servotune.kernel.simulate import ClosedLoopResponse, simulate_closed_loop

# The public API: each name and the module that defines it (tests/test_public_api.py checks that
# this table, the imports above and __all__ agree).
_EXPORTS = {
    "FopdtModel": "servotune.kernel.model",
    "P2dModel": "servotune.kernel.model",
    "PAPER_MODEL": "servotune.kernel.model",
    "RPM_PER_VOLT": "servotune.kernel.model",
    "check_plausible": "servotune.kernel.model",
    "InputError": "servotune.kernel.errors",
    "Controller": "servotune.kernel.contract",
    "RangedController": "servotune.kernel.contract",
    "PidController": "servotune.kernel.pid",
    "PidState": "servotune.kernel.pid",
    "PidnnController": "servotune.kernel.pidnn",
    "PidnnState": "servotune.kernel.pidnn",
    "DiscreteFopdt": "servotune.kernel.plant",
    "discretise": "servotune.kernel.plant",
    "Scenario": "servotune.kernel.scenarios",
    "Segment": "servotune.kernel.scenarios",
    "make_scenario": "servotune.kernel.scenarios",
    "ClosedLoopResponse": "servotune.kernel.simulate",
    "simulate_closed_loop": "servotune.kernel.simulate",
    "load_model": "servotune.kernel.model_file",
    "load_model_file": "servotune.kernel.model_file",
    "write_model_file": "servotune.kernel.model_file",
    "controller_from_dict": "servotune.kernel.controller_file",
    "controller_to_dict": "servotune.kernel.controller_file",
    "load_controller_file": "servotune.kernel.controller_file",
    "write_controller_file": "servotune.kernel.controller_file",
    "read_json": "servotune.kernel.jsonfile",
    "write_atomic": "servotune.kernel.jsonfile",
    "write_json": "servotune.kernel.jsonfile",
}
__all__ = [
    "ClosedLoopResponse", "Controller", "DiscreteFopdt", "FopdtModel", "InputError", "P2dModel",
    "PAPER_MODEL", "PidController", "PidState", "PidnnController", "PidnnState", "RPM_PER_VOLT", "RangedController",
    "Scenario",
    "Segment", "check_plausible", "controller_from_dict", "controller_to_dict", "discretise",
    "load_controller_file", "load_model", "load_model_file", "make_scenario", "read_json",
    "simulate_closed_loop", "write_atomic", "write_controller_file", "write_json", "write_model_file",
]
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)

