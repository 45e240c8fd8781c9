"""Benchmark: the bus-free reference run and one controller step.

    python benchmarks/bench_reference.py                  # case 1: n = 6 (25 s), n = 64 (5 s)
    python benchmarks/bench_reference.py --carriages 6    # n = 6 only
    python benchmarks/bench_reference.py --end 5          # 5 simulated seconds each

Each run twice: with the compiled loop (`hil.harness._fastref`, the default where it is
built) and with the pure-Python loop (RAILBRAKE_PURE_PYTHON=1), which give the same trace.
Reported in docs/performance.md. Targets (issue 15): the 25 s reference of case 1 (n = 6,
dt = 1 ms) in at most 1 s; n = 64 at least 3x real time; one controller step well under
50 µs. Times are process time (the CPU this process used: what the code costs, less
sensitive than wall time to the other jobs on a shared machine), best of --repeats.
For n > 12, α1 is cut to 0.9 (2/dt - k)/(n + 1): Table 2's α1 = 120 diverges at 1 ms
for n = 16 already, since (α1 (n + a_0) + k) dt > 2 (docs/paper-notes.md), and α1 = 45
still does at n = 64.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time

from trains import train_scenario  # benchmarks/trains.py: the n-carriage scenario

from hil.harness.reference import PURE_PYTHON_ENV, reference_loop, run_reference
from hil.scenario import load_scenario


def bench_controller_step(repeats: int = 20000) -> float:
    """µs (process time) per `ConsensusBrakeController.step` of carriage 2 of case 1."""
    scenario = load_scenario("case1")
    ctrl = scenario.build_controller(1)
    vs = dict(enumerate(scenario.v0))
    xs = dict(enumerate(scenario.x0))
    t0 = time.process_time()
    for k in range(repeats):
        ctrl.step(k * 1e-3, xs[1], vs[1], vs, xs)
    return (time.process_time() - t0) / repeats * 1e6


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--case", default="case1")
    parser.add_argument("--carriages", type=int, nargs="*", default=[6, 64])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--end", type=float, default=None,
                        help="simulated seconds (default: the case's 25 s at n = 6, 5 s "
                             "for longer trains)")
    args = parser.parse_args()
    print(f"machine: {platform.machine()}, {os.cpu_count()} cpus, "
          f"{platform.python_implementation()} {platform.python_version()}, load "
          f"{' '.join(f'{a:.2f}' for a in os.getloadavg())}")
    step_us = min(bench_controller_step() for _ in range(3))
    print(f"controller step (carriage 2 of 6): {step_us:.2f} µs")
    loops = [("C loop (hil.harness._fastref)", False), ("pure Python", True)]
    if reference_loop(load_scenario("case1")) != "compiled":
        print("the compiled loop is not built or not used here: pure Python only")
        loops = loops[1:]
    for label, pure in loops:
        if pure:
            os.environ[PURE_PYTHON_ENV] = "1"
        for n in args.carriages:
            scenario = train_scenario(n, args.end or (None if n <= 12 else 5.0), args.case)
            run_reference(scenario.with_end(0.01))  # the first run pays for imports, setup
            cpu, wall = [], []
            for _ in range(args.repeats):
                t0, w0 = time.process_time(), time.perf_counter()
                run_reference(scenario)
                cpu.append(time.process_time() - t0)
                wall.append(time.perf_counter() - w0)
            sim = scenario.end
            print(f"reference {args.case}, {label}: n = {n}, dt = {scenario.dt * 1e3:g} ms, "
                  f"{sim:g} s simulated: best {min(cpu):.3f} s, median "
                  f"{statistics.median(cpu):.3f} s process time ({sim / min(cpu):.1f}x real "
                  f"time); best wall {min(wall):.3f} s")
    os.environ.pop(PURE_PYTHON_ENV, None)


if __name__ == "__main__":
    main()
