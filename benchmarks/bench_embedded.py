"""Benchmark: lockstep throughput of the embedded harness, in simulated seconds per CPU second.

    python benchmarks/bench_embedded.py                 # n = 6, 5 s of case 1, default bus
    python benchmarks/bench_embedded.py --seconds 25    # the full case (1.05 M frames at n=6)
    python benchmarks/bench_embedded.py --harness both --carriages 6 8 16
    python benchmarks/bench_embedded.py --profile       # where the time of a cycle goes

`--harness timed` is the default bus of `hil run` (simcan, ideal, in virtual time);
`virtual` is python-can's virtual bus (the embedded harness of `--mode realtime`). Each
configuration runs with and without the diagnostic frames, writing the candump capture
to a temporary directory as `hil run` does, best of `--repeats`. Times are CPU time of
this process (time.process_time), which a second job on the machine disturbs less than
the wall clock; the run is single-threaded, so on a quiet machine the two agree.

Reported in docs/performance.md. Targets (issues 9 and 15): case 1 at n = 6 on the
default bus at least 5x real time with the diagnostic frames and 10x without. n > 12
uses α1 = 0.9 (2/dt - k)/(n + 1) instead of 120: with Table 2's α1 the 1 ms loop is
unstable for n = 16, since (α1 (n + a_0) + k) dt > 2 (docs/paper-notes.md).
"""

from __future__ import annotations

import argparse
import cProfile
import os
import platform
import pstats
import tempfile
import time
from pathlib import Path

from trains import train_scenario  # benchmarks/trains.py: the n-carriage scenario

from hil.harness.embedded import run_embedded
from hil.harness.timed import run_timed

HARNESSES = {"timed": run_timed, "virtual": run_embedded}


def measure(harness: str, n: int, seconds: float, diagnostics: bool, repeats: int,
            work: Path) -> tuple[float, int, int]:
    """Best CPU seconds of `repeats` runs, frames, cycles."""
    s = train_scenario(n, seconds)
    HARNESSES[harness](s.with_end(0.01), None, diagnostics=diagnostics)  # compile the codec
    best = float("inf")
    frames = 0
    for i in range(repeats):
        capture = work / f"{harness}-{n}-{int(diagnostics)}-{i}.log"
        t0 = time.process_time()
        run = HARNESSES[harness](s, capture, diagnostics=diagnostics)
        best = min(best, time.process_time() - t0)
        frames = run.stats.total
        if run.error:
            raise SystemExit(f"{harness} n={n}: {run.error}")
        capture.unlink()
    return best, frames, s.steps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=5.0, help="simulated seconds per run")
    parser.add_argument("--carriages", type=int, nargs="*", default=[6])
    parser.add_argument("--harness", choices=["timed", "virtual", "both"], default="timed")
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--profile", action="store_true")
    args = parser.parse_args()
    print(f"machine: {platform.machine()}, {os.cpu_count()} CPUs, "
          f"{platform.python_implementation()} {platform.python_version()}, "
          f"load average {os.getloadavg()[0]:.2f}")
    harnesses = ["timed", "virtual"] if args.harness == "both" else [args.harness]
    if args.profile:
        s = train_scenario(6, min(args.seconds, 2.0))
        prof = cProfile.Profile()
        prof.enable()
        HARNESSES[harnesses[0]](s, None)
        prof.disable()
        pstats.Stats(prof).sort_stats("tottime").print_stats(25)
        return
    with tempfile.TemporaryDirectory() as tmp:
        for harness in harnesses:
            for n in args.carriages:
                for diagnostics in (True, False):
                    cpu, frames, cycles = measure(harness, n, args.seconds, diagnostics,
                                                  args.repeats, Path(tmp))
                    print(f"{harness:7s} n = {n:2d} {'diag   ' if diagnostics else 'no diag'}: "
                          f"{args.seconds:g} s simulated in {cpu:.2f} s CPU = "
                          f"{args.seconds / cpu:.2f}x real time; {frames / cycles:.0f} frames "
                          f"per cycle, {cpu / cycles * 1e6:.0f} µs per cycle, "
                          f"{frames / cpu / 1e3:.1f} k frames/s", flush=True)
    print(f"load average after: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
