"""Controller design for FOPDT plants: tuning rules, the optimised PID-neuron network, limits.

Tuning and optimisation only: the control laws it tunes, the simulator and the controller file are
in ``servotune.kernel`` (numpy only, so the rig runs what design exports without CasADi).
Modules that need scipy, python-control or CasADi import them themselves.

The public API is ``__all__`` (``from servotune.design import kuhn_pid, optimise_pidnn``); each
name is imported from its module on first use, so importing the package loads no CasADi.
"""

# This folder is installed as ``servotune.design`` (pyproject.toml maps it). Imported under its folder
# name -- ``import design`` from the repository root -- it would be a second copy of every module, with
# classes that are not the installed ones (isinstance fails, two InputError types): refuse.
if __name__ != "servotune.design":
    raise ImportError(f"import servotune.design, not {__name__} "
                      f"(the folder design/ is the package servotune.design)")


from typing import TYPE_CHECKING

from servotune.kernel.exports import lazy_exports

if TYPE_CHECKING:  # for static tools; at run time each name is imported on first use
    from servotune.design.bounds import load_step_bound_s, sampled_bound_s, setpoint_step_bound_s
    from servotune.design.envelope import (
        Envelope,
        EnvelopeCheck,
        EnvelopeTargets,
        check_envelope,
        default_envelope,
        simulate_steps,
    )
    from servotune.design.kuhn import PidGains, kuhn_pi, kuhn_pid
    from servotune.design.margins import LoopMargins, loop_margins
    from servotune.design.metrics import SegmentMetrics, response_metrics, segment_metrics, simulated_metrics
    from servotune.design.optimise import Optimisation, Verification, optimise_pid, optimise_pidnn, verify
    from servotune.design.reproduce import Reproduction, format_tables, reproduce_tables
    from servotune.design.rules import tune
    from servotune.design.search import SearchSettings
    from servotune.design.validation import ValidationResult, validate_run
    from servotune.design.windows import robust_model_set
    from servotune.design.zoh_limit import ZohLimit, zoh_settling_limit

# The public API: each name and the module that defines it (tests/test_public_api.py checks that
# this table, the imports above and __all__ agree).
_EXPORTS = {
    "PidGains": "servotune.design.kuhn",
    "kuhn_pi": "servotune.design.kuhn",
    "kuhn_pid": "servotune.design.kuhn",
    "tune": "servotune.design.rules",
    "Optimisation": "servotune.design.optimise",
    "Verification": "servotune.design.optimise",
    "optimise_pid": "servotune.design.optimise",
    "optimise_pidnn": "servotune.design.optimise",
    "verify": "servotune.design.optimise",
    "robust_model_set": "servotune.design.windows",
    "SearchSettings": "servotune.design.search",
    "SegmentMetrics": "servotune.design.metrics",
    "response_metrics": "servotune.design.metrics",
    "segment_metrics": "servotune.design.metrics",
    "simulated_metrics": "servotune.design.metrics",
    "load_step_bound_s": "servotune.design.bounds",
    "sampled_bound_s": "servotune.design.bounds",
    "setpoint_step_bound_s": "servotune.design.bounds",
    "ZohLimit": "servotune.design.zoh_limit",
    "zoh_settling_limit": "servotune.design.zoh_limit",
    "Reproduction": "servotune.design.reproduce",
    "format_tables": "servotune.design.reproduce",
    "reproduce_tables": "servotune.design.reproduce",
    "ValidationResult": "servotune.design.validation",
    "validate_run": "servotune.design.validation",
    "Envelope": "servotune.design.envelope",
    "EnvelopeCheck": "servotune.design.envelope",
    "EnvelopeTargets": "servotune.design.envelope",
    "check_envelope": "servotune.design.envelope",
    "default_envelope": "servotune.design.envelope",
    "simulate_steps": "servotune.design.envelope",
    "LoopMargins": "servotune.design.margins",
    "loop_margins": "servotune.design.margins",
}
__all__ = [
    "Envelope", "EnvelopeCheck", "EnvelopeTargets", "LoopMargins", "Optimisation", "PidGains", "Reproduction",
    "SearchSettings", "SegmentMetrics", "ValidationResult", "Verification", "ZohLimit", "check_envelope",
    "default_envelope", "format_tables", "kuhn_pi", "kuhn_pid", "load_step_bound_s", "loop_margins", "optimise_pid",
    "optimise_pidnn", "reproduce_tables", "response_metrics", "robust_model_set", "sampled_bound_s",
    "segment_metrics", "setpoint_step_bound_s", "simulate_steps", "simulated_metrics", "tune", "validate_run",
    "verify", "zoh_settling_limit",
]
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)

