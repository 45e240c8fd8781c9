"""Bad input gets a clear message naming the option, file or frame, exit code 2 or 1,
never a traceback or a hang (the cases of the fault issue, and a few more)."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from hil.analysis.pipeline import analyze
from hil.cli import main
from hil.scenario import ScenarioError, load_scenario, load_text
from hil.scenario.loader import fault_from_option


def run_cli(args: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    try:
        code = main(args)
    except SystemExit as exit_:  # argparse's usage errors
        code = int(exit_.code or 0)
    out, err = capsys.readouterr()
    assert "Traceback" not in err + out
    return code, out, err


@pytest.mark.parametrize(("args", "says"), [
    (["run", "case1", "--bitrate", "0"], "--bitrate: must be > 0"),
    (["run", "case1", "--bitrate", "-5"], "--bitrate: must be > 0"),
    (["run", "case1", "--timeout", "nan"], "--timeout: must be a finite number"),
    (["run", "case1", "--startup-timeout", "nan"], "--startup-timeout: must be a finite"),
    (["run", "case1", "--startup-timeout", "inf"], "--startup-timeout: must be a finite"),
    (["run", "case1", "--end", "-1"], "--end: must be a finite number > 0"),
    (["ecu", "1", "case1", "--idle-timeout", "0"], "--idle-timeout: must be a finite"),
    (["analyze", "x.log", "--bitrate", "0"], "--bitrate: must be > 0"),
    (["feasibility", "case1", "--cycle-ms", "nan"], "--cycle-ms: must be a finite"),
    (["faults", "case1", "--start", "nan"], "--start: must be a finite"),
])
def test_bad_numbers_are_usage_errors(args: list[str], says: str,
                                      capsys: pytest.CaptureFixture[str]) -> None:
    code, _, err = run_cli(args, capsys)
    assert code == 2 and says in err


def test_an_unwritable_out_is_named(capsys: pytest.CaptureFixture[str],
                                    tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    code, _, err = run_cli(["run", "case1", "--end", "0.01", "--out", str(blocker / "run")],
                           capsys)
    assert code == 2 and f"--out {blocker / 'run'}" in err


def test_a_bus_whose_driver_is_missing_is_an_error_not_a_name_error(
        capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    code, _, err = run_cli(["run", "case1", "--end", "0.01", "--bus", "kvaser:0",
                            "--out", str(tmp_path / "k")], capsys)
    assert code == 1 and "cannot open bus 'kvaser:0'" in err and "internal error" not in err


def test_hil_plant_puts_a_bad_bus_on_stderr(capsys: pytest.CaptureFixture[str],
                                            tmp_path: Path) -> None:
    code, out, err = run_cli(["plant", "case1", "--bus", "nosuch:x", "--out",
                              str(tmp_path / "p")], capsys)
    assert code == 2 and "unknown interface 'nosuch'" in err and "nosuch" not in out


@pytest.mark.parametrize(("text", "says"), [
    ("drop:ECU_State_9,start=0.1", "no message of the 6-carriage train"),
    ("dorp:ECU_State_3,start=0.1", "did you mean 'drop'"),
    ("delay:ECU_State_3,start=0.1", "delay: missing"),
    ("drop:ECU_State_3,start=nan", "must be finite"),
    ("drop:ECU_State_3,start=20", "not before the run's end"),
    ("drop:ECU_State_3,start=1,duration=-1", "must be positive"),
    ("drop:ECU_State_3,start=1,every=0", "must be in [1"),
    ("babble:0x800,start=1,rate=5", "not an 11-bit ID"),
    ("babble:0x000,start=1,rate=1e9", "outside"),
    ("masquerade:ECU_Command_2,start=1,signal=Foo", "no signal of ECU_Command_2"),
    ("masquerade:PLANT_Control,start=1,signal=RunState,value=99", "outside PLANT_Control"),
    ("corrupt:ECU_Command_2,start=1,bit=3,repair_crc=true", "in the E2E CRC byte"),
    ("babble:0x123,start=1,rate=5,valid=true", "bare frame ID"),
    ("crash:ECU9,start=1", "ECU1..ECU6"),
    ("corrupt:ECU_State_3,start=1,bit=64", "must be in [-1, 63]"),
    ("drop:ECU_State_3,start=1,bogus=2", "unknown key"),
    ("drop", "expected KIND:TARGET"),
])
def test_bad_faults_name_the_key(text: str, says: str) -> None:
    scenario = load_scenario("case2")
    with pytest.raises(ScenarioError) as info:
        fault_from_option(text, scenario)
    assert says in str(info.value) and "--fault" in str(info.value)


def test_a_fault_table_in_a_scenario_file_is_checked_like_every_key() -> None:
    text = load_scenario("case1").text
    good = load_text(text + '\n[[fault]]\nkind = "crash"\ntarget = "ECU3"\nstart = 1.0\n',
                     "f.toml")
    assert good.faults[0].kind == "crash" and good.faults[0].duration is None
    with pytest.raises(ScenarioError, match=r"f\.toml: fault\[0\]\.target"):
        load_text(text + '\n[[fault]]\nkind = "crash"\ntarget = 3\nstart = 1.0\n', "f.toml")
    limits = load_text(text + "\n[plant]\nmax_brake_force = 3e5\n", "f.toml")
    assert limits.force_limits()[0] == (-3e5, 3e5)


def test_analyze_ignores_non_finite_and_far_off_timestamps(tmp_path: Path) -> None:
    good = "(0.001000) vcan0 700#8D10060100000000\n"
    stamps = ["nan", "inf", "-inf", "1e300", "4e9"]
    path = tmp_path / "stray.log"
    path.write_text(good + "".join(f"({s}) vcan0 182#0011223344556677\n" for s in stamps)
                    + "(0.002000) vcan0 700#D011060100000000\n")
    result = analyze(path)
    frames = result.frames
    assert len(frames) == 2 and all(math.isfinite(t) for t in frames.timestamp)
    assert any("5 frames ignored" in note for note in result.report.robustness.notes)


def test_one_stray_frame_far_off_does_not_allocate_a_bin_per_second(tmp_path: Path) -> None:
    path = tmp_path / "far.log"
    path.write_text("(0.001000) vcan0 700#8D10060100000000\n"
                    "(900000000.0) vcan0 700#D011060100000000\n")
    load = analyze(path).report.bus.load
    assert load.full_seconds == 899_999_999 and len(load.per_second) == 1


def test_a_fault_that_a_shorter_end_leaves_out_is_noted(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """--end before a [[fault]]'s start: the run goes on (the file is valid), and says the
    fault will not fire, naming the file and the entry."""
    case = tmp_path / "late.toml"
    case.write_text(load_scenario("case2").text
                    + '\n[[fault]]\nkind = "drop"\ntarget = "ECU_State_5"\nstart = 0.5\n')
    code, _, err = run_cli(["run", str(case), "--end", "0.02", "--no-figures", "--out",
                            str(tmp_path / "run")], capsys)
    assert code == 0
    assert "late.toml: fault[0] (drop ECU_State_5 from 0.5 s)" in err
    assert "will not fire" in err
