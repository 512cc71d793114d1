"""Runtime benchmarks: controller step time against simple-pid, loop timing, backend cost, learning.

Run from the repository root::

    python3 bench/runtime.py            # everything
    python3 bench/runtime.py --quick    # shorter loops
    python3 bench/runtime.py --fifo     # the paced loops under SCHED_FIFO (Linux, needs the right)

1. Step time of one controller call [µs] for ``servotune.kernel.pid.PidController``,
   ``servotune.kernel.pidnn.PidnnController`` and ``servotune.runtime.controllers.LearningPidnn`` (learning on), each
   timed call by call in closed loop with the simulated plant, and ``simple_pid.PID.__call__``
   timed the same way in the same run; ratios are against simple-pid. Target: PIDNN with
   learning <= 30 µs per step.
2. Paced loop timing, p50 / p99 / max lateness of the step after its sample instant, late
   cycles and missed samples: the sim backend with software pacing at 100 Hz and 1 kHz, and
   the DAQ backend in hardware timing (AI sample clock) on the fake card of
   ``tests/runtime/fake_daqmx.py`` under the real ``nidaqmx`` package, at 100 Hz in real time
   (its lateness is the wake-up latency of this PC after the fake's clock edge, not a real
   card's). Target: p99 lateness <= 0.5 ms at 100 Hz on an idle machine. The load of the
   machine is printed with the result, because it decides the numbers.
3. Per-cycle cost [µs] of the backend's ``read_y`` and ``write_u``: the sim backend, and the DAQ
   backend through the real ``nidaqmx`` package (stream reader/writer, error handling, the
   watchdog reset) on the fake card on virtual time, with the share spent inside the fake
   library layer (which the real C driver replaces) shown apart; beside simple-pid's step.
4. Online learning on a mismatched plant (K +20 %, L +30 %): IAE of each repeated 0 → 200 RPM
   step, learning against frozen weights.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np
from repo_files import load

from servotune.kernel.model import PAPER_MODEL, FopdtModel
from servotune.kernel.pid import PidController
from servotune.kernel.pidnn import PidnnController
from servotune.runtime.backends import SimBackend
from servotune.runtime.controllers import LearningPidnn, LearningSettings
from servotune.runtime.loop import LoopSettings, RealtimePriority, run
from servotune.runtime.safety import SafetyLimits

KUHN = (1.0571, 3.3719, 0.083853)
TS = 0.01
MISMATCHED = FopdtModel(PAPER_MODEL.gain * 1.2, PAPER_MODEL.time_constant_s, PAPER_MODEL.dead_time_s * 1.3)

FAKE = "tests/runtime/fake_daqmx.py"  # the fake NI card of the tests, loaded by its path


def _reference(n: int) -> np.ndarray:
    # Repeated 0 → 200 RPM → 0 steps every 2 s: the error keeps the learner busy.
    return np.where((np.arange(n) // 200) % 2 == 0, 1.0, 0.0)


def time_controller(step, state, n: int, model: FopdtModel = MISMATCHED) -> np.ndarray:
    """Per-call time [µs] of ``step(state, r, y)`` in closed loop with the exact plant."""
    plant = SimBackend(model, TS)
    ref = _reference(n)
    out = np.empty(n)
    perf = time.perf_counter_ns
    for k in range(n):
        y = plant.read_y()
        t0 = perf()
        u, state = step(state, ref[k], y)
        out[k] = perf() - t0
        plant.write_u(min(max(u, -10.0), 10.0))
    return out / 1e3


def time_simple_pid(n: int) -> np.ndarray:
    from simple_pid import PID

    pid = PID(KUHN[0], KUHN[1], KUHN[2], setpoint=0.0, sample_time=None, output_limits=(-10.0, 10.0))
    plant = SimBackend(MISMATCHED, TS)
    ref = _reference(n)
    out = np.empty(n)
    perf = time.perf_counter_ns
    for k in range(n):
        y = plant.read_y()
        pid.setpoint = ref[k]
        t0 = perf()
        u = pid(y, dt=TS)
        out[k] = perf() - t0
        plant.write_u(u)
    return out / 1e3


def _stats(x: np.ndarray) -> str:
    p50, p99 = np.percentile(x, [50, 99])
    return f"mean {x.mean():7.2f}  p50 {p50:7.2f}  p99 {p99:7.2f}  max {x.max():8.1f}"


def bench_steps(n: int) -> float:
    print(f"\n1. controller step time [µs], {n} calls each, closed loop on the exact plant")
    simple = time_simple_pid(n)
    pid = PidController(*KUHN, sample_time_s=TS)
    net = PidnnController.from_pid(*KUHN)
    learner = LearningPidnn(net, LearningSettings(rate=0.5))
    rows = [("simple_pid.PID (baseline)", simple),
            ("servotune.kernel.pid PidController", time_controller(pid.step, pid.initial_state(), n)),
            ("servotune.kernel.pidnn PidnnController", time_controller(net.step, net.initial_state(), n)),
            ("runtime LearningPidnn (learning)", time_controller(learner.step, learner.initial_state(), n))]
    base = np.median(simple)
    for name, x in rows:
        print(f"   {name:34s} {_stats(x)}   ×{np.median(x) / base:5.1f} simple-pid (median)")
    learn = rows[-1][1]
    verdict = "met" if learn.mean() <= 30.0 else "NOT met"
    print(f"   target PIDNN with learning <= 30 µs per step: mean {learn.mean():.1f} µs, "
          f"p99 {np.percentile(learn, 99):.1f} µs -> {verdict} (on the mean)")
    return float(base)


def _loop_line(label: str, result, ts: float) -> float:
    rows = result.control_rows()
    late = result.lateness_ms[rows]
    comp = result.compute_ms[rows]
    p50, p99 = np.percentile(late, [50, 99])
    print(f"   {label}: {result.n_cycles} cycles, lateness p50 {p50:.3f} ms  p99 {p99:.3f} ms  "
          f"max {late.max():.3f} ms; "
          f"late cycles {result.late_cycles}, missed samples {result.missed_samples}; "
          f"compute p99 {np.percentile(comp, 99):.3f} ms")
    return float(p99)


def bench_loop(rate_hz: float, seconds: float) -> float:
    ts = 1.0 / rate_hz
    n = int(round(seconds * rate_hz))
    net = PidnnController.from_pid(*KUHN, sample_time_s=ts)
    result = run(net, SimBackend(PAPER_MODEL, ts), np.ones(n), LoopSettings(ts, realtime=True),
                 SafetyLimits(max_consecutive_late=None))
    return _loop_line(f"sim, software pacing, {rate_hz:6.0f} Hz", result, ts)


def _fake_card(clock, **options):
    """The real nidaqmx package routed to the fake card (tests/runtime/fake_daqmx.py)."""
    import nidaqmx.utils

    FakeCard, FakeInterpreter = load(FAKE).FakeCard, load(FAKE).FakeInterpreter

    card = FakeCard(clock=clock, **options)
    interp = FakeInterpreter(card)
    nidaqmx.utils._select_interpreter = lambda grpc_options=None, interpreter=None: interpreter or interp
    return card, interp


def bench_card_loop(seconds: float) -> float:
    from servotune.runtime.daq_backend import DaqBackend, DaqConfig
    RealClock = load(FAKE).RealClock

    n = int(round(seconds / TS))
    _fake_card(RealClock(), noise_lsb=1)
    net = PidnnController.from_pid(*KUHN)
    result = run(net, DaqBackend(DaqConfig()), np.ones(n), LoopSettings(TS, realtime=True),
                 SafetyLimits(max_consecutive_late=None))
    return _loop_line("fake card, hardware timing,  100 Hz", result, TS)


class _Timed:
    """A backend whose read_y / write_u are timed call by call [µs]."""

    def __init__(self, inner):
        self.inner, self.reads, self.writes = inner, [], []
        for name in ("name", "hardware_timed", "output_range_v", "clock"):  # the static ones; the rest via getattr
            if hasattr(inner, name):
                setattr(self, name, getattr(inner, name))

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def open(self):
        self.inner.open()

    def close(self):
        self.inner.close()

    def read_y(self):
        t0 = time.perf_counter_ns()
        y = self.inner.read_y()
        self.reads.append(time.perf_counter_ns() - t0)
        return y

    def write_u(self, u):
        t0 = time.perf_counter_ns()
        self.inner.write_u(u)
        self.writes.append(time.perf_counter_ns() - t0)


def _layer_share(interp, name):
    """Time spent inside the fake interpreter's ``name`` [µs per call], measured by wrapping it."""
    inner = getattr(interp, name)
    spent = []

    def timed(*args, **kwargs):
        t0 = time.perf_counter_ns()
        try:
            return inner(*args, **kwargs)
        finally:
            spent.append(time.perf_counter_ns() - t0)

    setattr(interp, name, timed)
    return spent


