"""The bulk and the per-frame decoding pass agree on a real run with injected faults.

One `hil run case1 --end 1` on the embedded bus with the fault injector dropping,
repeating, corrupting (with and without a repaired CRC: values out of range), replaying,
inserting and babbling frames; the capture is analysed both ways (`analyze(per_frame=)`)
and everything the analysis gives must be the same: each frame's E2E verdict and lost
count, the E2E verdict counts, analysis.json, metrics.json and trace.csv to the byte.
"""

from __future__ import annotations

import subprocess
import sys
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from hil.analysis.pipeline import analyze, write_outputs

REPO = Path(__file__).resolve().parents[2]
FAULTS = ("drop:ECU_State_3,start=0.2,duration=0.05",
          "drop:PLANT_Sensor_1,start=0.25,duration=0.04",
          "corrupt:PLANT_Sensor_2,start=0.3,duration=0.05",
          "corrupt:ECU_Diag_1,start=0.35,duration=0.05,repair_crc=true",
          "repeat:ECU_Command_4,start=0.4,duration=0.02",
          "resequence:ECU_Diag_2,start=0.5,count=3",
          "insert:PLANT_Sensor_5,start=0.6,count=2",
          "babble:ECU_Command_1,start=0.7,duration=0.01,rate=2000")


@pytest.fixture(scope="module")
def faulty(tmp_path_factory) -> Path:
    base = tmp_path_factory.mktemp("bulk-faults")
    args = ["run", "case1", "--end", "1", "--no-figures", "-q", "--out", str(base / "run")]
    for fault in FAULTS:
        args += ["--fault", fault]
    run = subprocess.run([sys.executable, "-m", "hil.cli", *args], capture_output=True,
                         text=True, timeout=600, cwd=REPO)
    assert run.returncode == 0, run.stderr
    return base / "run" / "capture.log"


def test_bulk_and_per_frame_give_the_same_analysis(faulty: Path, tmp_path: Path) -> None:
    slow = analyze(faulty, per_frame=True)
    fast = analyze(faulty)
    for name in ("status", "lost", "page", "kind"):
        assert np.array_equal(getattr(slow.decoded, name), getattr(fast.decoded, name)), name
    e2e = slow.report.robustness.e2e
    assert e2e == fast.report.robustness.e2e
    # the faults are in the capture: every kind of verdict the analysis counts
    assert e2e.wrong_crc and e2e.repeated and e2e.missing and e2e.decode_errors, e2e
    verdicts = Counter(fast.decoded.status.tolist())
    assert len(verdicts) >= 6, verdicts
    files = {}
    for label, analysis in (("per-frame", slow), ("bulk", fast)):
        write_outputs(analysis, tmp_path / label, figures=False)
        files[label] = {p.name: p.read_bytes() for p in sorted((tmp_path / label).iterdir())}
    assert files["per-frame"].keys() == files["bulk"].keys()
    for name, content in files["per-frame"].items():
        assert content == files["bulk"][name], name
