"""`hil` as a CAN engineer's other tools behave: python-can's configuration, --json,
--quiet, --version, errors without tracebacks, and analyze beside the capture.

Golden-ish, as cantools tests its CLI: a subprocess, then stdout, stderr and exit code.
"""

from __future__ import annotations

import json
import os
import random
import socket
import subprocess
import sys
from importlib.metadata import version
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


def hil(*args: str, env: dict | None = None, cwd: Path | None = None
        ) -> subprocess.CompletedProcess:
    env = dict(os.environ if env is None else env)
    if env.get("PYTHONPATH"):  # a relative PYTHONPATH=src must survive another cwd
        env["PYTHONPATH"] = os.pathsep.join(
            str(Path(part).resolve()) for part in env["PYTHONPATH"].split(os.pathsep) if part)
    return subprocess.run([sys.executable, "-m", "hil", *args], capture_output=True, text=True,
                          timeout=600, env=env, cwd=cwd)


@pytest.fixture
def clean_env(tmp_path: Path) -> dict:
    """No python-can configuration: no CAN_* variables and an empty home."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("CAN_")}
    env["HOME"] = str(tmp_path / "home")
    (tmp_path / "home").mkdir()
    return env


def _kernel_has_can() -> bool:
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
    except (OSError, AttributeError):
        return False
    return True


def test_version_is_the_package_version() -> None:
    res = hil("--version")
    assert res.returncode == 0 and res.stderr == ""
    assert res.stdout.split()[:2] == ["hil", version("railbrake-hil")]


def test_json_is_one_object_on_stdout_with_the_metrics(tmp_path: Path) -> None:
    res = hil("run", "case1", "--end", "0.1", "--json", "--out", str(tmp_path / "r"),
              "--no-figures")
    assert res.returncode == 0, res.stderr
    data = json.loads(res.stdout)  # the whole of stdout is one JSON document
    assert data["command"] == "run" and data["exit_code"] == 0 and data["error"] is None
    assert data["bus"] == "simcan" and data["bus_source"] == "default"
    metrics = data["metrics"]
    assert metrics == json.loads((tmp_path / "r" / "metrics.json").read_text())
    assert metrics["scenario"] == "case1" and metrics["windows"][0]["settle_time"] is not None
    assert data["bus_stats"]["bus"]["frames_total"] > 0
    assert "Traceback" not in res.stderr


def test_quiet_says_nothing_and_no_figures_says_no_figures(tmp_path: Path) -> None:
    res = hil("run", "case1", "--end", "0.05", "--quiet", "--no-figures", "--out",
              str(tmp_path / "q"))
    assert res.returncode == 0 and res.stderr == ""
    assert "scenario case1" in res.stdout
    res = hil("run", "case1", "--end", "0.05", "--no-figures", "--out", str(tmp_path / "n"))
    wrote = [line for line in res.stderr.splitlines() if line.startswith("wrote")]
    assert wrote == [f"wrote {tmp_path / 'n'}/ (bus_stats.json, capture.log, metrics.json, "
                     "scenario.toml, trace.csv)"]


def test_python_can_environment_picks_the_bus_and_says_so(clean_env: dict) -> None:
    env = {**clean_env, "CAN_INTERFACE": "virtual", "CAN_CHANNEL": "x"}
    res = hil("plant", "case1", env=env)
    lines = res.stderr.splitlines()
    assert lines[0] == ("hil plant: bus virtual:x (from python-can's configuration: "
                        "environment CAN_INTERFACE, CAN_CHANNEL)")
    # and says why a plant cannot use it
    assert res.returncode == 2 and "no other node can join it" in lines[1]
    assert "Traceback" not in res.stderr
    res = hil("plant", "case1", "-i", "virtual", "-c", "x", env=clean_env)
    assert res.stderr.splitlines()[0] == "hil plant: bus virtual:x (from -i/-c)"
    assert res.returncode == 2
    res = hil("ecu", "3", "case1", env=env)
    assert res.stderr.startswith("hil ecu 3: bus virtual:x (from python-can's configuration")
    assert res.returncode == 2


def test_canrc_is_python_cans_config_file(clean_env: dict) -> None:
    Path(clean_env["HOME"], ".canrc").write_text("[default]\ninterface = virtual\n"
                                                 "channel = fromfile\n")
    res = hil("plant", "case1", env=clean_env)
    assert res.stderr.splitlines()[0] == ("hil plant: bus virtual:fromfile (from python-can's "
                                          "configuration: ~/.canrc [default]: interface, "
                                          "channel)")


def test_plant_and_ecu_need_a_bus_and_say_which(clean_env: dict) -> None:
    for args in (("plant", "case1"), ("ecu", "1", "case1")):
        res = hil(*args, env=clean_env)
        assert res.returncode == 2, args
        assert "no bus is given" in res.stderr and "CAN_INTERFACE" in res.stderr
        assert "docs/vcan.md" in res.stderr and "Traceback" not in res.stderr


@pytest.mark.skipif(_kernel_has_can(), reason="this kernel has CAN: no errno 97 to see")
def test_socketcan_on_a_kernel_without_can_points_to_the_docs() -> None:
    res = hil("run", "case1", "--bus", "socketcan:vcan0")
    assert res.returncode == 1
    assert "[Errno 97]" in res.stderr and "this kernel has no CAN support" in res.stderr
    assert "docs/vcan.md" in res.stderr and "Traceback" not in res.stderr
    res = hil("run", "case1", "-i", "socketcan", "-c", "vcan0", "--json")
    assert json.loads(res.stdout)["error"]["type"] == "BusOpenError"


def _udp_spec() -> str:
    """A multicast group only this test uses (its own port): python-can's bus that any
    process of this host can join, no CAN needed."""
    return f"udp_multicast:239.74.163.2,port={random.randint(20000, 60000)}"


def test_a_plant_on_a_joinable_bus_waits_for_its_ecus(tmp_path: Path) -> None:
    spec = _udp_spec()
    res = hil("plant", "case1", "--bus", spec, "--startup-timeout", "0.5", "--out",
              str(tmp_path / "p"), "--json")
    if "cannot open bus" in res.stderr:
        pytest.skip(f"udp_multicast is not available here: {res.stderr.strip()}")
    assert res.returncode == 1
    data = json.loads(res.stdout)
    assert data["metrics"] is None and data["error"].startswith("start-up: no READY")
    assert data["bus"] == spec and data["bus_source"] == "--bus"


@pytest.fixture(scope="module")
def two_captures(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two runs, each leaving a capture.log, in sibling directories."""
    base = tmp_path_factory.mktemp("two")
    for case in ("case1", "case2"):
        res = hil("run", case, "--end", "0.05", "--no-figures", "--quiet", "--out",
                  str(base / f"{case}-run"))
        assert res.returncode == 0, res.stderr
    return base


