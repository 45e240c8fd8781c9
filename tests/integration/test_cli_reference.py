"""`hil reference` as a user runs it: files written, table printed, errors clear."""

import json
import subprocess
import sys

import numpy as np

from hil.results.trace import Trace


def hil(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "hil.cli", *args], capture_output=True,
                          text=True, cwd=cwd, timeout=300)


def test_reference_writes_run_directory(tmp_path):
    out = tmp_path / "run"
    res = hil("reference", "case2", "--end", "0.2", "--out", str(out))
    assert res.returncode == 0, res.stderr
    assert "scenario case2 (reference)" in res.stdout
    for name in ("trace.csv", "metrics.json", "scenario.toml", "velocity.png",
                 "displacement.png", "tracking_error.png", "observer_c2.png",
                 "brake_force.png"):
        assert (out / name).stat().st_size > 0, name
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["scenario"] == "case2" and metrics["n"] == 6
    assert metrics["windows"][0]["settle_time"] < 0.1
    trace = Trace.read_csv(out / "trace.csv", [1.0] * 6)
    assert trace.length == 200
    header = (out / "trace.csv").read_text().splitlines()[0].split(",")
    assert header[:3] == ["t_s", "v_ref_mps", "v_1_mps"] and "phi_hat_2_N" in header
    assert np.all(np.diff(trace.t) > 0)


def test_reference_bad_file_is_a_clear_error(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "x"\n[run]\ndt = -1\n')
    res = hil("reference", str(bad), "--out", str(tmp_path / "o"))
    assert res.returncode == 2
    assert f"{bad}: run.dt: must be positive" in res.stderr
    assert not (tmp_path / "o").exists()  # nothing ran


def test_the_compiled_and_the_python_loop_write_the_same_run(tmp_path):
    """`hil reference` says which loop ran; RAILBRAKE_PURE_PYTHON=1 gives the same bytes."""
    import os

    try:
        import hil.harness._fastref  # noqa: F401
    except ImportError:
        if os.environ.get("CI") == "true":
            raise
        import pytest
        pytest.skip("hil.harness._fastref not built (pip install -e . with a C compiler)")
    runs = {}
    for loop, env in (("compiled", {}), ("python", {"RAILBRAKE_PURE_PYTHON": "1"})):
        out = tmp_path / loop
        result = subprocess.run([sys.executable, "-m", "hil.cli", "reference", "case2",
                                 "--end", "5", "--no-figures", "--out", str(out)],
                                capture_output=True, text=True, timeout=300,
                                env={**os.environ, **env})
        assert result.returncode == 0, result.stderr
        assert f"({loop} loop" in result.stdout + result.stderr
        runs[loop] = out
        assert json.loads((out / "metrics.json").read_text())["extra"]["loop"] == loop
    assert ((runs["compiled"] / "trace.csv").read_bytes()
            == (runs["python"] / "trace.csv").read_bytes())
