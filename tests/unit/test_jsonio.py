"""Strict JSON: NaN and infinities become null, numpy becomes Python, objects their JSON."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from bus.stats import Spread
from hil.results.jsonio import (
    dumps,
    field_key,
    null_paths,
    strict_loads,
    to_strict,
    write_json,
)
from hil.results.metrics import Metrics, Window


def test_to_strict_turns_nan_and_infinity_into_null() -> None:
    assert to_strict(math.nan) is None
    assert to_strict([1.0, math.inf, -math.inf, np.float32("nan")]) == [1.0, None, None, None]
    replaced: list[str] = []
    assert to_strict({"a": {"b": [0.5, math.nan]}}, replaced=replaced) == {"a": {"b": [0.5,
                                                                                   None]}}
    assert replaced == ["a.b[1]"]
    assert field_key("windows[1].settle_time") == "windows.settle_time"


def test_to_strict_converts_numpy_and_objects() -> None:
    out = to_strict({"n": np.int64(3), "ok": np.bool_(True), "x": np.array([[1.5, np.nan]]),
                     "path": Path("runs/x"), "t": (1, 2)})
    assert out == {"n": 3, "ok": True, "x": [[1.5, None]], "path": "runs/x", "t": [1, 2]}
    assert type(out["n"]) is int and type(out["ok"]) is bool

    @dataclass
    class Plain:
        value: float

    assert to_strict(Plain(math.inf)) == {"value": None}  # a dataclass without to_json
    assert to_strict(Spread.of([])) == {"p50_us": None, "p99_us": None, "max_us": None,
                                        "samples": 0}
    with pytest.raises(TypeError, match="set"):
        to_strict({"s": {1, 2}})


def test_written_json_parses_strictly(tmp_path: Path) -> None:
    path = write_json(tmp_path / "x.json", {"v": math.nan, "w": [math.inf, 1]})
    text = path.read_text()
    assert "NaN" not in text and "Infinity" not in text
    assert strict_loads(text) == {"v": None, "w": [None, 1]}
    with pytest.raises(ValueError, match="NaN"):
        strict_loads(json.dumps({"v": math.nan}))


def test_metrics_explain_every_null_they_did_not_expect() -> None:
    m = Metrics(scenario="s", harness="h", n=2, duration=1.0,
                windows=[Window("start", 0.0, 1.0, None, None, None, [0.5, None])],
                max_abs_dl_m=[math.nan], band_m=(-0.01, 0.01), dl_within_band=True,
                peak_coupler_force_newton=[1.0], max_demand_newton=[1.0, 2.0],
                max_brake_demand_decel_mps2=[0.1, 0.2], max_traction_demand_accel_mps2=[0, 0],
                max_applied_decel_mps2=[0.1, 0.2], adhesion_limited_s=[0.0, 0.0],
                distance_m=1.0, final_speed_kmh=0.0, stopping_distance_m=1.0, stopped=True)
    data = strict_loads(dumps(m))
    assert data["max_abs_dl_m"] == [None]
    # the NaN is explained; the settle time's null keeps its meaning ("never"); without
    # an adhesion recovery the metrics after it are null, and say why
    assert set(data["extra"]["unavailable"]) == {"max_abs_dl_m", "recovery_s",
                                                 "reconvergence_s",
                                                 "max_error_after_recovery_kmh"}
    assert null_paths(m.windows) == []
    back = Metrics.from_json(data)
    assert back.windows == m.windows and back.band_m == (-0.01, 0.01)
    assert back.max_abs_dl_m == [None]
    assert strict_loads(dumps(back)) == data
