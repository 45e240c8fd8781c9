"""Benchmark: cost of one control cycle against the train length n, per harness, and a plot.

    python benchmarks/bench_scaling.py                       # n = 2..64, writes the plot
    python benchmarks/bench_scaling.py --carriages 4 8 16 --plot /tmp/scaling.png

For each n and harness it runs case 1 (n > 12 with α1 at 90 % of the discrete-time
bound, docs/paper-notes.md) for a short
and a long stretch and takes the difference of CPU time over the difference of cycles:
the steady-state cost of a cycle, without the start-up (building n ECUs, their streams,
the codec) that a run pays once. Harnesses: the bus-free reference, and the default bus
of `hil run` (simcan ideal in virtual time, every node in this process), with and without
the diagnostic frames.

The embedded run must grow at most as n²: every ECU receives every other's state frame
(the complete velocity graph), n (n - 1) receptions per cycle. The script prints the
slope of log(cost) against log(n) over the upper half of the n's, and draws cost per
cycle against n on log-log axes with n and n² guides. Reported in docs/performance.md.
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import time
from pathlib import Path

from trains import train_scenario  # benchmarks/trains.py: the n-carriage scenario

from hil.harness.reference import run_reference
from hil.harness.timed import run_timed

DEFAULT_PLOT = Path(__file__).resolve().parents[1] / "docs" / "figures" / "cycle-cost-vs-n.png"


def cpu_of(run, scenario) -> float:
    t0 = time.process_time()
    out = run(scenario)
    cpu = time.process_time() - t0
    error = getattr(out, "error", None)
    if error:
        raise SystemExit(f"n = {scenario.n}: {error}")
    return cpu


RUNS = {
    "reference": lambda s: run_reference(s),
    "embedded (simcan), diag": lambda s: run_timed(s, None),
    "embedded (simcan), no diag": lambda s: run_timed(s, None, diagnostics=False),
}


def cycle_cost(kind: str, n: int, short: int, long: int, repeats: int) -> float:
    """Steady-state CPU seconds per cycle: best of `repeats` (long - short) differences."""
    run = RUNS[kind]
    a, b = train_scenario(n, short * 1e-3), train_scenario(n, long * 1e-3)
    cpu_of(run, a)  # warm-up: this n's codec is compiled once per process
    best = float("inf")
    for _ in range(repeats):
        best = min(best, (cpu_of(run, b) - cpu_of(run, a)) / (b.steps - a.steps))
    return best


def slope(ns: list[int], costs: list[float]) -> float:
    """Least-squares slope of log(cost) on log(n)."""
    xs, ys = [math.log(n) for n in ns], [math.log(c) for c in costs]
    mx, my = sum(xs) / len(xs), sum(ys) / len(ys)
    return (sum((x - mx) * (y - my) for x, y in zip(xs, ys, strict=True))
            / sum((x - mx) ** 2 for x in xs))


def plot(results: dict[str, dict[int, float]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    fig, ax = plt.subplots(figsize=(7, 4.5))
    for kind, costs in results.items():
        ns = sorted(costs)
        ax.loglog(ns, [costs[n] * 1e3 for n in ns], "o-", label=kind)
    ns = sorted(next(iter(results.values())))
    embedded = results.get("embedded (simcan), diag")
    if embedded:
        n0 = ns[len(ns) // 2]
        c0 = embedded[n0] * 1e3
        ax.loglog(ns, [c0 * (n / n0) ** 2 for n in ns], "k--", lw=0.8, label="∝ n² (guide)")
        ax.loglog(ns, [c0 * (n / n0) for n in ns], "k:", lw=0.8, label="∝ n (guide)")
    ax.axhline(1.0, color="grey", lw=0.8)
    ax.text(ns[-1], 1.08, "real time (1 ms per cycle)", color="grey", fontsize=8,
            ha="right")
    ax.set_xticks(ns, [str(n) for n in ns])
    ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
    ax.set_xlabel("carriages n")
    ax.set_ylabel("CPU per control cycle (ms)")
    ax.set_title("Cost of one 1 ms cycle of case 1 against train length")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--carriages", type=int, nargs="*",
                        default=[2, 4, 6, 8, 12, 16, 24, 32, 48, 64])
    parser.add_argument("--cycles", type=int, nargs=2, default=[30, 230],
                        metavar=("SHORT", "LONG"), help="cycles of the two runs")
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--plot", type=Path, default=DEFAULT_PLOT)
    parser.add_argument("--no-plot", action="store_true")
    args = parser.parse_args()
    short, long = args.cycles
    if not 0 < short < long:
        parser.error("--cycles needs 0 < SHORT < LONG")
    print(f"machine: {platform.machine()}, {os.cpu_count()} CPUs, python "
          f"{platform.python_version()}, load average {os.getloadavg()[0]:.2f}")
    results: dict[str, dict[int, float]] = {kind: {} for kind in RUNS}
    for n in args.carriages:
        line = [f"n = {n:2d}:"]
        for kind in RUNS:
            cost = cycle_cost(kind, n, short, long, args.repeats)
            results[kind][n] = cost
            line.append(f"{kind} {cost * 1e6:8.0f} µs ({1e-3 / cost:6.2f}x real time)")
        print("  ".join(line), flush=True)
    upper = sorted(args.carriages)[len(args.carriages) // 2:]
    if len(upper) >= 2:
        for kind, costs in results.items():
            print(f"slope of log(cost) on log(n), n = {upper[0]}..{upper[-1]}: {kind} "
                  f"{slope(upper, [costs[n] for n in upper]):.2f}")
    if not args.no_plot:
        plot(results, args.plot)
        print(f"plot: {args.plot}")
    print(f"load average after: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