def bench_backend_cost(n: int, simple_p50_us: float) -> None:
    from servotune.runtime.daq_backend import DaqBackend, DaqConfig
    VirtualClock = load(FAKE).VirtualClock

    print(f"\n3. per-cycle cost of the backend's read_y and write_u [µs], {n} cycles, beside simple-pid's step "
          f"(p50 {simple_p50_us:.2f} µs)")
    net = PidnnController.from_pid(*KUHN)
    sim = _Timed(SimBackend(PAPER_MODEL, TS))
    run(net, sim, np.ones(n), LoopSettings(TS))
    rows = [("sim backend", sim.reads, sim.writes, None, None)]
    for pacing in ("hardware", "software"):
        # Virtual time: the hardware-timed read's wait for the clock edge costs nothing here, so
        # what is timed is the work of the call itself.
        clock = VirtualClock()
        _, interp = _fake_card(clock)
        in_read = _layer_share(interp, "read_analog_scalar_f64")
        in_write = _layer_share(interp, "write_analog_scalar_f64")
        in_reset = _layer_share(interp, "control_watchdog_task")  # the watchdog reset of each write
        backend = _Timed(DaqBackend(DaqConfig(pacing=pacing), clock=clock))
        run(net, backend, np.ones(n), LoopSettings(TS, realtime=True), SafetyLimits(max_consecutive_late=None),
            clock=clock)
        rows.append((f"daq backend, {pacing} pacing (nidaqmx + fake card)", backend.reads, backend.writes,
                     in_read, (in_write, in_reset)))
    for label, reads, writes, in_read, in_write in rows:
        r, w = np.array(reads) / 1e3, np.array(writes) / 1e3
        line = (f"   {label:48s} read p50 {np.median(r):7.2f} p99 {np.percentile(r, 99):7.2f}   "
                f"write p50 {np.median(w):7.2f} p99 {np.percentile(w, 99):7.2f}")
        if in_read is not None:
            fr = np.median(np.array(in_read)) / 1e3
            fw = sum(np.median(np.array(x)) / 1e3 for x in in_write if x)
            line += (f"   (inside the fake library layer: read {fr:.2f}, write {fw:.2f}; the rest, "
                     f"{np.median(r) - fr:.2f} + {np.median(w) - fw:.2f}, is nidaqmx + backend; "
                     f"×{(np.median(r) - fr + np.median(w) - fw) / simple_p50_us:.0f} simple-pid)")
        print(line)
    print("   (a daq write includes the watchdog reset, a second library call; both are in the fake layer's share)")


