"""Speed of `hil analyze` on a capture of at least 1 M frames.

Run: ``python benchmarks/bench_analyze.py [--capture FILE] [--work DIR] [--repeat N]
[--wall-clock]``.
Without ``--capture`` it first makes one: ``hil run case1 --out DIR --no-figures``, the
whole 25 s of case 1 over the embedded bus, 1 050 090 frames (one to two minutes). It
then times the command as a user runs it (a fresh interpreter, wall clock, with and
without figures; the best of N runs, with the process time of that run and the load
average before it: on a shared machine the wall clock is noisy) and, in this process,
each stage, and prints frames per second. The stages in parentheses are the slower
ways the analysis keeps for reference (the line-by-line reader, python-can's LogReader,
the per-frame decoding pass through `bus.codec.Codec`).
"""

from __future__ import annotations

import argparse
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _cpu() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def _hil(*args: str) -> float:
    """Wall time of one `hil` command in a fresh interpreter."""
    return _hil_timed(*args)[0]


def _hil_timed(*args: str) -> tuple[float, float]:
    """(wall time, process time: user + system) of one `hil` command in a fresh
    interpreter."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    subprocess.run([sys.executable, "-m", "hil.cli", *args], check=True, cwd=REPO,
                   stdout=subprocess.DEVNULL)
    wall = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def stages(capture: Path, out: Path) -> list[tuple[str, float]]:
    """Time each stage of the analysis in this process."""
    import numpy as np

    from bus.codec import Codec
    from hil.analysis import busstats
    from hil.analysis.bulk import decode_frames_bulk
    from hil.analysis.output import format_report, write_figures
    from hil.analysis.pipeline import analyze, write_outputs
    from hil.analysis.reader import _read_log, read_capture
    from hil.analysis.rebuild import build_trace, decode_frames
    from hil.results.drawing import usable_cores

    times = []
    t = time.perf_counter()
    frames = read_capture(capture)
    times.append(("read (candump -L, numpy)", time.perf_counter() - t))
    if capture.suffix == ".log":
        t = time.perf_counter()
        _read_log(capture, None, vectorised=False)
        times.append(("(read line by line instead)", time.perf_counter() - t))
    t = time.perf_counter()
    read_capture(capture, fast=False)
    times.append(("(read with can.LogReader instead)", time.perf_counter() - t))
    codec = Codec.for_carriages(6)
    t = time.perf_counter()
    decoded = decode_frames_bulk(frames, codec, 6)
    times.append(("decode + E2E (numpy, hil.analysis.bulk)", time.perf_counter() - t))
    t = time.perf_counter()
    decode_frames(frames, codec, 6)
    times.append(("(decode + E2E with Codec.decode per frame)", time.perf_counter() - t))
    t = time.perf_counter()
    build_trace(decoded, 6, dt=0.001, dt_source="benchmark")
    times.append(("rebuild the trace", time.perf_counter() - t))
    t = time.perf_counter()
    busstats.frame_bits(frames)
    times.append(("frame lengths, worst case and exact", time.perf_counter() - t))
    t = time.perf_counter()
    analysis = analyze(capture)
    times.append(("whole analysis (all of the above + stats)", time.perf_counter() - t))
    t = time.perf_counter()
    format_report(analysis)
    write_outputs(analysis, out, figures=False)
    times.append(("table, analysis.json, metrics.json, trace.csv", time.perf_counter() - t))
    t = time.perf_counter()
    write_figures(analysis, out, workers=1)
    times.append(("figures (8 PNGs), one process", time.perf_counter() - t))
    t = time.perf_counter()
    write_figures(analysis, out)
    times.append((f"figures, {usable_cores()} processes (draw_figures)",
                  time.perf_counter() - t))
    del np
    return times


def with_wall_clock_jitter(capture: Path, out: Path, seed: int = 2) -> Path:
    """`capture` as a capture on a real bus would stamp it: each cycle (1 ms of its time
    base) starts 0-60 µs late, its frames follow 4.5 µs apart plus 0-2 µs, the stamps
    stay increasing and start at a wall-clock epoch. A virtual-time capture's jitter is
    all 0 and its histograms one bar each; this one's are spread, as `--mode realtime`'s
    or a vcan capture's, and cost the jitter figure more."""
    import random

    rng = random.Random(seed)
    base, last_cycle, start, pos, previous = 1766370000.0, None, 0.0, 0, 0.0
    with open(capture, encoding="ascii") as src, open(out, "w", encoding="ascii") as dst:
        for line in src:
            stamp, rest = line.split(")", 1)
            t = float(stamp[1:])
            cycle = int(t * 1000 + 1e-9)
            if cycle != last_cycle:
                last_cycle, start, pos = cycle, base + t + rng.uniform(0, 60e-6), 0
            pos += 1
            previous = max(start + pos * 4.5e-6 + rng.uniform(0, 2e-6), previous + 1e-6)
            dst.write(f"({previous:.6f}){rest}")
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--capture", type=Path, help="capture to analyse (default: make one)")
    parser.add_argument("--work", type=Path, help="directory for the run and the outputs")
    parser.add_argument("--repeat", type=int, default=3,
                        help="runs of each command, the best reported (default 3)")
    parser.add_argument("--wall-clock", action="store_true",
                        help="analyse the capture restamped with wall-clock jitter "
                             "(with_wall_clock_jitter) instead of its own stamps")
    args = parser.parse_args()
    work = args.work or Path(tempfile.mkdtemp(prefix="bench-analyze-"))
    capture = args.capture
    if capture is None:
        run_dir = work / "case1"
        capture = run_dir / "capture.log"
        if not capture.exists():
            print(f"making the capture: hil run case1 --out {run_dir} --no-figures",
                  file=sys.stderr)
            seconds = _hil("run", "case1", "--out", str(run_dir), "--no-figures")
            print(f"  took {seconds:.1f} s", file=sys.stderr)
    if args.wall_clock:
        capture = with_wall_clock_jitter(capture, work / "wall-clock.log")
    with open(capture, "rb") as fh:
        frames = sum(1 for _ in fh)
    print(f"machine: {_cpu()}, {os.cpu_count()} cores, Python {platform.python_version()}, "
          f"{platform.system()} {platform.release()}")
    print(f"capture: {capture} ({frames} frames, {capture.stat().st_size / 1e6:.0f} MB)")
    out = work / "analysis"
    for label, extra in (("with figures", []), ("--no-figures", ["--no-figures"])):
        runs = []
        for _ in range(max(args.repeat, 1)):
            load = os.getloadavg()[0]
            runs.append((*_hil_timed("analyze", str(capture), "--out", str(out), "-q",
                                     *extra), load))
        wall, cpu, load = min(runs)
        print(f"hil analyze {capture.name} --out {out.name} {' '.join(extra)}: {wall:.2f} s "
              f"wall, {frames / wall:,.0f} frames/s ({label}, interpreter start included; "
              f"best of {len(runs)}, process time {cpu:.2f} s = {frames / cpu:,.0f} "
              f"frames/s, load average {load:.2f} before it)")
    print("stages in one process:")
    for label, seconds in stages(capture, out):
        print(f"  {label:<46}{seconds:7.2f} s  {frames / seconds:>12,.0f} frames/s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
