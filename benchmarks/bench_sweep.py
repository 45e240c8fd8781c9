"""Benchmark: the stability-map sweep on 1 worker, on the local pool and on Dask.

    python benchmarks/bench_sweep.py                 # 400 points (20 x 20), 1 and 2 workers,
                                                     # Dask LocalCluster of 2 processes
    python benchmarks/bench_sweep.py --grid 6 --no-dask    # a quick check

Reported in docs/performance.md ("Sweeps"). Targets: 2 local workers at least 1.7x faster
than 1; the time per point on Dask within 20 % of the local pool's. Figures are off: this
times the points, the point log and the table. Rounds run the configurations in turn and
the best of each is kept (the machine is shared; the best is the least disturbed). Every
run writes a fresh directory, and the tables are compared byte for byte.

It also measures what this machine gives two processes at all (`--no-ceiling` skips it):
the same points split in two halves, each run by a forked process on its own, with no
pool, no results sent back and no table. Its ratio to one worker estimates the most a
2-worker sweep can reach here (an estimate: its halves are fixed, where the pool's
batches even out, so the pool can come out a little above it); on the project's VM two
busy processes do not both run at full speed, so it is below 2.
"""

from __future__ import annotations

import argparse
import contextlib
import multiprocessing as mp
import os
import platform
import sys
import tempfile
import time
from importlib import resources
from pathlib import Path

from hil.sweep import run_sweep
from hil.sweep.points import plan, run_batch
from hil.sweep.spec import load_sweep_text


def stability_map(grid: int):
    text = (resources.files("hil.sweep") / "builtin" / "stability-map.toml").read_text(
        encoding="utf-8").replace("num = 20", f"num = {grid}")
    return load_sweep_text(text, "stability-map.toml")


def once(sweep, out: Path, **kwargs) -> tuple[float, bytes, dict]:
    t0 = time.perf_counter()
    result = run_sweep(sweep, out, figures=False, progress=False, **kwargs)
    return time.perf_counter() - t0, (out / "results.csv").read_bytes(), result.counts


def _half(sweep, points, start: int) -> None:
    run_batch(sweep, points[start::2])


def ceiling(sweep) -> float:
    """Wall time of the points split over two forked processes that share nothing."""
    points = plan(sweep)
    context = mp.get_context("fork")
    t0 = time.perf_counter()
    procs = [context.Process(target=_half, args=(sweep, points, i)) for i in (0, 1)]
    for p in procs:
        p.start()
    try:
        for p in procs:
            p.join(600)
            if p.exitcode != 0:
                raise SystemExit(f"a ceiling process failed or hung (exit code {p.exitcode})")
    finally:
        for p in procs:
            if p.is_alive():
                p.kill()
    return time.perf_counter() - t0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--grid", type=int, default=20, help="points per axis (default 20)")
    parser.add_argument("--no-dask", action="store_true", help="skip the Dask cluster")
    parser.add_argument("--no-ceiling", action="store_true",
                        help="skip the two-process ceiling of this machine")
    parser.add_argument("--repeats", type=int, default=3,
                        help="rounds; each round runs every configuration once, in turn, so "
                             "that a load from elsewhere hits them alike (default 3)")
    args = parser.parse_args()
    sweep = stability_map(args.grid)
    points = len(plan(sweep))
    print(f"machine: {platform.machine()}, {os.cpu_count()} CPUs, python "
          f"{platform.python_version()}, load average {os.getloadavg()[0]:.2f}")
    print(f"sweep: stability map, {points} reference points, run.end = 0.4 s, "
          f"best of {args.repeats} rounds")
    configs: dict[str, dict] = {"1 worker (in-process)": {"workers": 1},
                                "local pool, 2 workers": {"workers": 2}}
    with tempfile.TemporaryDirectory() as tmp, contextlib.ExitStack() as stack:
        root = Path(tmp)
        if not args.no_dask:
            from distributed import LocalCluster

            src = str(Path(__file__).resolve().parents[1] / "src")
            os.environ["PYTHONPATH"] = os.pathsep.join(
                [src, *filter(None, [os.environ.get("PYTHONPATH")])])
            cluster = stack.enter_context(LocalCluster(
                n_workers=2, processes=True, threads_per_worker=1, host="127.0.0.1",
                dashboard_address=None))
            # warm the workers first (they import the project once, as on a long-lived
            # cluster); the pool's forked workers start warm
            run_sweep(stability_map(2), root / "warm", figures=False, progress=False,
                      scheduler=cluster.scheduler_address)
            configs["Dask LocalCluster, 2 procs"] = {"scheduler": cluster.scheduler_address}
        best: dict[str, float] = {}
        tables: dict[str, bytes] = {}
        counts: dict = {}
        run_batch(sweep, plan(sweep)[:4])  # this process warm, as the pool's forks are
        for r in range(args.repeats):
            for label, kwargs in configs.items():
                wall, table, counts = once(sweep, root / f"{r}-{len(best)}-{label[:5]}",
                                           **kwargs)
                best[label] = min(best.get(label, wall), wall)
                tables[label] = table
            if not args.no_ceiling:
                best["2 bare processes (ceiling)"] = min(
                    best.get("2 bare processes (ceiling)", float("inf")), ceiling(sweep))
        for label, wall in best.items():
            print(f"{label:<28} {points} points in {wall:6.2f} s wall: "
                  f"{wall / points * 1e3:6.2f} ms per point")
        print(f"({counts['ok']} ok, {counts['unstable']} unstable, {counts['failed']} failed)")
        assert len(set(tables.values())) == 1, "the tables differ between configurations"
        print("tables: identical bytes in every configuration")
        one, two = best["1 worker (in-process)"], best["local pool, 2 workers"]
        print(f"speed-up 2 workers vs 1: {one / two:.2f}x")
        if "2 bare processes (ceiling)" in best:
            bare = best["2 bare processes (ceiling)"]
            print(f"this machine's ceiling for 2 processes: {one / bare:.2f}x; the pool "
                  f"reaches {bare / two * 100:.0f} % of it")
        if "Dask LocalCluster, 2 procs" in best:
            dask = best["Dask LocalCluster, 2 procs"]
            print(f"time per point, Dask vs local pool: {dask / two:.2f}x "
                  f"({(dask / two - 1) * 100:+.0f} %)")
    print(f"load average after: {os.getloadavg()[0]:.2f}", file=sys.stderr)


if __name__ == "__main__":
    main()
