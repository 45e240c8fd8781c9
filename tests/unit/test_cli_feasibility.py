"""`hil feasibility`: Davis et al.'s counterexample through a DBC file, the train's own set,
the JSON schema, and bad input."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cantools
import pytest


def hil(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "hil", *args], capture_output=True,
                          text=True, timeout=120)


def three_frames(path: Path) -> Path:
    """Davis' counterexample: 8-byte frames with periods 2.5C, 3.5C, 3.5C (C = 2 ms)."""
    lines = ['VERSION ""', "", "NS_ :", "", "BS_:", "", "BU_: A", ""]
    for i in range(3):
        lines += [f"BO_ {0x100 + i} M{i + 1}: 8 A",
                  ' SG_ S : 0|64@1+ (1,0) [0|0] "" Vector__XXX', ""]
    lines += ['BA_DEF_ BO_  "GenMsgCycleTime" INT 0 65535;', 'BA_DEF_DEF_  "GenMsgCycleTime" 0;']
    lines += [f'BA_ "GenMsgCycleTime" BO_ {0x100 + i} {p};' for i, p in enumerate((5, 7, 7))]
    path.write_text("\n".join(lines) + "\n")
    assert cantools.database.load_file(path).get_message_by_name("M3").cycle_time == 7
    return path


def test_counterexample_lowest_priority_is_3_5_c(tmp_path: Path) -> None:
    res = hil("feasibility", str(three_frames(tmp_path / "three.dbc")), "--bitrate", "67500",
              "--json")
    assert res.returncode == 0, res.stderr
    report = json.loads(res.stdout)
    assert report["feasible"] is True
    names = [m["name"] for m in report["messages"]]
    assert names == ["M1", "M2", "M3"]
    m3 = report["messages"][2]
    assert set(m3) >= {"name", "id", "transmission_ms", "wcrt_ms", "deadline_ms", "slack_ms",
                       "ok"}
    assert m3["transmission_ms"] == pytest.approx(2.0)
    assert m3["wcrt_ms"] == pytest.approx(7.0, abs=1000 / 67500)  # within one bit time
    assert m3["deadline_ms"] == pytest.approx(7.0) and m3["ok"] is True


def test_the_papers_cycle_is_infeasible_and_says_so(tmp_path: Path) -> None:
    res = hil("feasibility", "case1")
    assert res.returncode == 1
    assert "ECU_Command_6" in res.stdout and "INFEASIBLE" in res.stdout.upper()
    steady = hil("feasibility", "case1", "--cycle-ms", "10", "--no-diag", "--steady")
    assert steady.returncode == 0, steady.stdout
    assert "FEASIBLE" in steady.stdout


@pytest.mark.parametrize("args", [("--bitrate", "0"), ("--bitrate", "-5"),
                                  ("--cycle-ms", "nan"), ("--cycle-ms", "inf")])
def test_bad_options_are_clear_errors(args: tuple[str, str]) -> None:
    res = hil("feasibility", "case1", *args)
    assert res.returncode == 2
    assert args[0] in res.stderr and "Traceback" not in res.stderr


def test_missing_dbc_is_a_clear_error(tmp_path: Path) -> None:
    res = hil("feasibility", str(tmp_path / "none.dbc"))
    assert res.returncode == 2 and "none.dbc" in res.stderr and "Traceback" not in res.stderr


def test_shortest_cycle_at_the_actuation_deadline_and_on_fd() -> None:
    """At 500 kbit/s the running set without diagnostics needs 18 frames + one blocking
    heartbeat of 270 µs each by 0.8 T: 5.13 / 0.8 = 6.42 ms; CAN FD at 5 Mbit/s cuts it."""
    base = ("feasibility", "case1", "--bitrate", "500000", "--no-diag", "--steady",
            "--deadline-fraction", "0.8", "--shortest", "--json")
    classic = json.loads(hil(*base).stdout)
    assert classic["feasible"] and classic["shortest_cycle_ms"] == pytest.approx(6.42, abs=0.01)
    fd = json.loads(hil(*base, "--fd", "--data-bitrate", "5000000").stdout)
    assert fd["feasible"] and fd["shortest_cycle_ms"] < classic["shortest_cycle_ms"] / 2
    assert hil("feasibility", "case1", "--fd").returncode == 2


def _dbc(path: Path, frames: list[tuple[int, str, int, int | None]]) -> Path:
    """(id, name, bytes, GenMsgCycleTime ms or None) per message."""
    lines = ['VERSION ""', "", "NS_ :", "", "BS_:", "", "BU_: A", ""]
    for fid, name, size, _ in frames:
        lines += [f"BO_ {fid} {name}: {size} A",
                  f' SG_ S : 0|{8 * size}@1+ (1,0) [0|0] "" Vector__XXX', ""]
    lines += ['BA_DEF_ BO_  "GenMsgCycleTime" INT 0 65535;', 'BA_DEF_DEF_  "GenMsgCycleTime" 0;']
    lines += [f'BA_ "GenMsgCycleTime" BO_ {fid} {ms};' for fid, _, _, ms in frames if ms]
    path.write_text("\n".join(lines) + "\n")
    return path


def test_a_message_without_a_period_still_blocks_those_above_it(tmp_path: Path) -> None:
    """Non-preemptive CAN: an 8-byte aperiodic frame below a periodic one can hold the bus
    when it is released, so it must be in the blocking term (it used to be dropped)."""
    with_blocker = _dbc(tmp_path / "a.dbc", [(0x100, "Brake", 8, 10), (0x400, "Hmi", 8, None)])
    alone = _dbc(tmp_path / "b.dbc", [(0x100, "Brake", 8, 10)])
    rows = {}
    for path in (with_blocker, alone):
        res = hil("feasibility", str(path), "--bitrate", "125000", "--json")
        assert res.returncode == 0, res.stderr
        rows[path.name] = json.loads(res.stdout)["messages"]
    assert [m["name"] for m in rows["a.dbc"]] == ["Brake"]  # Hmi is not analysed itself
    c = rows["b.dbc"][0]["transmission_ms"]
    assert rows["b.dbc"][0]["wcrt_ms"] == pytest.approx(c)
    assert rows["a.dbc"][0]["wcrt_ms"] == pytest.approx(2 * c)  # blocked by one 8-byte frame


def test_a_dbc_without_periods_and_a_foreign_deadline_fraction(tmp_path: Path) -> None:
    none = _dbc(tmp_path / "none.dbc", [(0x100, "Brake", 8, None)])
    res = hil("feasibility", str(none))
    assert res.returncode == 2
    assert "none.dbc: no message to analyse" in res.stderr and "GenMsgCycleTime" in res.stderr
    # a DBC of another train: --deadline-fraction applies to every message, and says so
    other = _dbc(tmp_path / "other.dbc", [(0x100, "Brake", 8, 10), (0x120, "Speed", 4, 20)])
    res = hil("feasibility", str(other), "--deadline-fraction", "0.5", "--json")
    assert res.returncode == 0, res.stderr
    report = json.loads(res.stdout)
    assert [m["deadline_ms"] for m in report["messages"]] == [5.0, 10.0]
