"""The benchmarks stay runnable (their figures are in docs/performance.md, not asserted)."""

import subprocess
import sys
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[2] / "benchmarks"


@pytest.mark.parametrize("script,args", [
    ("bench_reference.py", ["--end", "0.1", "--repeats", "1"]),
    ("bench_codec.py", ["--number", "200"]),
    ("bench_embedded.py", ["--seconds", "0.05", "--carriages", "6", "8", "--repeats", "1",
                           "--harness", "both"]),
    ("bench_scaling.py", ["--carriages", "2", "4", "--cycles", "5", "10", "--repeats", "1",
                          "--no-plot"]),
])
def test_benchmark_runs(script, args):
    res = subprocess.run([sys.executable, str(BENCH / script), *args], capture_output=True,
                         text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    assert "µs" in res.stdout or "x real time" in res.stdout


def test_analyze_benchmark_runs(tmp_path):
    run = subprocess.run([sys.executable, "-m", "hil.cli", "run", "case1", "--end", "0.05",
                          "--out", str(tmp_path / "run"), "--no-figures"],
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    for extra in ([], ["--wall-clock", "--repeat", "1"]):
        res = subprocess.run([sys.executable, str(BENCH / "bench_analyze.py"), "--capture",
                              str(tmp_path / "run" / "capture.log"), "--work", str(tmp_path),
                              *extra], capture_output=True, text=True, timeout=300)
        assert res.returncode == 0, res.stderr
        assert "frames/s" in res.stdout
