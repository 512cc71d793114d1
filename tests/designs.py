"""The deterministic optimisations the tests share, computed once per test run or read from golden files.

An optimisation takes seconds, and the same one used to run in several tests. Two ways out:

- :func:`paper_pidnn` runs ``optimise_pidnn(PAPER_MODEL)`` once per test run (the default suite's
  one real run of the optimiser; ``tests/design/test_optimise.py`` checks it).
- :data:`GOLDEN` names the other optimisations the default suite needs: their results are stored
  in ``tests/golden/optimisations.json`` and :func:`golden` rebuilds an ``Optimisation`` from the
  file, its ``verification`` simulated afresh for the stored controller. The ``slow`` test
  ``tests/test_golden.py`` runs each optimisation again and checks that it gives the stored result.

Regenerate the file (after a change of the optimiser, the identification or the bundled data)::

    .venv/bin/python -m tests.designs
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import sys
from collections.abc import Callable
from pathlib import Path

from servotune.kernel.model import PAPER_MODEL, FopdtModel

ROOT = Path(__file__).resolve().parents[1]
GOLDEN_FILE = Path(__file__).resolve().parent / "golden" / "optimisations.json"
PIPELINE_RECORD = ROOT / "data" / "ce110_step.csv"
# The replayed call must be this close to the stored one (relative, on K, T and L): the stored
# design belongs to that model; the verification is simulated on the model of the actual call.
MODEL_RTOL = 1e-9


@functools.cache
def _heldout_first_plant() -> FopdtModel:
    from tests.design.test_heldout import PLANTS

    return PLANTS[0]


class _Called(Exception):
    pass


@functools.cache
def _pipeline_call() -> tuple:
    """(model, keyword arguments) of the ``optimise_pidnn`` call ``servotune pipeline --nominal
    --no-envelope`` makes on the bundled step record: recorded by running the pipeline up to that
    call (the paper-only design; the envelope designs are tested in tests/cli/test_library.py)."""
    import contextlib
    import io
    import tempfile

    import pytest

    import servotune.design.optimise
    from servotune.cli import main

    seen = []

    def stop(model, progress=None, **kwargs):
        seen.append((model, kwargs))
        raise _Called

    with tempfile.TemporaryDirectory() as tmp, pytest.MonkeyPatch.context() as mp:
        mp.setattr(servotune.design.optimise, "optimise_pidnn", stop)
        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()), \
                contextlib.suppress(_Called):
            main(["pipeline", str(PIPELINE_RECORD), "--out", str(Path(tmp) / "out"), "--nominal", "--no-envelope"])
    assert len(seen) == 1, "the pipeline no longer calls servotune.design.optimise.optimise_pidnn once"
    return seen[0]


def _pid_settings():
    from servotune.design.search import SearchSettings

    # The budget of test_optimise's PID comparison.
    return SearchSettings(candidates=5000, polish_rounds=4, tighten_steps=2)


# name -> (optimiser function name, model, keyword arguments): each call as the tests make it.
GOLDEN: dict[str, tuple[str, Callable[[], FopdtModel], Callable[[], dict]]] = {
    "pid-paper": ("optimise_pid", lambda: PAPER_MODEL, lambda: {"settings": _pid_settings()}),
    "pidnn-heldout-0": ("optimise_pidnn", _heldout_first_plant, dict),
    # the call of `servotune pipeline --nominal` on the bundled record, as the pipeline makes it
    "pidnn-pipeline": ("optimise_pidnn", lambda: _pipeline_call()[0], lambda: dict(_pipeline_call()[1])),
}
# Replayed in place of the optimiser (by Replay): the file keeps their call's arguments too.
REPLAYED = ("pidnn-pipeline",)


def _optimiser(name: str):
    from servotune.design import optimise

    return getattr(optimise, name)


@functools.cache
def paper_pidnn():
    """``(optimise_pidnn(PAPER_MODEL), progress lines)``, computed once per test run."""
    lines: list[str] = []
    result = _optimiser("optimise_pidnn")(PAPER_MODEL, progress=lines.append)
    return result, tuple(lines)


@functools.cache
def kuhn_reproduction():
    """``reproduce_tables()`` (its neural-PID row: the Kuhn-initialised PIDNN), once per test run."""
    from servotune.design.reproduce import reproduce_tables

    return reproduce_tables()


def reproduce_tables_once(real):
    """Stands in for ``reproduce_tables``: :func:`kuhn_reproduction` for its own call (without a
    PIDNN the label is not used), ``real`` for any other."""

    def call(model=PAPER_MODEL, pidnn=None, pidnn_label="PIDNN"):
        if model == PAPER_MODEL and pidnn is None:
            return kuhn_reproduction()
        return real(model, pidnn, pidnn_label)

    return call


def compute(name: str, progress=None):
    """Run the optimisation ``name`` of :data:`GOLDEN` afresh."""
    function, model, kwargs = GOLDEN[name]
    return _optimiser(function)(model(), progress=progress, **kwargs())


# ---------------------------------------------------------------------------------------------
# The file: every field of the Optimisation but the controller (a controller-file object), the
# verification (simulated again on reading) and the model set (the call's).

_REBUILT = ("controller", "verification", "model_set")


def _jsonable(value):
    if isinstance(value, (tuple, list)):
        return [_jsonable(v) for v in value]
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    return value


def _call_key(kwargs: dict):
    """Keyword arguments as JSON (what is not JSON by its repr)."""
    return json.loads(json.dumps(_jsonable(kwargs), default=repr))


def _tuples(value):
    if isinstance(value, list):
        return tuple(_tuples(v) for v in value)
    return value


def to_record(name: str, result, progress_lines) -> dict:
    from servotune.kernel.controller_file import controller_to_dict

    function, model, kwargs = GOLDEN[name]
    fields = {f.name: _jsonable(getattr(result, f.name)) for f in dataclasses.fields(result)
              if f.name not in _REBUILT}
    out = {"function": function, "model": model().to_dict(), "call": repr(kwargs()),
           "controller": controller_to_dict(result.controller, "golden"),
           "fields": fields, "progress": list(progress_lines)}
    if name in REPLAYED:
        out["kwargs"] = _call_key(kwargs())
    return out


@functools.cache
def _records() -> dict:
    return json.loads(GOLDEN_FILE.read_text(encoding="utf-8"))


def record(name: str) -> dict:
    return _records()[name]


def _rebuild(rec: dict, model: FopdtModel, kwargs: dict, progress=None):
    from servotune.design import optimise
    from servotune.kernel.controller_file import controller_from_dict

    for line in rec["progress"]:  # what the run reported, in order
        if progress is not None:
            progress(line)
    controller = controller_from_dict(rec["controller"])
    keys = {k: kwargs[k] for k in ("u_min_v", "u_max_v", "load_v") if k in kwargs}
    verification = optimise.verify(controller, [model], 0, **keys)
    fields = {k: (v if k == "stage_times_s" else _tuples(v)) for k, v in rec["fields"].items()}
    fields["targets"] = tuple(dict(t) for t in rec["fields"]["targets"])
    return optimise.Optimisation(controller=controller, verification=verification, model_set=(model,), **fields)


@functools.cache
def golden(name: str):
    """The stored result of the optimisation ``name`` of :data:`GOLDEN`, as an ``Optimisation``
    (rebuilt once per test run)."""
    rec = record(name)
    _, _, kwargs = GOLDEN[name]
    # the stored model and call (tests/test_golden.py checks them against the live ones, slow)
    return _rebuild(rec, FopdtModel.from_dict(rec["model"]), rec["kwargs"] if name in REPLAYED else kwargs())


def _same_model(a: FopdtModel, b: dict) -> bool:
    return all(math.isclose(x, y, rel_tol=MODEL_RTOL, abs_tol=0.0)
               for x, y in zip((a.gain, a.time_constant_s, a.dead_time_s), (b["K"], b["T"], b["L"])))


class Replay:
    """Stands in for ``optimise_pidnn``: the golden ``name`` for its own call, the real optimiser
    for any other; ``used`` counts the replays (a test asserts its call was the stored one)."""

    def __init__(self, name: str):
        self.name = name
        self.used = 0
        self.real = _optimiser(GOLDEN[name][0])

    def __call__(self, model, progress=None, **kwargs):
        rec = record(self.name)
        if _same_model(model, rec["model"]) and _call_key(kwargs) == rec["kwargs"]:
            self.used += 1
            return _rebuild(rec, model, kwargs, progress)
        return self.real(model, progress=progress, **kwargs)


def write(names=None) -> None:
    """Recompute the optimisations and write the golden file (atomically)."""
    out = dict(_records()) if GOLDEN_FILE.exists() else {}
    for name in names or GOLDEN:
        lines: list[str] = []
        result = compute(name, progress=lines.append)
        out[name] = to_record(name, result, lines)
        print(f"{name}: {result.status}, {result.start}, {result.total_time_s:.1f} s", file=sys.stderr)
    GOLDEN_FILE.parent.mkdir(exist_ok=True)
    tmp = GOLDEN_FILE.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(out, indent=1, sort_keys=True) + "\n", encoding="utf-8")
    tmp.replace(GOLDEN_FILE)


if __name__ == "__main__":
    write(sys.argv[1:] or None)
