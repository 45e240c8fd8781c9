"""The metro cases over every harness: the paper's law is refused at the 10 ms cycle and,
forced, stops at the same runaway everywhere; the predictive law gives one trace in the
reference, the embedded buses and the node processes. Short cuts of the cases (--end):
the full-length figures are in docs/paper-notes.md, measured once."""

from __future__ import annotations

import json
import random
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from hil.harness.embedded import run_embedded
from hil.harness.errors import RunawayError, RunFailed
from hil.harness.links import QuantisedLink
from hil.harness.reference import run_reference
from hil.harness.timed import TimedBusOptions, run_timed
from hil.results.trace import Trace
from hil.scenario import load_scenario

HIL = [sys.executable, "-m", "hil"]
RUNAWAY = re.compile(r"runaway at t = (3\.\d+) s, carriage (\d): coupler \d-\d deviates")


def _strict(path: Path) -> dict:
    return json.loads(path.read_text(), parse_constant=lambda c: pytest.fail(f"{c} in {path}"))


def _hil(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([*HIL, *args], capture_output=True, text=True, timeout=timeout)


@pytest.mark.parametrize("command", ["reference", "run"])
def test_paper_law_at_10_ms_is_refused_before_it_runs(command, tmp_path):
    res = _hil(command, "case1-metro", "--out", str(tmp_path / "out"), "--no-figures")
    assert res.returncode == 2, res.stderr
    assert ("(α1(n+a0)+k)·dt = (120·(6+1)+36)·0.01 s = 8.76 ≥ 2: the paper's law is "
            "unstable at dt = 10 ms") in res.stderr
    assert "docs/paper-notes.md" in res.stderr and "--force" in res.stderr
    assert not (tmp_path / "out" / "trace.csv").exists()


@pytest.fixture(scope="module")
def forced(tmp_path_factory) -> dict[str, tuple[subprocess.CompletedProcess, Path]]:
    """case1-metro forced through every harness, cut at 3.6 s (it runs away at 3.46 s)."""
    base = tmp_path_factory.mktemp("forced")
    runs = {
        "reference": ["reference", "case1-metro"],
        "simcan 500 kbit/s": ["run", "case1-metro", "--bus", "simcan,bitrate=500000",
                              "--no-diag"],
        "virtual": ["run", "case1-metro", "--bus", "virtual"],
        # a port of its own: every group on one port hears the others (README)
        "processes": ["run", "case1-metro", "--bus",
                      f"udp_multicast:239.74.163.2,port={random.randint(20000, 60000)}"],
    }
    out = {}
    for name, args in runs.items():
        where = base / name.replace(" ", "_").replace("/", "")
        out[name] = (_hil(*args, "--force", "--end", "3.6", "--out", str(where),
                          "--no-figures"), where)
    return out


@pytest.mark.parametrize("harness", ["reference", "simcan 500 kbit/s", "virtual", "processes"])
def test_forced_it_stops_at_the_first_runaway_in_every_harness(forced, harness):
    res, where = forced[harness]
    assert res.returncode == 1, res.stderr
    found = RUNAWAY.search(res.stdout + res.stderr)  # the processes' launcher prints it to stdout
    assert found, res.stdout + res.stderr
    ref = RUNAWAY.search(forced["reference"][0].stderr)
    assert ref is not None and found.groups() == ref.groups()  # same time, same carriage
    metrics = _strict(where / "metrics.json")
    error = metrics["extra"].get("error") or _strict(where / "bus_stats.json").get("error")
    assert RUNAWAY.search(error or ""), metrics["extra"]
    assert metrics["duration"] < 3.6  # it stopped, it did not run to the cut
    trace = Trace.read_csv(where / "trace.csv", [1.0] * 6)  # every recorded state finite
    assert np.all(np.isfinite(trace.v)) and np.all(np.isfinite(trace.dl))


def test_forced_bus_run_raises_the_runaway_as_its_cause():
    scenario = load_scenario("case1-metro").with_end(3.6)
    with pytest.raises(RunFailed) as info:
        run_timed(scenario, None, options=TimedBusOptions(bitrate=500_000), diagnostics=False)
    assert isinstance(info.value.cause, RunawayError)
    assert info.value.cause.carriage in range(1, 6) and 3.0 < info.value.cause.t < 3.6


@pytest.fixture(scope="module")
def before_skid():
    """case2-metro-predictive to 0.2 s after its adhesion loss (470 periods of 10 ms)."""
    return load_scenario("case2-metro-predictive").with_end(3.7)


def test_predictive_law_gives_one_trace_on_every_bus(before_skid):
    """Quantised reference = virtual bus = simcan ideal = simcan at 500 kbit/s without
    ECU_Diag (no command is late at 10 ms): number for number, WSP acting in the window."""
    s = before_skid
    ref = run_reference(s, link=QuantisedLink(s.n))
    assert np.nanmax(ref.wsp) > 0  # the window holds the slide
    runs = {"virtual": run_embedded(s, None).trace,
            "simcan ideal": run_timed(s, None).trace}
    timed = run_timed(s, None, options=TimedBusOptions(bitrate=500_000), diagnostics=False)
    assert timed.plant.timing.deadline_misses.total() == 0
    for name, trace in runs.items():
        np.testing.assert_array_equal(trace.matrix(), ref.matrix(), err_msg=name)
    plant = [c for c in ("v", "x", "u", "applied", "limited", "slip", "wsp", "dl", "coupler")]
    for column in plant:  # without diagnostics only the plant's columns are there
        np.testing.assert_array_equal(getattr(timed.trace, column), getattr(ref, column),
                                      err_msg=column)


def test_predictive_law_over_node_processes_equals_the_embedded_run(tmp_path):
    """The processes harness (what vcan runs) on a cross-process python-can bus."""
    args = ["case1-metro-predictive", "--end", "0.5", "--no-figures"]
    procs = _hil("run", *args, "--bus", "udp_multicast", "--out", str(tmp_path / "p"))
    emb = _hil("run", *args, "--out", str(tmp_path / "e"))
    assert procs.returncode == 0 and emb.returncode == 0, procs.stderr + emb.stderr
    assert (tmp_path / "p" / "trace.csv").read_text() == (tmp_path / "e" / "trace.csv").read_text()
    metrics = _strict(tmp_path / "p" / "metrics.json")
    assert len(metrics["max_slip"]) == 6 and len(metrics["wsp_active_s"]) == 6


def test_metro_metrics_are_strict_json_with_the_brake_columns(tmp_path):
    res = _hil("reference", "case2-metro-predictive", "--end", "5", "--out", str(tmp_path),
               "--no-figures")
    assert res.returncode == 0, res.stderr
    m = _strict(tmp_path / "metrics.json")
    assert max(m["wsp_active_s"]) > 0 and max(m["max_slip"]) > 0.01
    assert all(j is not None and j > 0 for j in m["max_jerk_mps3"])
    header = (tmp_path / "trace.csv").read_text().split("\n", 1)[0].split(",")
    assert "slip_3_ratio" in header and "wsp_3_state" in header and "u_3_N" in header