def bench_learning() -> None:
    print("\n4. learning vs frozen weights on a mismatched plant (K +20 %, L +30 %), 6 repeated 0 → 200 RPM steps")
    net = PidnnController.from_pid(*KUHN)
    hold = 300
    reference = np.concatenate([np.full(hold, 1.0 if i % 2 == 0 else 0.0) for i in range(6)])
    frozen = run(net, SimBackend(MISMATCHED, TS), reference, LoopSettings(TS))
    cases = [("rate 0.02 (default), guarded", LearningSettings()),
             ("rate 0.5, guarded", LearningSettings(rate=0.5)),
             ("rate 2.0, guarded", LearningSettings(rate=2.0)),
             ("rate 2.0, no relative guard", LearningSettings(rate=2.0, loss_growth=None))]
    for label, settings in cases:
        learner = LearningPidnn(net, settings)
        learning = run(learner, SimBackend(MISMATCHED, TS), reference, LoopSettings(TS))
        print(f"   {label}:")
        print("      step   IAE frozen [V·s]   IAE learning [V·s]   change")
        for i in range(6):
            sl = slice(i * hold, (i + 1) * hold)
            a = float(np.sum(np.abs(frozen.r_v[sl] - frozen.y_v[sl]))) * TS
            b = float(np.sum(np.abs(learning.r_v[sl] - learning.y_v[sl]))) * TS
            print(f"      {i + 1}      {a:10.4f}          {b:10.4f}       {100 * (b - a) / a:+6.1f} %")
        lo, hi = learner.weight_bounds
        w = np.array(learning.final_state.weights)
        print(f"      updates {learning.final_state.updates}, fall-backs {learning.final_state.fallbacks}, "
              f"weights within bounds: {bool(np.all((w >= lo) & (w <= hi)))}, "
              f"max |w − w0| / half-width at the end: "
              f"{np.max(np.abs(w - learner.initial_weights) / ((hi - lo) / 2)):.2f}")
        for t, message in learning.events:
            print(f"      event at {t:.2f} s: {message}")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="shorter loops")
    parser.add_argument("--fifo", action="store_true",
                        help="run the paced loops with real-time priority (SCHED_FIFO 10), as on a rig")
    args = parser.parse_args()
    print(f"python {sys.version.split()[0]}, {os.cpu_count()} CPUs, load average {os.getloadavg()}")
    simple_p50 = bench_steps(5000 if args.quick else 20000)
    print("\n2. paced loops (lateness of each step after its sample instant)")
    with RealtimePriority(10 if args.fifo else 0) as priority:
        print(f"   {priority.note}")
        p99 = bench_loop(100.0, 3.0 if args.quick else 10.0)
        bench_loop(1000.0, 2.0 if args.quick else 5.0)
        bench_card_loop(3.0 if args.quick else 10.0)
    verdict = "met" if p99 <= 0.5 else "NOT met"
    print(f"   target p99 lateness <= 0.5 ms at 100 Hz, sim software pacing (idle machine): {p99:.3f} ms -> {verdict}; "
          f"load average now {os.getloadavg()[0]:.2f}")
    bench_backend_cost(2000 if args.quick else 10000, simple_p50)
    bench_learning()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
