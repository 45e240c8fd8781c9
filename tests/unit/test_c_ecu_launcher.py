"""`hil run --c-ecu`: the options, and the program node the launcher supervises."""

from __future__ import annotations

import multiprocessing.connection
import os
import signal
import time

import pytest

from hil.cli import main
from hil.harness.programs import ProgramNode, c_ecu_node
from hil.scenario import load_scenario


@pytest.mark.parametrize(("args", "words"), [
    (["--c-ecu", "3", "--bus", "udp_multicast:239.74.163.2"], "needs a SocketCAN bus"),
    (["--c-ecu", "3", "--auth"], "the C ECU (--c-ecu) has no SecOC"),
    (["--c-ecu", "3", "--fault", "crash:ECU3,start=0.005"], "ECU3 is the C ECU"),
    (["--c-ecu", "9", "--bus", "socketcan:vcan0"], "expected all or a carriage in 1..6"),
    (["--c-ecu", "three", "--bus", "socketcan:vcan0"], "expected all or a carriage"),
    (["--c-ecu", "3", "--external-ecu", "3", "--bus", "socketcan:vcan0"],
     "both --c-ecu and --external-ecu"),
    (["--c-ecu", "all", "--bus", "socketcan:vcan0", "--c-ecu-program", "/nonexistent/ecu"],
     "no C ECU program at /nonexistent/ecu"),
])
def test_bad_c_ecu_options_exit_2_saying_why(args, words, tmp_path, capsys) -> None:
    assert main(["run", "case1", "--end", "0.01", "--out", str(tmp_path / "run"), *args]) == 2
    assert words in capsys.readouterr().err


def test_program_node_is_supervised_like_a_forked_child() -> None:
    done = ProgramNode(["sh", "-c", "exit 3"], "three")
    done.start()
    assert multiprocessing.connection.wait([done.sentinel], timeout=10)
    done.join(10)
    assert done.exitcode == 3
    slow = ProgramNode(["sleep", "30"], "sleeper")
    slow.start()
    assert slow.exitcode is None and slow.pid
    os.kill(slow.pid, signal.SIGINT)  # Ctrl-C is the launcher's: the program ignores it
    time.sleep(0.3)
    assert slow.exitcode is None
    assert not multiprocessing.connection.wait([slow.sentinel], timeout=0.1)
    slow.terminate()
    slow.join(10)
    assert slow.exitcode == -signal.SIGTERM


def test_c_ecu_node_writes_the_carriage_configuration(tmp_path) -> None:
    scenario = load_scenario("case2")
    node = c_ecu_node(4, scenario, "socketcan:vcan0", tmp_path, tmp_path / "railbrake-ecu",
                      diagnostics=False)
    assert node.argv[1:4] == ["4", "--bus", "vcan0"]
    text = (tmp_path / "c-ecu4.conf").read_text()
    assert "carriage = 4" in text and "mass = 20000.0" in text and "diagnostics = false" in text


def test_a_program_that_is_not_the_c_ecu_for_this_train_is_refused(tmp_path, capsys) -> None:
    """Asked for its --version before any node starts: a directory, another program, or
    the C ECU built for another n are exit 2, and the run directory is left alone."""
    out = tmp_path / "run"
    out.mkdir()
    (out / "keep.txt").write_text("an earlier run's")
    other = tmp_path / "other"
    other.write_text("#!/bin/sh\necho 'some other tool 1.0'\n")
    four = tmp_path / "four"
    four.write_text("#!/bin/sh\necho 'railbrake-ecu protocol 2, 4 carriages, DBC sha256 x'\n")
    for script in (other, four):
        script.chmod(0o755)
    for program, words in ((tmp_path, "no C ECU program at"),
                           (other, "is not the C ECU program"),
                           (four, "was built for 4 carriages, the scenario has 6")):
        assert main(["run", "case1", "--end", "0.01", "--out", str(out), "--bus",
                     "socketcan:vcan0", "--c-ecu", "3", "--c-ecu-program", str(program)]) == 2
        assert words in capsys.readouterr().err
    assert main(["run", "case1-metro-predictive", "--out", str(out), "--bus",
                 "socketcan:vcan0", "--c-ecu", "3", "--c-ecu-program", str(four)]) == 2
    assert "the C ECU implements the paper's law only" in capsys.readouterr().err
    assert (out / "keep.txt").exists()


@pytest.mark.parametrize("bus", [[], ["--bus", "simcan,bitrate=500000"],
                                 ["--bus", "virtual"]], ids=["default", "500k", "virtual"])
def test_c_ecus_on_the_embedded_buses_give_the_python_trace(bus, tmp_path) -> None:
    """`hil run --c-ecu` without CAN: the C library's node in this process for carriages
    3 and 6, the same trace.csv as the all-Python run, byte for byte (a frame fault on
    the C node's own frames included: they go through the injector like any node's)."""
    from ecu import c as c_ecu

    build = c_ecu.build(tmp_path / "build")  # make -C src/ecu/c BUILD=...
    common = ["run", "case2", "--end", "0.2", "--no-figures", "-q", *bus,
              "--fault", "drop:ECU_State_3,start=0.1,duration=0.01"]
    assert main([*common, "--out", str(tmp_path / "py")]) == 0
    assert main([*common, "--out", str(tmp_path / "c"), "--c-ecu", "3", "6",
                 "--c-ecu-program", str(c_ecu.program_path(build))]) == 0
    assert (tmp_path / "c" / "trace.csv").read_bytes() == \
        (tmp_path / "py" / "trace.csv").read_bytes()
    import json

    ecus = json.loads((tmp_path / "c" / "metrics.json").read_text())["extra"]["ecus"]
    # the C node counts what the Python one does, less the Python-only watchdog counters
    assert [k for k, v in ecus.items() if "sensor_timeouts" not in v] == ["ECU3", "ECU6"]
