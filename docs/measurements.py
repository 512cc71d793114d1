"""The Measurements page: bench scripts' outputs, saved by running them, rendered with their commands.

Nothing on the page is typed by hand. ``--run`` executes each bench of :data:`BENCHES` (small
budgets, so the whole set takes a few minutes), and saves for each one its command, its complete
output, its exit status, the wall time, the machine's load, the date and the commit into
``docs/measurements/NAME.json``. The Sphinx build (``docs/conf.py``) calls :func:`write_page`,
which only reads those files: the docs build does not re-run the benches, so CI stays fast.

    python3 docs/measurements.py --run            # every bench of the table, then the page
    python3 docs/measurements.py --run identify   # one of them
    python3 docs/measurements.py                  # the page from the saved outputs only
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import shlex
import subprocess
import sys
import time
from pathlib import Path

DOCS = Path(__file__).resolve().parent
ROOT = DOCS.parent
SAVED = DOCS / "measurements"
SCHEMA = "servotune.measurement/1"

# name -> (title, the bench's arguments). Small budgets: every figure is printed next to the
# baseline measured in the same run, so a small budget changes the spread, not the comparison.
BENCHES: dict[str, tuple[str, list[str]]] = {
    "float_paths": ("Per-sample loop: floats against numpy scalars", ["bench/float_paths.py", "--samples", "2000",
                                                                     "--repeats", "5"]),
    "simulate": ("Monte-Carlo simulation against python-control", ["bench/simulate.py"]),
    "identify": ("Identification against scipy's curve_fit", ["bench/identify.py"]),
    "runtime": ("Runtime: step time, pacing, backend cost", ["bench/runtime.py", "--quick"]),
    "design_nominal": ("Design: the staged search on the paper's model", ["bench/design_opt.py", "--sections",
                                                                         "nominal"]),
    "heldout_bound": ("Reachability: the margin NLP at two held-out plants' own targets",
                      ["bench/heldout_bound.py", "--plants", "0,1", "--starts", "3", "--candidates", "4000"]),
    "envelope": ("Operating envelope: the paper-only pipeline against the envelope pipeline", ["bench/envelope.py"]),
    "envelope_level": ("Operating envelope: how low the 27-grid level goes for a controller that holds it",
                       ["bench/envelope_level.py", "--levels", "6,5"]),
    "envelope_bound": ("Operating envelope: the LP bound on the 27-grid level for any set-point path",
                       ["bench/envelope_bound.py", "--gains", "8.26,16.7,0.0822", "--gains", "8.36,48.8,0.14",
                        "--bisect", "5"]),
    "envelope_path": ("Operating envelope: an LP-designed set-point path on the whole envelope",
                      ["bench/envelope_path.py"]),
    "motor_autotune": ("The physical motor: the autotune on 8 random motors, judged on the true speed",
                       ["bench/motor.py", "--seeds", "8", "--autotune", "8"]),
    "autotune_setpoints": ("Autotune at 50, 200, 400 and 800 RPM on the 8 corner plants",
                           ["bench/autotune.py", "--setpoints", "50,200,400,800"]),
    "motor": ("The physical motor: identification, staircase, ripple on 20 random motors", ["bench/motor.py"]),
    "follow_check": ("Rig safety: the follow check on floating tachos and fault-free runs",
                     ["bench/follow_check.py"]),
}


def _commit() -> str:
    proc = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=ROOT)
    return proc.stdout.strip() or "unknown"


def run_bench(name: str) -> dict:
    """Run one bench of :data:`BENCHES` from the repository root and save what it printed.

    Parameters
    ----------
    name : str
        A key of :data:`BENCHES`.

    Returns
    -------
    dict
        What was saved to ``docs/measurements/NAME.json``.
    """
    title, args = BENCHES[name]
    load_before = os.getloadavg()[0]
    start = time.perf_counter()
    proc = subprocess.run([sys.executable, *args], capture_output=True, text=True, cwd=ROOT)
    record = {
        "schema": SCHEMA,
        "name": name,
        "title": title,
        "command": "python " + shlex.join(args),
        "returncode": proc.returncode,
        "stdout": proc.stdout,
        "stderr_tail": proc.stderr[-2000:],
        "wall_s": round(time.perf_counter() - start, 1),
        "load_average_before": round(load_before, 2),
        "load_average_after": round(os.getloadavg()[0], 2),
        "cpus": os.cpu_count(),
        "date": datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC"),
        "commit": _commit(),
    }
    SAVED.mkdir(exist_ok=True)
    tmp = SAVED / f".{name}.json.tmp"
    tmp.write_text(json.dumps(record, indent=1, ensure_ascii=False) + "\n", encoding="utf-8")
    tmp.replace(SAVED / f"{name}.json")
    return record


def load_saved() -> list[dict]:
    """The saved records, in the order of :data:`BENCHES`, each checked for its schema."""
    out = []
    for name in BENCHES:
        path = SAVED / f"{name}.json"
        if not path.exists():
            continue
        record = json.loads(path.read_text(encoding="utf-8"))
        if record.get("schema") != SCHEMA or record.get("name") != name:
            raise ValueError(f"{path}: not a {SCHEMA} record of {name!r}")
        out.append(record)
    return out


def page(records: list[dict]) -> str:
    """The Markdown of the Measurements page."""
    lines = ["# Measurements", "",
             "Each section is one bench script's complete output, saved by",
             "`python docs/measurements.py --run` (`docs/measurements/*.json`) with the command, the",
             "machine's load, the date and the commit; nothing here is typed by hand. Every bench",
             "prints its figures against a baseline measured in the same run. Re-run the command",
             "shown to check a figure on your machine: times follow the machine and its load.",
             "Older measurements, with their commands, are on the [measurement history](history.md) page.",
             ""]
    missing = [n for n in BENCHES if n not in {r["name"] for r in records}]
    if missing:
        lines += [f"Not yet saved: {', '.join(missing)} (`python docs/measurements.py --run NAME`).", ""]
    for r in records:
        status = "" if r["returncode"] == 0 else f", **exit status {r['returncode']}**"
        lines += [f"## {r['title']}", "", "```bash", r["command"], "```", "",
                  f"Run {r['date']} at commit `{r['commit']}`: {r['wall_s']} s wall, load average "
                  f"{r['load_average_before']} → {r['load_average_after']} on {r['cpus']} CPUs{status}.", "",
                  "```text", r["stdout"].rstrip() or "(no output)", "```", ""]
    return "\n".join(lines)


def write_page(path: Path) -> None:
    """Write the page from the saved records (only if it changed, for incremental builds).

    Parameters
    ----------
    path : Path
        Where the page goes (``docs/measurements.md``, ignored by git).
    """
    text = page(load_saved())
    if not path.exists() or path.read_text(encoding="utf-8") != text:
        path.write_text(text, encoding="utf-8")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", nargs="*", metavar="NAME", default=None,
                    help=f"run these benches (default: all of {', '.join(BENCHES)}) and save their outputs")
    args = ap.parse_args()
    if args.run is not None:
        unknown = [n for n in args.run if n not in BENCHES]
        if unknown:
            print(f"error: unknown bench {', '.join(unknown)} (known: {', '.join(BENCHES)})", file=sys.stderr)
            return 2
        for name in args.run or list(BENCHES):
            r = run_bench(name)
            print(f"{name}: exit {r['returncode']} in {r['wall_s']} s")
    write_page(DOCS / "measurements.md")
    return 0


if __name__ == "__main__":
    sys.exit(main())
