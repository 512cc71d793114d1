"""The pipeline as a library: CSV record → model → Kuhn and PIDNN controllers → simulations → report.

:func:`run_pipeline` identifies an FOPDT model (``servotune.sysid.identify``, the default
output-error fit), designs the Kuhn T-sum PID, the PIDNN initialised from it and the PIDNN with
optimised weights (``servotune.design.methods``), simulates the paper's three scenarios (``step``,
``profile``, ``load``) and writes into ONE folder (``FILES`` lists the names):

- ``model.json`` (``servotune.model/1``), ``fit.png``;
- ``kuhn.json``/``.mat``, ``pidnn_init.json``/``.mat``, ``pidnn_opt.json``/``.mat``;
- ``response_<scenario>.png`` (every controller on one plot) and ``response_<scenario>_zoom.png``
  (the first 0.4 s after each event, where the physical limit lies);
- ``pidnn_robust.json``/``.mat`` (unless ``nominal``): the PIDNN optimised for the worst case
  over the identified model's uncertainty widened to ``uncertainty``;
- ``recommended.json``: the controller to deploy, the robust design (``nominal``: the nominal
  one), with a ``recommended`` note saying which and why;
- ``tradeoff.png`` (``trade_off``): the nominal settling ratio against the worst-case ratio and
  overshoot on the default grid, for designs over margins 0, ci95, ±5 %, ±10 %, ±20 %;
- ``pipeline.json`` (``servotune.pipeline/1``: everything the report shows) and ``report.md``
  (``servotune.report``).

Nothing is written unless every step succeeded: the files are made in a hidden staging folder
next to the output folder and then moved in, one rename each. An existing non-empty folder is
refused unless ``force`` (which replaces only the files above and leaves any other file alone).
``servotune pipeline`` is this function behind a command line.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import shutil
import tempfile
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Literal, cast

from servotune.design.envelope import (
    TRACKING_GAIN,
    Envelope,
    EnvelopeTargets,
    box_corners,
    build_envelope,
    check_envelope,
    envelope_in_rig_units,
)
from servotune.design.margins import margins_over
from servotune.design.methods import (
    DesignLoop,
    MethodOptions,
    PidnnOptOptions,
    PidOptOptions,
    PidPathOptions,
    design_controller_file,
)
from servotune.design.on_rig import controller_in_frame, design_on_rig
from servotune.design.reproduce import SIMULINK_FILTER_N
from servotune.kernel.contract import Controller
from servotune.kernel.errors import InputError
from servotune.kernel.jsonfile import JsonObject, json_safe
from servotune.kernel.model import RPM_PER_VOLT, FopdtModel
from servotune.kernel.model_file import write_model_file
from servotune.kernel.pidnn import PidnnController
from servotune.kernel.rig import Rig, metrics_in_rig_units
from servotune.kernel.scenarios import DEFAULT_LOAD_V
from servotune.plots.envelope import save_envelope_figure
from servotune.side_process import SideProcess, cores_available

if TYPE_CHECKING:
    from servotune.design.search import SearchSettings
    from servotune.sysid.identify import IdentificationResult
    from servotune.sysid.records import StepRecord

__all__ = ["FILES", "PIPELINE_SCHEMA", "ROBUST_FILES", "SCENARIOS", "PipelineOptions", "PipelineResult",
           "build_pipeline", "check_output_folder", "run_pipeline", "uncertainty_label"]

Progress = Callable[[str], None] | None

PIPELINE_SCHEMA = "servotune.pipeline/1"
SCENARIOS = ("step", "profile", "load")
ZOOM_S = 0.4  # the zoomed figures: long enough to show a response a few times the physical limit
OVERVIEW_S = 2.5  # the overview figures: long enough for the Kuhn PID to settle on the paper's model

# Controllers in the order of the report and the legends: key → (label, colour key in COLORS).
CONTROLLERS = {
    "kuhn": ("PID–Kuhn (T-sum, parallel)", "kuhn"),
    "pid111": ("PID (1,1,1), N = 100", "pid111"),
    "pidnn_init": ("PIDNN initialised from Kuhn", "pidnn-init"),
    "pidnn_opt": ("PIDNN optimised", "pidnn"),
    "pidnn_robust": ("PIDNN optimised, robust", "pidnn"),
    "pid_robust": ("2-DOF PID optimised, robust over the envelope", "pid111"),
    "pid_path": ("PID with a designed set-point path and a governor, robust", "pid-path"),
}
DESIGNED = {"kuhn": "kuhn", "pidnn_init": "pidnn", "pidnn_opt": "pidnn-opt"}  # key → design method


def _file_names() -> list[str]:
    out = ["model.json", "fit.png"]
    for key in DESIGNED:
        out += [f"{key}.json", f"{key}.mat"]
    for name in SCENARIOS:
        out += [f"response_{name}.png", f"response_{name}_zoom.png"]
    return out + list(ROBUST_FILES) + ["recommended.json", "tradeoff.png", "envelope.png", "pipeline.json",
                                       "report.md"]


ROBUST_FILES = ("pidnn_robust.json", "pidnn_robust.mat", "pid_robust.json", "pid_robust.mat", "pid_path.json",
                "pid_path.mat")
# The designs every robust judgement of the run covers (those it made).
JUDGED = ("kuhn", "pidnn_opt", "pidnn_robust", "pid_robust", "pid_path")
FILES = tuple(_file_names())  # every file a run can write; --force replaces exactly these
# The trade-off designs: label → relative spreads of K, T, L (None: the identified 95 % intervals).
TRADE_OFF_MARGINS = {"ci95": None, "±5 %": 0.05, "±10 %": 0.10, "±20 %": 0.20}


DEFAULT_UNCERTAINTY = (0.2, 0.2, 0.3)  # K, T, L: a rig drifts far more than one record's 95 % intervals


@dataclass(frozen=True)
class PipelineOptions:
    """How :func:`run_pipeline` reads the record, identifies, designs and judges.

    Attributes
    ----------
    time_column, input_column, output_column : str or None
        Column name or 0-based index (as text) of the record; None: detected from the header.
    rpm_per_volt : float or None
        The output is in RPM: divide by this to get tacho volts (CE110: 200); None: volts.
    dead_time_max_s : float or None
        Upper search bound of the delay L [s]; None: 30 % of the record.
    converter_range_v : float
        Analog input range ±V used to detect a clipped output.
    sample_time_s : float
        Ts of every design [s].
    u_min_v, u_max_v : float
        Actuator range [V].
    load_v : float or None
        Load step of the ``load`` scenario [V]; None: the scenarios' default.
    nominal : bool
        Recommend the PIDNN optimised for the identified model alone (no robust design).
    uncertainty : tuple of 3 floats or None
        Relative spreads of K, T, L of the recommended robust design's model set; None: the
        identified 95 % intervals.
    trade_off : bool
        Also design for margins 0, ci95, ±5, ±10, ±20 % and draw ``tradeoff.png``.
    allow_negative_gain : bool
        Accept an identified K < 0 (the controllers are inverted).
    search : SearchSettings or None
        Budgets of every PIDNN optimisation (``servotune.design.search``); None: the defaults.
    envelope : bool
        Design the optimised PIDNNs for the operating envelope too (``servotune.design.envelope``:
        every set-point, step size and load a user will ask for), with the I neuron's
        back-calculation anti-windup; False: the paper's scenarios only, the paper's network.
    envelope_spec : mapping or None
        The envelope (keyword arguments of ``Envelope``, e.g. from ``parse_envelope``, in the rig's
        output unit: RPM on the CE110); None or a missing top: the whole range each design set
        holds with 10 % headroom.
    u_range : (float, float) or None
        The actuator range in its unit (``--u-range``); None: ``u_min_v``/``u_max_v`` when they
        are not the CE110's ±10 V, else the record's rig (``servotune.sysid.identify.record_rig``).
    y_unit : str or None
        The output's unit when the record does not state it (``--y-units``: V, rpm, rad/s, degC, %).
    robust_pidnn : bool
        With the envelope, also design the robust PIDNN over it (``pidnn_robust.json``; slow, and
        it holds fewer of the corners' steps than the recommended 2-DOF PID, ``pid_robust.json``);
        without the envelope the robust PIDNN is always designed and recommended.
    """

    time_column: str | None = None
    input_column: str | None = None
    output_column: str | None = None
    rpm_per_volt: float | None = None
    dead_time_max_s: float | None = None
    converter_range_v: float = 10.0
    sample_time_s: float = 0.01
    u_min_v: float = -10.0
    u_max_v: float = 10.0
    load_v: float | None = None
    nominal: bool = False
    uncertainty: tuple[float, float, float] | None = DEFAULT_UNCERTAINTY
    trade_off: bool = False
    allow_negative_gain: bool = False
    search: SearchSettings | None = None
    envelope: bool = True
    envelope_spec: Mapping | None = None
    u_range: tuple[float, float] | None = None
    y_unit: str | None = None
    robust_pidnn: bool = False

    def __post_init__(self) -> None:
        for name in ("sample_time_s", "u_min_v", "u_max_v", "converter_range_v"):
            if not math.isfinite(getattr(self, name)):
                raise InputError(f"{name} must be a finite number, got {getattr(self, name)!r}")
        if not self.u_min_v < self.u_max_v:
            raise InputError(f"u_min_v ({self.u_min_v:g}) must be below u_max_v ({self.u_max_v:g})")
        if self.rpm_per_volt is not None and not (math.isfinite(self.rpm_per_volt) and self.rpm_per_volt > 0):
            raise InputError(f"rpm_per_volt must be a positive number, got {self.rpm_per_volt:g}")
        if self.uncertainty is not None:
            spreads = tuple(float(v) for v in self.uncertainty)
            if len(spreads) != 3 or not all(math.isfinite(v) and 0.0 <= v < 1.0 for v in spreads):
                raise InputError(
                    f"uncertainty must be three relative spreads of K, T, L in [0, 1), got {self.uncertainty!r}"
                )
            object.__setattr__(self, "uncertainty", spreads)
        if self.nominal and self.trade_off:
            raise InputError("the trade-off designs robust controllers: it does not go with nominal")
        if self.u_range is not None:
            lo, hi = (float(v) for v in self.u_range)
            if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
                raise InputError(f"u_range must be MIN < MAX, finite, got {self.u_range!r}")
            object.__setattr__(self, "u_range", (lo, hi))
        if self.y_unit is not None and self.rpm_per_volt is not None and self.y_unit != "V":
            raise InputError(f"rpm_per_volt converts the output to tacho volts; it cannot go with y_unit {self.y_unit}")

    @property
    def actuator_range(self) -> tuple[float, float] | None:
        """The actuator range the options give: ``u_range``, else ``u_min_v``/``u_max_v`` unless they
        are the CE110's default (then None: the record's rig decides)."""
        if self.u_range is not None:
            return self.u_range
        return None if (self.u_min_v, self.u_max_v) == (-10.0, 10.0) else (self.u_min_v, self.u_max_v)

    @property
    def spreads(self) -> dict | None:
        """The relative spreads {"K", "T", "L"} of ``uncertainty``; None for the 95 % intervals."""
        return None if self.uncertainty is None else dict(zip("KTL", self.uncertainty))

    @property
    def loop(self) -> DesignLoop:
        """The loop every controller is designed for."""
        return DesignLoop(self.sample_time_s, self.u_min_v, self.u_max_v, self.load_v)


@dataclass(frozen=True)
class PipelineResult:
    """What :func:`run_pipeline` wrote and found.

    Attributes
    ----------
    folder : Path
        The output folder.
    summary : dict
        The ``pipeline.json`` object (``servotune.pipeline/1``).
    warnings : tuple of str
        The report's warnings (``servotune.report.warnings``): targets missed, fit doubts.
    """

    folder: Path
    summary: dict
    warnings: tuple[str, ...]

    @property
    def report_path(self) -> Path:
        """The Markdown report."""
        return self.folder / "report.md"

    def controller_file(self, key: str) -> dict:
        """The controller-file object of ``key`` (a key of ``summary["controllers"]``).

        Parameters
        ----------
        key : str
            ``kuhn``, ``pidnn_init``, ``pidnn_opt`` or ``pidnn_robust``.

        Returns
        -------
        dict
        """
        return json.loads((self.folder / f"{key}.json").read_text(encoding="utf-8"))


def uncertainty_label(spreads: dict | None) -> str:
    """The model set in words: "K ±20 %, T ±20 %, L ±30 %" or the identified intervals.

    Parameters
    ----------
    spreads : dict or None
        Relative spreads {"K", "T", "L"}; None: the identified 95 % intervals.

    Returns
    -------
    str
    """
    if spreads is None:
        return "the identified 95 % intervals"
    return ", ".join(f"{k} ±{100 * v:g} %" for k, v in spreads.items())


def check_output_folder(out: Path, force: bool = False) -> None:
    """Refuse an output folder that is a file, or is not empty without ``force`` (``InputError``).

    Parameters
    ----------
    out : Path
        The output folder (it need not exist).
    force : bool
        Accept a non-empty folder (only the pipeline's own files in it are replaced).
    """
    if out.exists():
        if not out.is_dir():
            raise InputError(f"{out}: --out exists and is not a folder")
        if any(out.iterdir()) and not force:
            raise InputError(f"{out}: folder exists and is not empty; choose another --out or add --force "
                             "(which replaces the pipeline's own files in it)")


def run_pipeline(csv_path: str | os.PathLike, out: str | os.PathLike, options: PipelineOptions = PipelineOptions(),
                 force: bool = False, progress: Progress = None) -> PipelineResult:
    """Identify, design, simulate and report on one step record; write every file into ``out``.

    Parameters
    ----------
    csv_path : str or path-like
        The step record: time [s], input [V], output [V or RPM].
    out : str or path-like
        The output folder (made, with its parent, if missing).
    options : PipelineOptions
        How to read, identify, design and judge.
    force : bool
        Write into a non-empty folder, replacing the pipeline's own files only.
    progress : callable, optional
        Called with one line of text per step.

    Returns
    -------
    PipelineResult
        The folder, the ``pipeline.json`` object and the report's warnings.
    """
    from servotune.kernel.jsonfile import temp_prefix
    from servotune.outputs import guard_outputs, output_folder_lock
    from servotune.report import warnings

    out = Path(out)
    check_output_folder(out, force)
    parent = out.resolve().parent
    if parent.exists() and not parent.is_dir():
        raise InputError(f"{out}: {parent} is not a folder")
    parent.mkdir(parents=True, exist_ok=True)  # `--out out/pipeline` on a fresh checkout
    guard_outputs([csv_path], folders=[(out, FILES)])
    lock = output_folder_lock(out)  # a second pipeline into the same folder gets an error line
    try:
        check_output_folder(out, force)  # again under the lock: another run may have filled it meanwhile
    except BaseException:
        lock.release()
        raise
    # Stage next to the target so the final moves are renames on one file system.
    try:
        staging = Path(tempfile.mkdtemp(prefix=temp_prefix(out.name), suffix=".partial", dir=parent))
    except OSError as exc:
        lock.release()
        raise InputError(f"cannot write {out}: {exc.strerror or exc}") from None
    try:
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(staging, 0o777 & ~umask)  # mkdtemp's folder is private; the report folder is not
        summary = build_pipeline(csv_path, staging, options, progress)
        move_in(staging, out, [f for f in FILES if (staging / f).exists()])
    finally:
        shutil.rmtree(staging, ignore_errors=True)
        lock.release()
    return PipelineResult(out, summary, tuple(warnings(summary)))


def move_in(staging: Path, out: Path, names: list[str]) -> None:
    """Move the staged files into ``out``: the whole folder at once when ``out`` is new.

    Parameters
    ----------
    staging : Path
        The staging folder, on the file system of ``out``.
    out : Path
        The output folder.
    names : list of str
        The files to move (when ``out`` exists; other files in it are left alone).
    """
    if not out.exists():
        os.rename(staging, out)  # the whole folder appears at once
        return
    for name in names:
        os.replace(staging / name, out / name)




@dataclass(frozen=True)
class Identified:
    """The pipeline's first step: the record, its fit and the rig it comes from.

    Attributes
    ----------
    record : StepRecord
        The record as read, in its own units.
    result : IdentificationResult
        The fit (K in ``rig.k_unit``).
    rig : Rig
        The rig (``servotune.kernel.rig``): the CE110 unless the record's units or range say otherwise.
    ident : dict
        The model-file object written to ``model.json``.
    """

    record: StepRecord
    result: IdentificationResult
    rig: Rig
    ident: dict

    @property
    def model(self) -> FopdtModel:
        """The identified model in the rig's units."""
        return self.result.model

    @property
    def frame(self) -> FopdtModel:
        """The model in the design frame (``Rig.to_design``: the CE110's own model)."""
        return self.rig.to_design(self.result.model)


@dataclass(frozen=True)
class DesignPlan:
    """What every design of a run shares: the loop, the robust model set and the envelopes
    (all in the design frame)."""

    loop: DesignLoop
    model_set: tuple
    env_nominal: Envelope | None
    env_robust: Envelope | None

    @property
    def load_v(self) -> float:
        """The ``load`` scenario's step [input units]."""
        return DEFAULT_LOAD_V if self.loop.load_v is None else float(self.loop.load_v)


def build_pipeline(csv_path: str | os.PathLike, folder: Path, options: PipelineOptions,
                   progress: Progress = None) -> dict:
    """Run every step, writing straight into ``folder`` (:func:`run_pipeline` stages it).

    The steps: :func:`identify_record`, :func:`plan_designs`, :func:`design_all`,
    :func:`write_recommended`, :func:`simulate_all` with :func:`write_response_figures`, then the
    judgements (:func:`paper_comparison`, :func:`robustness_check`, :func:`classical_methods`,
    :func:`envelope_summary`, :func:`trade_off_designs`) and :func:`write_summary`. Everything is
    computed in the design frame of the record's rig (``servotune.design.on_rig``) and reported in
    the rig's units; on the CE110 the frame is the rig itself.

    Parameters
    ----------
    csv_path : str or path-like
        The step record.
    folder : Path
        An existing folder to write every file into.
    options : PipelineOptions
        How to read, identify, design and judge.
    progress : callable, optional
        Called with one line of text per step.

    Returns
    -------
    dict
        The ``pipeline.json`` object.
    """
    def say(text: str) -> None:
        if progress is not None:
            progress(text)

    t0 = time.perf_counter()
    timing: dict[str, float] = {}
    found = identify_record(csv_path, folder, options, say)
    timing["identify_s"] = time.perf_counter() - t0
    plan = plan_designs(found, options, say)
    designs = design_all(found, plan, options, folder, timing, progress)
    rec_key = write_recommended(folder, designs, options)
    ctrls = frame_controllers(designs, found.rig, options)
    t1 = time.perf_counter()
    runs = simulate_all(ctrls, found.frame, plan.loop.u_min_v, plan.loop.u_max_v, plan.load_v)
    figures = write_response_figures(folder, runs, found.model, options, _pid111_settles(runs), found.rig)
    timing["simulate_and_plot_s"] = time.perf_counter() - t1
    judged = judge_designs(folder, ctrls, found, plan, options, timing, progress)
    summary = {
        "schema": PIPELINE_SCHEMA,
        "source": found.ident["source"],
        "identification": {k: v for k, v in found.ident.items() if k != "source"},
        "settings": {"sample_time_s": options.sample_time_s, "u_min_v": plan.loop.u_min_v,
                     "u_max_v": plan.loop.u_max_v, "load_v": plan.load_v, "robust": False,
                     "nominal_only": bool(options.nominal),
                     "uncertainty": None if options.nominal else uncertainty_label(options.spreads)},
        "controllers": {key: {"label": CONTROLLERS[key][0], "file": f"{key}.json", "mat": f"{key}.mat",
                              **data} for key, data in designs.items()},
        "recommended": recommended_summary(judged["robustness"], rec_key, options),
        "trade_off": judged["trade_off"],
        "pid111": _pid111_summary(runs, found.rig),
        "figures": figures,
        "paper": judged["paper"],
        "robustness": robustness_in_rig_units(judged["robustness"], found.rig),
        "classical_methods": judged["classical_methods"],
        "envelope": judged["envelope"],
        "files": {"model": "model.json", "fit": "fit.png", "summary": "pipeline.json", "report": "report.md"},
    }
    if not found.rig.is_ce110:  # the CE110's summary stays as it was: its units are the paper's
        summary["rig"], summary["units"] = found.rig.to_dict(), found.ident["units"]
    timing["total_s"] = time.perf_counter() - t0
    summary["timing"] = timing
    return write_summary(folder, summary)


def _pid111_settles(runs: dict) -> dict[str, bool]:
    """scenario → whether the paper's PID (1,1,1) settles there (it is drawn only then)."""
    return {name: all(m["settling_ratio"] is not None for m in runs[name]["pid111"]["metrics"]) for name in SCENARIOS}


def _pid111_summary(runs: dict, rig: Rig) -> dict:
    """The ``pid111`` object of ``pipeline.json``: the paper's PID (1,1,1), its metrics in the rig's units."""
    return {"label": CONTROLLERS["pid111"][0], "Kp": 1.0, "Ki": 1.0, "Kd": 1.0, "form": "parallel",
            "derivative_filter_n": SIMULINK_FILTER_N,
            "metrics": {name: metrics_in_rig_units(runs[name]["pid111"]["metrics"], rig) for name in SCENARIOS},
            "settles": _pid111_settles(runs)}


def judge_designs(folder: Path, ctrls: Mapping[str, Controller], found: Identified, plan: DesignPlan,
                  options: PipelineOptions, timing: dict, progress: Progress = None) -> dict:
    """Everything the report judges the designs by, each step timed into ``timing``.

    The paper's tables (:func:`paper_comparison`), the default model-error grid
    (:func:`robustness_check`), the classical identification methods (:func:`classical_methods`),
    the operating envelope (:func:`envelope_report`) and, with ``trade_off``, the margin
    trade-off (:func:`trade_off_designs`, ``tradeoff.png``).

    Parameters
    ----------
    folder : Path
        Where the figures go.
    ctrls : mapping
        The design frame's controllers (:func:`frame_controllers`).
    found : Identified
        The identification.
    plan : DesignPlan
        The loop, model set and envelopes.
    options : PipelineOptions
        The run's options.
    timing : dict
        Receives each step's seconds.
    progress : callable, optional
        Progress lines.

    Returns
    -------
    dict
        ``paper``, ``robustness`` (in the design frame), ``classical_methods``, ``envelope`` and
        ``trade_off``.
    """
    def say(text: str) -> None:
        if progress is not None:
            progress(text)

    rig, frame, loop = found.rig, found.frame, plan.loop
    out: JsonObject = {"trade_off": None}
    t1 = time.perf_counter()
    out["paper"] = paper_comparison(frame, ctrls["pidnn_opt"], options, rig)
    timing["paper_comparison_s"] = time.perf_counter() - t1
    t1 = time.perf_counter()
    out["robustness"] = robustness_check(ctrls, frame, loop.u_min_v, loop.u_max_v, plan.load_v)
    out["classical_methods"] = classical_methods(found.record, options.converter_range_v
                                                 if rig.output_in_converter_volts else 0.0)
    timing["robustness_and_classical_s"] = time.perf_counter() - t1
    t1 = time.perf_counter()
    out["envelope"] = envelope_report(folder, ctrls, found, plan, options, say)
    timing["envelope_check_s"] = time.perf_counter() - t1
    if options.trade_off:
        t1 = time.perf_counter()
        out["trade_off"] = trade_off_designs(frame, found.ident, ctrls, options, plan.load_v, progress, rig)
        write_trade_off_figure(folder / "tradeoff.png", out["trade_off"])
        timing["trade_off_s"] = time.perf_counter() - t1
    return out


def identify_record(csv_path: str | os.PathLike, folder: Path, options: PipelineOptions, say: Callable) -> Identified:
    """Read the record, find its rig, identify the model; write ``model.json`` and ``fit.png``.

    The record is read as ``servotune identify`` reads it: units rows and units in names,
    ``u_range`` and ``y_unit`` of ``options``; the ±range clipping check applies to an output in
    converter volts only.

    Parameters
    ----------
    csv_path : str or path-like
        The step record.
    folder : Path
        Where the files go.
    options : PipelineOptions
        Columns, units, range and the delay bound.
    say : callable
        Progress lines.

    Returns
    -------
    Identified
    """
    from servotune.plots.fit import plot_fit
    from servotune.sysid.identify import finish_rig, identify, record_rig, report_units, swapped_columns_warning
    from servotune.sysid.records import read_step_record

    u_range = options.actuator_range
    keep = None if options.y_unit is None else options.y_unit != "V"
    if keep is None and u_range is not None and (u_range[0] < -10.0 or u_range[1] > 10.0):
        keep = True  # a drive beyond the CE110's ±10 V: the output is not its tacho either
    record = read_step_record(str(csv_path), time=options.time_column, input=options.input_column,
                              output=options.output_column, rpm_per_volt=options.rpm_per_volt, keep_units=keep)
    rig, rig_notes = record_rig(record, u_range, options.y_unit)
    range_v = options.converter_range_v if rig.output_in_converter_volts else 0.0
    result = identify(record.t_s, record.u_v, record.y_v, converter_range_v=range_v,
                      dead_time_max_s=options.dead_time_max_s)
    model = result.model
    if model.gain < 0 and not options.allow_negative_gain:
        raise InputError(
            f"{str(csv_path)}: the identified gain K = {model.gain:.4g} is negative (a reverse-acting plant, "
            "or input and output wired or logged with opposite signs); check the record, or give "
            "--allow-negative-gain to design inverted controllers"
        )
    rig = finish_rig(rig, model.gain)
    ident = result.to_dict()
    ident["warnings"] = list(record.notes) + rig_notes + list(result.warnings)
    if {"input", "output"} & set(record.guessed):
        swapped = swapped_columns_warning(record.t_s, record.u_v, record.y_v, result.fit_percent)
        if swapped:
            ident["warnings"].append(swapped)
    if not rig.is_ce110:
        ident["units"], ident["rig"] = report_units(rig), rig.to_dict()
    ident["source"] = {"file": record.source, "columns": record.columns, "rpm_per_volt": record.rpm_per_volt}
    write_model_file(folder / "model.json", ident)
    plot_fit(record, result, folder / "fit.png", rig.y_unit, rig.u_unit)
    k_unit = "" if rig.is_ce110 else f" {rig.k_unit}"
    say(f"identified K {model.gain:.4g}{k_unit}, T {model.time_constant_s:.4g} s, L {model.dead_time_s:.4g} s "
        f"(fit {result.fit_percent:.1f} %)")
    return Identified(record, result, rig, ident)


def plan_designs(found: Identified, options: PipelineOptions, say: Callable) -> DesignPlan:
    """The loop, the robust model set and the envelopes every design of the run shares.

    Parameters
    ----------
    found : Identified
        The identification.
    options : PipelineOptions
        Ts, load, uncertainty and the envelope (``envelope_spec`` in the rig's output unit).
    say : callable
        Progress lines.

    Returns
    -------
    DesignPlan
        In the design frame.
    """
    from servotune.design.optimise import robust_model_set

    rig, frame = found.rig, found.frame
    load_v = DEFAULT_LOAD_V if options.load_v is None else options.load_v
    loop = DesignLoop(options.sample_time_s, rig.u_min, rig.u_max, load_v)
    ci95 = _ci95_in_frame(found.ident.get("ci95"), rig) if options.spreads is None else None
    model_set = tuple(robust_model_set(frame, ci95, options.spreads))
    env_nominal = env_robust = None
    if options.envelope and frame.gain > 0.0:
        env_nominal = build_envelope(options.envelope_spec, [frame], rig.u_max, rig, rig.u_min)
        env_robust = build_envelope(options.envelope_spec, model_set, rig.u_max, rig, rig.u_min)
        e, n = envelope_in_rig_units(env_robust.to_dict(), rig), envelope_in_rig_units(env_nominal.to_dict(), rig)
        sfx, unit = _unit_keys(rig)
        say(f"operating envelope: {e['setpoint_min' + sfx]:g}..{e['setpoint_max' + sfx]:g} {unit} robust "
            f"({n['setpoint_max' + sfx]:g} {unit} nominal), steps from {e['step_min' + sfx]:g} {unit}, "
            f"loads {e['load_min_v']:g}..{e['load_max_v']:g} {rig.u_unit}")
    return DesignPlan(loop, model_set, env_nominal, env_robust)


def design_all(found: Identified, plan: DesignPlan, options: PipelineOptions, folder: Path,
               timing: dict, progress: Progress = None) -> dict[str, dict]:
    """Design Kuhn, the PIDNN from it, the optimised PIDNN and (unless ``nominal``) the robust one;
    write each controller file and its .mat, in the rig's units (``design_on_rig``).

    Parameters
    ----------
    found : Identified
        The identification.
    plan : DesignPlan
        The loop, model set and envelopes.
    options : PipelineOptions
        The search budget and ``nominal``.
    folder : Path
        Where the files go.
    timing : dict
        Receives ``design_<key>_s``.
    progress : callable, optional
        Progress lines.

    Returns
    -------
    dict
        key → controller-file object, in :data:`CONTROLLERS` order.
    """
    from servotune.design.export_mat import write_mat
    from servotune.kernel.controller_file import controller_from_dict, write_controller_file

    def store(key: str, data: dict, t1: float) -> None:
        write_mat(folder / f"{key}.mat", data)
        write_controller_file(folder / f"{key}.json", data)
        designs[key] = data
        timing[f"design_{key}_s"] = time.perf_counter() - t1

    def design(key: str, method: str, design_options: MethodOptions | None, extra: Mapping = {}) -> None:
        t1 = time.perf_counter()
        store(key, {**design_on_rig(found.model, found.rig, method, plan.loop, design_options, progress=progress),
                    **extra}, t1)

    designs: dict[str, dict] = {}
    env = plan.env_robust
    robust = not options.nominal and env is not None
    label = uncertainty_label(options.spreads)
    with contextlib.ExitStack() as stack:
        side = None
        if robust and cores_available() >= 2:
            # The robust designs share nothing with the nominal ones: on a second core they run
            # while the nominal ones do (the pipeline then takes about the longer of the two, not their sum).
            if progress is not None:
                progress(f"designing pid-opt and pid-path robust over {label} and the envelope (in a second process)")
            side = stack.enter_context(SideProcess(robust_designs, found.model, found.rig, plan.loop,
                                                   plan.model_set, env))
        for key, method in DESIGNED.items():
            if progress is not None:
                progress(f"designing {method}")
            design(key, method, _design_options(method, options, plan.env_nominal))
        if robust:
            for key, data in _robust_files(side, found, plan, label, progress).items():
                design_s = data.pop("_design_s")
                store(key, {**data, "uncertainty": label}, time.perf_counter())
                timing[f"design_{key}_s"] = design_s  # its own time (the two robust designs run in turn)
    if not options.nominal and (env is None or options.robust_pidnn):
        if progress is not None:
            progress(f"designing pidnn-opt robust over {uncertainty_label(options.spreads)}")
        # The nominal envelope design starts the robust one: it already holds the envelope's steps.
        # (a PIDNN: the pidnn-opt design's file)
        initial = cast(PidnnController, controller_in_frame(controller_from_dict(designs["pidnn_opt"]),
                                                            found.rig)) if env else None
        design("pidnn_robust", "pidnn-opt",
               PidnnOptOptions(robust=True, model_set=plan.model_set, settings=options.search, envelope=env,
                               tracking_gain=TRACKING_GAIN if env else 0.0, initial=initial),
               {"uncertainty": uncertainty_label(options.spreads)})
    return designs


def _robust_files(side: SideProcess | None, found: Identified, plan: DesignPlan, label: str,
                  progress: Progress) -> dict[str, dict]:
    """:func:`robust_designs`' files: from the second process (its progress lines printed now), or made here."""
    if side is not None:
        files, lines = side.result()
        for line in cast(list, lines):
            if progress is not None:
                progress(line)
        return cast(dict, files)
    if progress is not None:
        progress(f"designing pid-opt and pid-path robust over {label} and the envelope")
    assert plan.env_robust is not None  # (only robust runs come here)
    return robust_designs(found.model, found.rig, plan.loop, plan.model_set, plan.env_robust, progress)


def robust_designs(model: FopdtModel, rig: Rig, loop: DesignLoop, model_set: tuple, env: Envelope,
                   progress: Progress = None) -> dict[str, dict]:
    """The two robust envelope designs, ``pid_robust`` (the 2-DOF PID's search) and ``pid_path``
    (the LP-designed set-point path with its governor), as controller-file objects in ``rig``'s units.

    Module level, so that :class:`servotune.side_process.SideProcess` can run it in a second
    process; each object carries its design time as ``_design_s`` (the caller removes it).

    Parameters
    ----------
    model : FopdtModel
        The identified model, in the rig's units.
    rig : Rig
    loop : DesignLoop
    model_set : tuple of FopdtModel
        The robust set, in the design frame.
    env : Envelope
        The robust envelope.
    progress : callable, optional

    Returns
    -------
    dict
        key → controller-file object.
    """
    out = {}
    for key, method, design_options in (
            ("pid_robust", "pid-opt", PidOptOptions(robust=True, model_set=model_set, envelope=env)),
            ("pid_path", "pid-path", PidPathOptions(model_set=model_set, envelope=env))):
        if progress is not None:
            progress(f"designing {method} robust")
        t0 = time.perf_counter()
        data = design_on_rig(model, rig, method, loop, design_options, progress=progress)
        out[key] = {**data, "_design_s": time.perf_counter() - t0}
    return out


def write_recommended(folder: Path, designs: Mapping[str, dict], options: PipelineOptions) -> str:
    """Write ``recommended.json``: the robust design (``nominal``: the nominal one), saying why.

    Parameters
    ----------
    folder : Path
        Where it goes.
    designs : mapping
        :func:`design_all`'s files.
    options : PipelineOptions
        ``nominal`` and the uncertainty.

    Returns
    -------
    str
        The key of the recommended design.
    """
    from servotune.kernel.controller_file import write_controller_file

    rec_key = "pidnn_opt" if options.nominal else ("pid_robust" if "pid_robust" in designs else "pidnn_robust")
    if not options.nominal and _path_holds(designs.get("pid_path")):
        rec_key = "pid_path"
    recommended = dict(designs[rec_key])
    why = ("--nominal: optimised for the identified model alone" if options.nominal else
           f"optimised for the worst case over {uncertainty_label(options.spreads)} around the identified "
           "model: a rig whose load or temperature differs from the identification day stays inside its "
           "bounds; the nominal design is pidnn_opt.json")
    if rec_key == "pid_robust":
        why += ("; the 2-DOF PID with back-calculation and a set-point filter, because it holds every step "
                "of the operating envelope on the box's corners, where the robust PIDNN does not "
                "(docs: the operating envelope; the robust PIDNN with --robust-pidnn)")
    if rec_key == "pid_path":
        why += ("; the PID with a set-point path designed by an LP and a reference governor, because it holds "
                "every step of the operating envelope on the model and the box's corners and settles the "
                f"paper step within {designs['pid_path']['verification']['worst_paper_ratio']:.3g} × its limit on "
                "the robust set (the 2-DOF PID, pid_robust.json, is the fallback when it does not)")
    recommended["recommended"] = {"source": f"{rec_key}.json", "why": why}
    write_controller_file(folder / "recommended.json", recommended)
    return rec_key


def _path_holds(data: dict | None) -> bool:
    # The path design is recommended only where its own checks hold: the envelope on the model
    # (the file's envelope_check) and on the corners, with a settled paper step on the whole set.
    return bool(data and data.get("verification", {}).get("ok") and data.get("envelope_check", {}).get("ok"))


def frame_controllers(designs: Mapping[str, dict], rig: Rig, options: PipelineOptions) -> dict[str, Controller]:
    """The designed controllers in the design frame, with the paper's PID (1,1,1) as its Simulink
    set-up would run it (B's reproduction), on the frame's output like the others.

    Parameters
    ----------
    designs : mapping
        Controller-file objects in the rig's units.
    rig : Rig
        Their rig.
    options : PipelineOptions
        Ts.

    Returns
    -------
    dict
        key → controller.
    """
    from servotune.kernel.controller_file import controller_from_dict
    from servotune.kernel.pid import PidController

    ctrls: dict[str, Controller] = {key: controller_in_frame(controller_from_dict(data), rig)
                                    for key, data in designs.items()}
    ctrls["pid111"] = PidController(1.0, 1.0, 1.0, options.sample_time_s, rig.u_min, rig.u_max,
                                    derivative_filter_n=SIMULINK_FILTER_N)
    return ctrls


def recommended_summary(robustness: dict, rec_key: str, options: PipelineOptions) -> dict:
    """The ``recommended`` object of ``pipeline.json``: the design and its figures on the default grid.

    Parameters
    ----------
    robustness : dict
        :func:`robustness_check`'s result.
    rec_key : str
        The recommended design's key.
    options : PipelineOptions
        ``nominal`` and the uncertainty.

    Returns
    -------
    dict
    """
    rec_check = robustness["controllers"][rec_key]
    return {"controller": rec_key, "file": "recommended.json", "source": f"{rec_key}.json",
            "uncertainty": None if options.nominal else uncertainty_label(options.spreads),
            "worst_overshoot_percent_default_grid": rec_check["worst"]["step"]["overshoot_percent"],
            "worst_settling_ratio_default_grid": rec_check["worst"]["step"]["settling_ratio"],
            "nominal_settling_ratio": rec_check["nominal"]["step"]["settling_ratio"],
            "nominal_design_nominal_settling_ratio":
                robustness["controllers"]["pidnn_opt"]["nominal"]["step"]["settling_ratio"]}


def envelope_report(folder: Path, ctrls: Mapping[str, Controller], found: Identified, plan: DesignPlan,
                    options: PipelineOptions, say: Callable) -> dict | None:
    """Kuhn and the optimised PIDNNs over the envelope (the robust design's, or the default one),
    in the rig's units, and ``envelope.png``; None for a reverse-acting model.

    Parameters
    ----------
    folder : Path
        Where the figure goes.
    ctrls : mapping
        The frame's controllers.
    found : Identified
        The identification.
    plan : DesignPlan
        The model set and envelopes.
    options : PipelineOptions
        The spreads of the corners' box.
    say : callable
        Progress lines.

    Returns
    -------
    dict or None
    """
    rig, frame = found.rig, found.frame
    if frame.gain <= 0.0:
        return None
    env = plan.env_robust or build_envelope(None, plan.model_set, rig.u_max, rig, rig.u_min)
    say("checking every controller over the operating envelope")
    keys = [k for k in JUDGED if k in ctrls]
    envelope = envelope_in_rig_units(envelope_summary({k: ctrls[k] for k in keys}, frame, env,
                                                      options.spreads or {}), rig)
    save_envelope_figure(folder / "envelope.png",
                         {CONTROLLERS[k][0]: {**v, "key": _COLOR_KEYS.get(k, "")}
                          for k, v in envelope["controllers"].items()},
                         {"nominal": envelope["targets"]["nominal"]["overshoot_percent"],
                          "corners": envelope["targets"]["corners"]["overshoot_percent"]}, _unit_keys(rig)[1])
    envelope["figure"] = "envelope.png"
    return envelope


def write_summary(folder: Path, summary: dict) -> dict:
    """Write ``pipeline.json`` and ``report.md`` (``servotune.report``) from ``summary``.

    Parameters
    ----------
    folder : Path
        Where they go.
    summary : dict
        The ``servotune.pipeline/1`` object.

    Returns
    -------
    dict
        ``summary`` as written (NaN and infinities as null).
    """
    from servotune.kernel.jsonfile import write_atomic
    from servotune.report import write_report

    summary = json_safe(summary)
    write_atomic(folder / "pipeline.json", json.dumps(summary, indent=2, allow_nan=False) + "\n")
    write_report(folder / "report.md", summary)
    return summary


def _unit_keys(rig: Rig) -> tuple[str, str]:
    """(the key suffix, the unit) of an output quantity in the summary: ``_rpm``, RPM on the CE110."""
    return ("_rpm", "RPM") if rig.is_ce110 or rig.y_unit == "V" else ("_y", rig.y_unit)


def _ci95_in_frame(ci95: dict | None, rig: Rig) -> dict | None:
    """The identified 95 % intervals with K's in the design frame."""
    if not isinstance(ci95, dict) or rig.design_scale() == 1.0 or not ci95.get("K"):
        return ci95
    return {**ci95, "K": [v / rig.design_scale() for v in ci95["K"]]}


def robustness_in_rig_units(robustness: dict, rig: Rig) -> dict:
    """:func:`robustness_check`'s result with its models' K and its metrics in the rig's units.

    Parameters
    ----------
    robustness : dict
        In the design frame.
    rig : Rig
        The rig.

    Returns
    -------
    dict
    """
    if rig.is_ce110:
        return robustness
    scale = rig.design_scale()
    return {"models": [{**m, "K": m["K"] * scale} for m in robustness["models"]],
            "controllers": {key: {which: {seg: metrics_in_rig_units([m], rig)[0] for seg, m in res[which].items()}
                                  for which in res} for key, res in robustness["controllers"].items()}}


def _design_options(method: str, options: PipelineOptions, envelope: Envelope | None = None) -> MethodOptions | None:
    """The design options of ``method`` in the pipeline (its search budget and envelope for the optimised PIDNN)."""
    if method == "pidnn-opt":
        return PidnnOptOptions(settings=options.search, envelope=envelope,
                               tracking_gain=TRACKING_GAIN if envelope is not None else 0.0)
    return None  # the method's defaults


_COLOR_KEYS = {"kuhn": "kuhn", "pidnn_opt": "pidnn", "pidnn_robust": "pid111", "pid_robust": "pidnn-init",
               "pid_path": "pid-path"}


def envelope_summary(ctrls: Mapping[str, Controller], model: FopdtModel, env: Envelope, spreads: Mapping) -> dict:
    """Every controller of ``ctrls`` over the envelope: on the model at the nominal targets and on
    the eight corners of the box (``spreads``, default ±20/±20/±30 %) at the robust targets, with
    the small-signal margins on the model and the worst over the corners.

    Parameters
    ----------
    ctrls : mapping of str to Controller
    model : FopdtModel
    env : Envelope
    spreads : mapping
        Relative spreads {"K", "T", "L"} of the box.

    Returns
    -------
    dict
        ``envelope``, ``targets`` and, per controller, ``nominal`` and ``corners`` rows by step size,
        ``worst`` of each, ``ok`` of each and ``margins``.
    """
    corners = box_corners(model, dict(spreads))
    out: dict = {"envelope": env.to_dict(),
                 "targets": {"nominal": dataclasses.asdict(EnvelopeTargets()),
                             "corners": dataclasses.asdict(EnvelopeTargets.robust())},
                 "corner_models": [m.to_dict() for m in corners], "controllers": {}}
    for key, ctrl in ctrls.items():
        nom = check_envelope(ctrl, model, env)
        rob = check_envelope(ctrl, corners, env, EnvelopeTargets.robust())
        try:
            margins = margins_over(ctrl, [model, *corners])
        except (TypeError, ValueError):
            margins = None
        out["controllers"][key] = {"nominal": nom.by_size(), "corners": rob.by_size(),
                                   "worst": {"nominal": nom.worst(), "corners": rob.worst()},
                                   "ok": {"nominal": nom.ok, "corners": rob.ok}, "margins": margins,
                                   "failures": [dataclasses.asdict(s) for s in (nom.failures + rob.failures)[:10]]}
    return out


def simulate_all(ctrls: Mapping[str, Controller], model: FopdtModel, u_min_v: float, u_max_v: float,
                 load_v: float) -> dict:
    """Every controller on every scenario, with its segment metrics.

    Parameters
    ----------
    ctrls : dict of str to Controller
        Key → controller.
    model : FopdtModel
        The plant.
    u_min_v, u_max_v : float
        Actuator range [V].
    load_v : float
        Load step of the ``load`` scenario [V].

    Returns
    -------
    dict
        scenario → key → {"response": ClosedLoopResponse, "segments": [SegmentMetrics], "metrics": [dict]}.
    """
    from servotune.design.metrics import response_metrics
    from servotune.kernel.scenarios import make_scenario
    from servotune.kernel.simulate import simulate_closed_loop

    out: dict = {}
    for name in SCENARIOS:
        sc = make_scenario(name, load_v=load_v)
        out[name] = {}
        for key, ctrl in ctrls.items():
            res = simulate_closed_loop(ctrl, model, sc, u_min_v=u_min_v, u_max_v=u_max_v)
            segs = response_metrics(res, sc, model, u_min_v, u_max_v)
            out[name][key] = {"response": res, "segments": segs, "metrics": [s.to_dict() for s in segs]}
    return out


def write_response_figures(folder: Path, runs: dict, model: FopdtModel, options: PipelineOptions,
                           pid111_settles: dict, rig: Rig | None = None) -> dict:
    """Overview and zoomed response figure per scenario (the output in the rig's unit).

    Parameters
    ----------
    folder : Path
        Where the PNG files go.
    runs : dict
        :func:`simulate_all`'s result.
    model : FopdtModel
        The identified model (for the titles).
    options : PipelineOptions
        Ts and the actuator range (for the titles and the command axes).
    pid111_settles : dict
        scenario → whether PID(1,1,1) settles there (it is drawn only then).
    rig : Rig, optional
        The rig (default the CE110): its actuator range, and its output unit per frame volt.

    Returns
    -------
    dict
        scenario → {"overview", "zoom", "traces"}.
    """
    from servotune.plots.response import Trace, response_figure
    from servotune.plots.style import save_figure

    rig = Rig() if rig is None else rig
    axes: JsonObject = {"u_min_v": rig.u_min, "u_max_v": rig.u_max}
    if rig.y_unit != "V":  # the frame's output drawn in the rig's unit
        per = rig.design_scale() / RPM_PER_VOLT
        axes.update(rpm_per_volt=rig.design_scale(), y_label=f"{rig.y_quantity} [{rig.y_unit}]",
                    u_label=f"u [{rig.u_unit}]")
    out: JsonObject = {}
    for name in SCENARIOS:
        keys = [k for k in ("kuhn", "pid111", "pidnn_init", "pidnn_opt") if k != "pid111" or pid111_settles[name]]
        traces = []
        for key in keys:
            res = runs[name][key]["response"]
            label, colour = CONTROLLERS[key]
            # The Kuhn-initialised PIDNN lies exactly on Kuhn's curve until a neuron saturates:
            # dashed, so it does not hide Kuhn's.
            traces.append(Trace(label, res.t_s, res.r_v, res.y_v, res.u_v, colour,
                                (0, (4, 3)) if key == "pidnn_init" else "-"))
        segments = runs[name]["kuhn"]["segments"]  # band and limit depend on the scenario and model only
        if rig.y_unit != "V":
            segments = [dataclasses.replace(m, **{f: getattr(m, f) * per for f in ("from_rpm", "to_rpm", "band_rpm")
                                                  if getattr(m, f, None) is not None}) for m in segments]
        k_unit = "" if rig.is_ce110 else f" {rig.k_unit}"
        title = (
            f"scenario {name} on the identified model K {model.gain:.3g}{k_unit}, T {model.time_constant_s:.3g} s, "
            f"L {1000 * model.dead_time_s:.3g} ms (Ts {1000 * options.sample_time_s:g} ms, "
            f"u in [{rig.u_min:g}, {rig.u_max:g}] {rig.u_unit})"
        )
        entry: JsonObject = {"traces": [CONTROLLERS[k][0] for k in keys]}
        for kind, zoom in (("overview", OVERVIEW_S), ("zoom", ZOOM_S)):
            filename = f"response_{name}.png" if kind == "overview" else f"response_{name}_zoom.png"
            fig = response_figure(traces, segments, title=title + ("" if kind == "overview"
                                  else f" — first {ZOOM_S:g} s after each event"), zoom_s=zoom, **axes)
            save_figure(fig, folder / filename)
            entry[kind] = filename
        out[name] = entry
    return out


def robustness_check(ctrls: Mapping[str, Controller], model: FopdtModel, u_min_v: float, u_max_v: float,
                     load_v: float) -> dict:
    """Kuhn and the optimised PIDNNs on the default 3×3×3 model-error grid (``servotune.design.optimise.verify``).

    Parameters
    ----------
    ctrls : dict of str to Controller
        Key → controller (``kuhn``, ``pidnn_opt``, ``pidnn_robust`` are checked when present).
    model : FopdtModel
        The nominal model, the grid's centre.
    u_min_v, u_max_v : float
        Actuator range [V].
    load_v : float
        Load step of the ``load`` scenario [V].

    Returns
    -------
    dict
        ``models`` (the grid) and ``controllers``: key → {"nominal", "worst"}.
    """
    from servotune.design.optimise import robust_model_set, verify

    grid = robust_model_set(model)
    out: JsonObject = {"models": [m.to_dict() for m in grid], "controllers": {}}
    for key in [k for k in JUDGED if k in ctrls]:
        check = verify(ctrls[key], grid, grid.index(model), u_min_v, u_max_v, load_v)
        out["controllers"][key] = {"nominal": check.nominal(), "worst": check.worst()}
    return out


def classical_methods(record: StepRecord, range_v: float) -> dict:
    """The classical single-step methods on the same record, next to the default fit.

    Parameters
    ----------
    record : StepRecord
        The record (``servotune.sysid.records.read_step_record``).
    range_v : float
        Analog input range ±V used to detect a clipped output.

    Returns
    -------
    dict
        method → the model, fit % and 95 % intervals, or {"error": reason}.
    """
    from servotune.kernel.errors import InputError
    from servotune.sysid.identify import METHODS, identify

    out: JsonObject = {}
    for method in METHODS:
        if method == "lsq":
            continue
        try:
            r = identify(record.t_s, record.u_v, record.y_v, method=method, converter_range_v=range_v)
        except InputError as exc:
            out[method] = {"error": str(exc)}
            continue
        out[method] = {**r.model.to_dict(), "fit_percent": r.fit_percent,
                       "ci95": {k: list(v) for k, v in r.ci95.items()}, "warnings": list(r.warnings)}
    return out


def paper_comparison(model: FopdtModel, pidnn: Controller, options: PipelineOptions, rig: Rig | None = None) -> dict:
    """The paper's Tables 1–2 against ours on the identified model (``servotune.design.reproduce``).

    Parameters
    ----------
    model : FopdtModel
        The identified model.
    pidnn : Controller
        The PIDNN shown as the paper's neural PID.
    options : PipelineOptions
        Ts and the actuator range of this run.
    rig : Rig, optional
        The record's rig (default the CE110).

    Returns
    -------
    dict
        The tables, or {"skipped": reason} when this run's set-up is not the paper's (the CE110's
        tacho, Ts 10 ms, ±10 V).
    """
    from servotune.design.reproduce import SAMPLE_TIME_S, U_MAX_V, U_MIN_V, reproduce_tables

    if rig is not None and rig.y_unit != "V":
        return {"skipped": f"the paper's rig is the CE110, its speed in tacho volts; this record's output is in "
                           f"{rig.y_unit}, its input in [{rig.u_min:g}, {rig.u_max:g}] {rig.u_unit}"}
    if rig is not None:
        options = dataclasses.replace(options, u_min_v=rig.u_min, u_max_v=rig.u_max)

    if (abs(options.sample_time_s - SAMPLE_TIME_S) > 1e-12 or options.u_min_v != U_MIN_V or options.u_max_v != U_MAX_V):
        return {
            "skipped": f"the paper's set-up is Ts {SAMPLE_TIME_S * 1000:g} ms, u in [{U_MIN_V:g}, {U_MAX_V:g}] V; "
            f"this run used Ts {options.sample_time_s * 1000:g} ms, u in [{options.u_min_v:g}, {options.u_max_v:g}] V"
        }
    rep = reproduce_tables(model=model, pidnn=pidnn, pidnn_label="the pipeline's optimised PIDNN (pidnn_opt.json)")
    return rep.to_dict()


def trade_off_designs(model: FopdtModel, ident: dict, ctrls: Mapping[str, Controller], options: PipelineOptions,
                      load_v: float, progress: Progress = None, rig: Rig | None = None) -> list[dict]:
    """Per margin (0 = the nominal design, then TRADE_OFF_MARGINS): the nominal and the worst-case
    step settling ratio and worst overshoot on the default grid (``servotune.design.optimise.verify``).

    Parameters
    ----------
    model : FopdtModel
        The identified model.
    ident : dict
        The identification (its ``ci95`` is the ci95 margin's set).
    ctrls : dict of str to Controller
        The designs made already (``pidnn_opt``; ``pidnn_robust`` when its margin is one of these).
    options : PipelineOptions
        Ts, range, uncertainty and search budget of this run.
    load_v : float
        Load step of the ``load`` scenario [V].
    progress : callable, optional
        Called with one line of text per design.
    rig : Rig, optional
        The rig (default the CE110): ``model`` is in its design frame, and its actuator range is used.

    Returns
    -------
    list of dict
        ``margin``, ``nominal_ratio``, ``worst_ratio``, ``worst_overshoot_percent`` per margin.
    """
    from servotune.design.optimise import robust_model_set, verify
    from servotune.kernel.controller_file import controller_from_dict

    rig = Rig() if rig is None else rig
    lo, hi = rig.u_min, rig.u_max
    ident = {**ident, "ci95": _ci95_in_frame(ident.get("ci95"), rig)}

    grid = robust_model_set(model)
    rows = []
    margins: list[tuple[str, Literal["nominal"] | float | None]] = [("0", "nominal"), *TRADE_OFF_MARGINS.items()]
    for label, spread in margins:
        if spread == "nominal":
            ctrl = ctrls["pidnn_opt"]
        elif ("pidnn_robust" in ctrls and spread is not None and options.spreads is not None
              and all(math.isclose(options.spreads[k], f * spread) for k, f in (("K", 1.0), ("T", 1.0), ("L", 1.5)))):
            ctrl = ctrls["pidnn_robust"]  # the recommended design is this margin already
        else:
            if progress is not None:
                progress(f"trade-off: designing for margin {label}")
            ci = ident.get("ci95") if spread is None else None
            spreads = None if spread is None else {"K": spread, "T": spread, "L": 1.5 * spread}
            data = design_controller_file(
                model,
                "pidnn-opt",
                DesignLoop(options.sample_time_s, lo, hi, load_v),
                PidnnOptOptions(
                    robust=True, model_set=tuple(robust_model_set(model, ci, spreads)), settings=options.search
                ),
            )
            ctrl = controller_from_dict(data)
        check = verify(ctrl, grid, grid.index(model), lo, hi, load_v)
        rows.append({"margin": label, "nominal_ratio": check.nominal()["step"]["settling_ratio"],
                     "worst_ratio": check.worst()["step"]["settling_ratio"],
                     "worst_overshoot_percent": check.worst()["step"]["overshoot_percent"]})
    return rows


def write_trade_off_figure(path: Path, rows: list[dict]) -> None:
    """Nominal settling ratio (x) against the worst-case ratio and overshoot on the default grid.

    Parameters
    ----------
    path : Path
        The PNG file.
    rows : list of dict
        :func:`trade_off_designs`'s rows.
    """
    from servotune.plots.style import pyplot, save_figure

    plt = pyplot()
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(9, 3.6))
    for r in rows:
        x = r["nominal_ratio"]
        for ax, y in ((a1, r["worst_ratio"]), (a2, r["worst_overshoot_percent"])):
            if x is not None and y is not None:
                ax.plot(x, y, "o", color="#d62728")
                ax.annotate(r["margin"], (x, y), textcoords="offset points", xytext=(4, 4), fontsize=8)
    a1.set_xlabel("nominal settling ratio")
    a1.set_ylabel("worst settling ratio on the K±20/T±20/L±30 % grid")
    a2.set_xlabel("nominal settling ratio")
    a2.set_ylabel("worst overshoot % on that grid")
    a2.axhline(5.0, color="#7f7f7f", lw=0.8, ls="--")
    fig.suptitle("design margin trade-off (200 RPM step)")
    save_figure(fig, path)