def test_two_captures_called_capture_log_do_not_overwrite_each_other(two_captures: Path
                                                                      ) -> None:
    tables = {}
    for case in ("case1", "case2"):
        res = hil("analyze", f"{case}-run/capture.log", "--no-figures", cwd=two_captures)
        assert res.returncode == 0, res.stderr
        out = two_captures / f"{case}-run" / "capture-analysis"
        assert f"wrote {case}-run/capture-analysis/ (analysis.json" in res.stderr
        metrics = json.loads((out / "metrics.json").read_text())
        assert metrics["scenario"] == f"{case}-run"
        tables[case] = res.stdout
        assert res.stdout.startswith(f"{case}-run: 6 carriages braking from ")
        wide = [line for line in res.stdout.splitlines() if len(line) > 100]
        assert not wide, wide
    assert not (two_captures / "runs").exists()
    assert tables["case1"] != tables["case2"]


def test_analyze_json_holds_the_analysis_and_the_feasibility(two_captures: Path,
                                                             tmp_path: Path) -> None:
    res = hil("analyze", str(two_captures / "case2-run" / "capture.log"), "--json",
              "--no-figures", "--out", str(tmp_path / "a"))
    assert res.returncode == 0, res.stderr
    data = json.loads(res.stdout)
    assert data["analysis"] == json.loads((tmp_path / "a" / "analysis.json").read_text())
    assert data["analysis"]["feasibility"]["carriages"] == 6
    assert data["metrics"]["harness"] == "capture"
    assert data["scenario"] == "case2-run"


def _popen_hil(*args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "hil", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def test_node_processes_report_aborts_interrupts_and_their_faults(tmp_path: Path) -> None:
    """Over a joinable bus: an ECU whose plant aborts exits 3 (not 0, which is STOPPED);
    `hil plant` stopped by SIGTERM exits 130, saying why on stderr, with its files; and a
    process run has its faults section without any fault injected."""
    import signal
    import time

    spec = _udp_spec()
    ecu = _popen_hil("ecu", "1", "case1", "--bus", spec, "--startup-timeout", "60")
    time.sleep(1.0)  # it listens before the plant starts
    res = hil("plant", "case1", "--bus", spec, "--startup-timeout", "2", "--out",
              str(tmp_path / "aborted"), "--no-figures")
    if "cannot open bus" in res.stderr:
        ecu.kill()
        pytest.skip(f"udp_multicast is not available here: {res.stderr.strip()}")
    assert res.returncode == 1 and "hil plant: error: start-up: no READY" in res.stderr
    _, ecu_err = ecu.communicate(timeout=60)
    assert ecu.returncode == 3, ecu_err  # ECU2..6 never came: the plant aborted
    assert "the plant aborted the run" in ecu_err

    plant = _popen_hil("plant", "case1", "--bus", _udp_spec(), "--startup-timeout", "60",
                       "--out", str(tmp_path / "term"), "--no-figures")
    time.sleep(2.0)
    plant.send_signal(signal.SIGTERM)
    _, err = plant.communicate(timeout=60)
    assert plant.returncode == 130, err
    assert "SIGTERM" in err
    stats = json.loads((tmp_path / "term" / "bus_stats.json").read_text())
    assert "SIGTERM" in stats["error"]

    out = tmp_path / "run"
    res = hil("run", "case2", "--bus", _udp_spec(), "--end", "0.1", "--no-figures", "--out",
              str(out))
    assert res.returncode == 0, res.stderr
    faults = json.loads((out / "metrics.json").read_text())["extra"]["faults"]
    assert faults is not None and faults["injected"] == [] and faults["safe"] is True
