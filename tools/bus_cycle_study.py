"""What the paper's 1 ms cycle does on a real bus: the study behind docs/interface.md,
"What the paper's 1 ms cycle does on a real bus", and its figures.

`hil sweep bus-cycle` maps the classic-CAN part (cycle × bit rate on simcan, late
commands, bus load; docs/sweep.md). This script goes further than a sweep point: CAN FD
with a data phase, the diagnostics on and off, the command delays the plant saw, the
shortest feasible cycle against the response-time analysis, and the figures.

Every run is the timed harness of `hil run` (simcan in virtual time, transmit buffers per
PDU, commands applied at 0.8·dt or held), so each point is also one command line, which
`matrix` prints next to its row.

  PYTHONPATH=src python tools/bus_cycle_study.py matrix     the bit-rate matrix (~15 min)
  PYTHONPATH=src python tools/bus_cycle_study.py shortest   the shortest cycle at 500 kbit/s
  PYTHONPATH=src python tools/bus_cycle_study.py gains      Table 2's gains at that cycle
  PYTHONPATH=src python tools/bus_cycle_study.py figures    the PNGs from the saved results
  PYTHONPATH=src python tools/bus_cycle_study.py tables     the markdown tables again

Results go to --out (default runs/bus-cycle/, JSON); figures to docs/figures/.
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
import time
import tomllib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np

from bus import layout
from bus.rta import Report, shortest_feasible_cycle
from bus.simcan import FrameRecord, Medium, SimCanBus
from bus.stats import Spread
from ecu.stability import max_stable_alpha1, stability_ratio
from hil.analysis.reader import read_capture
from hil.commands.feasibility import ACTUATION_CHAIN, message_set
from hil.harness.errors import RunawayError, RunFailed
from hil.harness.reference import run_reference
from hil.harness.timed import TimedBusOptions, run_timed
from hil.results.busreport import TimedBusReport
from hil.results.jsonio import JsonDict, fields_json, strict_loads, write_json
from hil.results.metrics import Metrics, Window, compute_metrics
from hil.results.trace import Trace
from hil.scenario import Scenario, load_scenario, load_text
from hil.sweep.spec import dumps_toml, set_key
from plant.node import TimingSummary

ROOT = Path(__file__).resolve().parents[1]
FIGURES = ROOT / "docs" / "figures"
DEADLINE_FRACTION = 0.8  # the plant's actuation instant (docs/interface.md)
STUDY_BITRATE = 500_000  # the nominal rate of the shortest-cycle question
MARGIN = 0.9  # gains scaled to 90 % of the discrete-time bound (as `hil sweep train-length`)
#: The cut of each case: case 1 settles in the first 0.1 s; case 2's adhesion event is
#: 3.5..4.5 s and its reconvergence ~60 ms after, so 5 s holds all three windows.
CASE_END_S = {"case1": 1.0, "case2": 5.0}
#: Where the tracking figures of the whole run start: after case 1's designed initial
#: spread of ±5.5 km/h, and at case 2's adhesion loss.
TRACK_FROM_S = {"case1": 0.1, "case2": 3.5}


@dataclass(frozen=True)
class BusSetting:
    """One bus of the matrix: a name for tables and figures, and the `--bus` options."""

    name: str
    options: TimedBusOptions

    @property
    def spec(self) -> str:
        """What `hil run --bus` takes for this setting."""
        o = self.options
        if not o.bitrate:
            return "simcan"
        spec = f"simcan,bitrate={o.bitrate}"
        if o.frames == "fd":
            spec += f",data_bitrate={o.data_bitrate},frames=fd"
        return spec


def rate_name(rate: int) -> str:
    """125k, 1M: how the tables name a bit rate."""
    return f"{rate // 1_000_000}M" if rate % 1_000_000 == 0 else f"{rate // 1000}k"


def _fd(nominal: int, data: int) -> BusSetting:
    name = f"FD {rate_name(nominal)}/{rate_name(data)}"
    return BusSetting(name, TimedBusOptions(bitrate=nominal, data_bitrate=data, frames="fd"))


BUSES: tuple[BusSetting, ...] = (
    BusSetting("ideal", TimedBusOptions()),
    *(BusSetting(rate_name(r), TimedBusOptions(bitrate=r))
      for r in (125_000, 250_000, 500_000, 1_000_000)),
    _fd(500_000, 2_000_000), _fd(500_000, 5_000_000),
    _fd(1_000_000, 2_000_000), _fd(1_000_000, 5_000_000), _fd(1_000_000, 8_000_000),
)


@dataclass(frozen=True)
class CommandDelays:
    """Every command frame that reached the plant, from its cycle's start (the sensor
    frames' request) to its end of frame, in bus virtual time; late ones included."""

    expected: int  # cycles x carriages
    arrived: int
    on_time: int  # by the actuation instant, 0.8·dt
    delay: Spread  # µs, over the arrived ones

    @property
    def late(self) -> int:
        return self.arrived - self.on_time

    @property
    def never(self) -> int:
        """Overwritten in the ECU's transmit buffer, or never computed."""
        return self.expected - self.arrived

    def to_json(self) -> JsonDict:
        return fields_json(self)

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> CommandDelays:
        return cls(expected=data["expected"], arrived=data["arrived"],
                   on_time=data["on_time"], delay=Spread.from_json(data["delay"]))


@dataclass(frozen=True)
class Tracking:
    """v − v* over every carriage from `from_s` to the end of what ran, settled or not
    (the metrics' errors count only after settling, and a train that never brakes never
    settles)."""

    from_s: float
    rms_kmh: float | None  # None: the run stopped before from_s
    max_kmh: float | None

    @classmethod
    def of(cls, trace: Trace, dt: float, from_s: float) -> Tracking:
        tr = trace.view()
        err = (tr.v - tr.v_ref[:, None])[round(from_s / dt):] * 3.6
        if not err.size:
            return cls(from_s, None, None)
        return cls(from_s, float(np.sqrt(np.mean(err * err))), float(np.max(np.abs(err))))

    def to_json(self) -> JsonDict:
        return fields_json(self)


@dataclass(frozen=True)
class StudyPoint:
    """One run of the matrix: what the plant, the bus and the trace say."""

    case: str
    bus: str
    spec: str
    diagnostics: bool
    dt_s: float
    planned_cycles: int
    cycles: int  # completed; fewer when the run failed
    error: str | None  # why the run stopped (a runaway's out-of-range signal); None: ran out
    metrics: Metrics
    timing: TimingSummary
    timed: TimedBusReport
    delays: CommandDelays
    tracking: Tracking
    wall_s: float

    @property
    def misses_per_cycle(self) -> float:
        return sum(self.timing.deadline_misses.values()) / max(self.cycles, 1)

    @property
    def late_per_cycle(self) -> float:
        return sum(self.timing.late_commands.values()) / max(self.cycles, 1)

    @property
    def command(self) -> str:
        return (f"hil run {self.case} --end {self.planned_cycles * self.dt_s:g} --bus "
                f"{self.spec}{'' if self.diagnostics else ' --no-diag'}")

    def window(self, label: str) -> Window | None:
        return next((w for w in self.metrics.windows if w.label == label), None)

    def to_json(self) -> JsonDict:
        return fields_json(self)

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> StudyPoint:
        return cls(case=data["case"], bus=data["bus"], spec=data["spec"],
                   diagnostics=data["diagnostics"], dt_s=data["dt_s"],
                   planned_cycles=data["planned_cycles"], cycles=data["cycles"],
                   error=data["error"], metrics=Metrics.from_json(data["metrics"]),
                   timing=TimingSummary.from_json(data["timing"]),
                   timed=TimedBusReport.from_json(data["timed"]),
                   delays=CommandDelays.from_json(data["delays"]),
                   tracking=Tracking(**data["tracking"]), wall_s=data["wall_s"])


# -- running ---------------------------------------------------------------------------

def scenario_at(case: str, *, dt: float | None = None, end: float | None = None,
                alpha1: float | None = None) -> Scenario:
    """A built-in case with another period / end / α1, validated by the scenario loader."""
    base = load_scenario(case)
    doc = tomllib.loads(base.text)
    if dt is not None:
        set_key(doc, "run.dt", dt)
    if end is not None:
        set_key(doc, "run.end", end)
    if alpha1 is not None:
        set_key(doc, "controller.alpha1", alpha1)
    changed = [f"{k} = {v!r}" for k, v in (("dt", dt), ("end", end), ("alpha1", alpha1))
               if v is not None]
    return load_text(dumps_toml(doc), source=f"{case} ({', '.join(changed) or 'as shipped'})")


def stable_alpha1(scenario: Scenario, margin: float = MARGIN) -> float:
    """Table 2's α1, lowered to `margin` of the discrete-time bound where it needs it."""
    g = scenario.gains
    return min(g.alpha1, max_stable_alpha1(g, scenario.n, scenario.dt, scenario.switches,
                                           margin))


@dataclass
class _Recorder:
    """Keeps the medium of a run, reads the first sensor frame's request (the schedule's
    t0), and drops frame records after that unless a timeline wants them."""

    keep: bool = False
    medium: Medium | None = None
    t0: float | None = None
    records: list[FrameRecord] = field(default_factory=list)

    def setup(self, medium: Medium, buses: dict[str, SimCanBus]) -> None:
        del buses
        self.medium = medium
        medium.keep_records = True

    def progress(self, done: int, total: int) -> None:
        del total
        medium = self.medium
        if medium is None or self.t0 is not None:
            return
        sensor = layout.sensor_id(1)  # on the wire or overwritten: its request is t0
        self.t0 = next((r.request for r in medium.records if r.arbitration_id == sensor), None)
        if self.t0 is not None and not self.keep:
            medium.keep_records = False
            medium.records.clear()


def command_delays(capture: Path, t0: float, dt: float, n: int, cycles: int) -> CommandDelays:
    """Each command's delay from its cycle's start, its cycle from the frame's Cycle byte
    (mod 256, unwrapped near the cycle it arrived in)."""
    frames = read_capture(capture)
    ids = frames.arbitration_id
    first = layout.command_id(1)
    sel = np.flatnonzero((ids >= first) & (ids < first + n))
    delays, on_time = [], 0
    for i in sel.tolist():
        ts = float(frames.timestamp[i])
        near = math.floor((ts - t0) / dt + 1e-9)
        cycle = layout.unwrap_cycle(frames.data[i][2], 8, near)
        if not 0 <= cycle < cycles:
            continue
        delay = ts - (t0 + cycle * dt)
        delays.append(delay)
        on_time += delay <= DEADLINE_FRACTION * dt + 1e-9
    return CommandDelays(expected=cycles * n, arrived=len(delays), on_time=on_time,
                         delay=Spread.of(delays))


def run_point(case: str, setting: BusSetting, diagnostics: bool, *,
              scenario: Scenario | None = None, keep_records: bool = False
              ) -> tuple[StudyPoint, list[FrameRecord], Trace]:
    """One timed run; a run that fails (a runaway's out-of-range signal) is a result too."""
    scenario = scenario or scenario_at(case, end=CASE_END_S[case])
    recorder = _Recorder(keep=keep_records)
    t_wall = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        capture = Path(tmp) / "capture.log"
        error = None
        try:
            run = run_timed(scenario, capture, options=setting.options,
                            diagnostics=diagnostics, setup=recorder.setup,
                            progress=recorder.progress)
        except RunFailed as exc:
            run, error = exc.run, str(exc)
        cycles = run.trace.length
        assert recorder.medium is not None and run.timed is not None
        if recorder.t0 is None:  # the run failed in its first cycle
            recorder.progress(1, 1)
        assert recorder.t0 is not None
        delays = command_delays(capture, recorder.t0, scenario.dt, scenario.n, cycles)
    wall = time.perf_counter() - t_wall
    g = scenario.gains
    metrics = compute_metrics(run.trace, scenario=scenario.name, harness=f"timed {setting.name}",
                              dt=scenario.dt, events=scenario.events,
                              band=(g.theta1, g.theta2), decel=scenario.curve.decel)
    timing = run.plant.timing.summary(scenario.n)
    assert timing.schedule_slips == 0  # virtual time: the plant is never late itself
    point = StudyPoint(case=case, bus=setting.name, spec=setting.spec, diagnostics=diagnostics,
                       dt_s=scenario.dt, planned_cycles=scenario.steps, cycles=cycles,
                       error=error, metrics=metrics, timing=timing, timed=run.timed,
                       delays=delays, wall_s=wall,
                       tracking=Tracking.of(run.trace, scenario.dt, TRACK_FROM_S[case]))
    records = list(recorder.medium.records) if keep_records else []
    return point, records, run.trace


# -- the matrix ------------------------------------------------------------------------

def run_matrix(out: Path, buses: Sequence[BusSetting] = BUSES,
               cases: Sequence[str] = ("case1", "case2"), end: float | None = None
               ) -> list[StudyPoint]:
    """Every (case, bus, diagnostics) point, saved as it completes (a rerun resumes)."""
    out.mkdir(parents=True, exist_ok=True)
    path = out / "matrix.json"
    done = {(p.case, p.bus, p.diagnostics): p for p in load_points(path)}
    for case in cases:
        for setting in buses:
            for diagnostics in (True, False):
                key = (case, setting.name, diagnostics)
                if key in done:
                    continue
                scenario = scenario_at(case, end=end or CASE_END_S[case])
                point, _, _ = run_point(case, setting, diagnostics, scenario=scenario)
                done[key] = point
                print(f"{case:6} {setting.name:12} diag={diagnostics!s:5} "
                      f"misses/cycle {point.misses_per_cycle:.2f}, {point.cycles} cycles, "
                      f"{point.wall_s:.0f} s{'  ' + point.error if point.error else ''}",
                      flush=True)
                write_json(path, [p.to_json() for p in done.values()])
    return list(done.values())


def load_points(path: Path) -> list[StudyPoint]:
    if not path.exists():
        return []
    return [StudyPoint.from_json(d) for d in strict_loads(path.read_text())]


def _fmt(value: float | None, scale: float = 1.0, digits: int = 3) -> str:
    return "never" if value is None else f"{value * scale:.{digits}g}"


def _worst(values: list[float | None] | None) -> float | None:
    if not values or None in values:
        return None
    return max(v for v in values if v is not None)


def _delay(d: Spread) -> str:
    return "-" if not d.samples else f"{d.p50_us:.0f} / {d.p99_us:.0f} / {d.max_us:.0f}"


def bus_table(points: Sequence[StudyPoint]) -> str:
    """What each bus does to the commands: frame time, load, misses, lateness, delays."""
    by = {(p.case, p.bus, p.diagnostics): p for p in points}
    lines = ["| bus | frame µs | diag | load % | misses/cycle case 1 / 2 | late/cycle case 1 / 2 "
             "| command delay p50 / p99 / max µs (case 1) | arrived / on time (case 1) |",
             "|---|---|---|---|---|---|---|---|"]
    for b in BUSES:
        for diag in (True, False):
            one, two = by.get(("case1", b.name, diag)), by.get(("case2", b.name, diag))
            if one is None or two is None:
                continue
            frames = sum(two.timed.frames_per_id.values())
            frame = "-" if not two.timed.bitrate or not frames else \
                f"{1e6 * two.timed.busy_s / frames:.0f}"
            load = "-" if one.timed.bus_load is None else f"{100 * one.timed.bus_load:.1f}"
            lines.append(
                f"| {b.name} | {frame if diag else ''} | {'yes' if diag else 'no'} | {load} | "
                f"{one.misses_per_cycle:.2f} / {two.misses_per_cycle:.2f} | "
                f"{one.late_per_cycle:.2f} / {two.late_per_cycle:.2f} | {_delay(one.delays.delay)} "
                f"| {one.delays.arrived} / {one.delays.on_time} of {one.delays.expected} |")
    return "\n".join(lines)


def _outcome(p: StudyPoint) -> tuple[str, ...]:
    """The control outcome cells of a point (the bus is not in them, to group equal rows)."""
    windows = ("start",) if p.case == "case1" else ("adhesion recovered",)
    cells: list[str] = []
    for label in windows:
        w = p.window(label)
        cells += ["-", "-"] if w is None else \
            [_fmt(w.settle_time), f"{_fmt(w.rms_error_kmh)} / {_fmt(w.max_error_kmh)}"]
    cells.append(f"{_fmt(p.tracking.rms_kmh)} / {_fmt(p.tracking.max_kmh)}")
    cells.append(_fmt(_worst(p.metrics.max_abs_dl_m), 100))
    cells.append(f"stopped at {p.cycles * p.dt_s * 1e3:.0f} ms" if p.error else
                 f"{p.cycles * p.dt_s:g} s")
    return tuple(cells)


def outcome_table(points: Sequence[StudyPoint], case: str) -> str:
    """What the bus does to the train; buses whose rows are equal share one."""
    settle = "settle s" if case == "case1" else "settle after recovery s"
    errors = "RMS / max km/h after it"
    lines = [f"| bus | diag | {settle} | {errors} | RMS / max \\|v − v*\\| km/h from "
             f"{TRACK_FROM_S[case]:g} s | max \\|Δl\\| cm | ran |", "|---|---|---|---|---|---|---|"]
    groups: list[tuple[tuple[str, ...], list[str]]] = []
    for b in BUSES:
        rows = {d: next((p for p in points if p.case == case and p.bus == b.name
                         and p.diagnostics == d), None) for d in (True, False)}
        if rows[True] is None or rows[False] is None:
            continue
        same = _outcome(rows[True]) == _outcome(rows[False])  # type: ignore[arg-type]
        for d in ((None,) if same else (True, False)):
            p = rows[True if d is None else d]
            assert p is not None
            key = (("both" if d is None else ("yes" if d else "no")), *_outcome(p))
            if groups and groups[-1][0] == key:
                groups[-1][1].append(b.name)
            else:
                groups.append((key, [b.name]))
    for key, names in groups:
        label = names[0] if len(names) == 1 else f"{names[0]} … {names[-1]} ({len(names)} buses)"
        lines.append(f"| {label} | " + " | ".join(key) + " |")
    return "\n".join(lines)


def matrix_tables(points: Sequence[StudyPoint]) -> str:
    """The markdown tables of docs/interface.md."""
    lines = ["What each bus does to the commands (frame µs: mean time one frame takes on "
             "the wire, intermission included):", "", bus_table(points), ""]
    for case in ("case1", "case2"):
        lines += [f"**{case}** (cut at {CASE_END_S[case]:g} s): what it does to the train", "",
                  outcome_table(points, case), ""]
    lines += ["Each run is `hil run CASE --end END --bus SPEC` (`--no-diag` where diag is "
              "no), as `tools/bus_cycle_study.py matrix` runs it, with SPEC:", "",
              "| bus | SPEC |", "|---|---|"]
    lines += [f"| {b.name} | `{b.spec}` |" for b in BUSES]
    return "\n".join(lines)


# -- the shortest cycle ----------------------------------------------------------------

@dataclass(frozen=True)
class AnalysedCycle:
    """`bus.rta`'s shortest feasible cycle for one frame set and one verdict."""

    label: str
    diagnostics: bool
    steady: bool  # without PLANT_Control / PLANT_RunInfo (their bursts at state changes)
    verdict: str  # "every frame" or "the actuation chain"
    deadline_fraction: float | None
    cycle_ms: float | None
    command: str

    def to_json(self) -> JsonDict:
        return fields_json(self)


def _chain_ok(report: Report) -> bool:
    """The sensor, state and command frames meet their deadlines (diagnostics may not)."""
    return all(m.ok for m in report.messages if m.name.startswith(ACTUATION_CHAIN))


def analysed_cycles(bitrate: int = STUDY_BITRATE) -> list[AnalysedCycle]:
    """Davis et al.'s analysis, worst-case stuffing, error-free: with and without the
    diagnostics, steady running and with the start/stop bursts, deadline T and 0.8·T."""
    out = []
    for diagnostics in (False, True):
        for steady in (True, False):
            for fraction in (None, DEADLINE_FRACTION):
                verdicts: list[tuple[str, Callable[[Report], bool] | None]] = [
                    ("every frame", None)]
                if diagnostics and fraction is not None:
                    verdicts.append(("the actuation chain", _chain_ok))
                for verdict, accept in verdicts:
                    args = argparse.Namespace(case="case1", cycle_ms=None,
                                              no_diag=not diagnostics, steady=steady,
                                              deadline_fraction=fraction, fd=False)

                    def build(c: Fraction, args: argparse.Namespace = args) -> Any:
                        return message_set(args, c)

                    cycle = shortest_feasible_cycle(build, bitrate, low_s=1e-4, high_s=0.1,
                                                    resolution_s=1e-5, accept=accept)
                    flags = [f for f, on in (("--no-diag", not diagnostics),
                                             ("--steady", steady)) if on]
                    if fraction is not None:
                        flags.append(f"--deadline-fraction {fraction:g}")
                    command = (" ".join(["hil feasibility case1 --bitrate", str(bitrate),
                                         *flags, "--shortest"])
                               if accept is None else "tools/bus_cycle_study.py shortest")
                    out.append(AnalysedCycle(
                        label=f"{'diag' if diagnostics else 'no diag'}, "
                              f"{'steady' if steady else 'with start/stop bursts'}, "
                              f"deadline {'T' if fraction is None else f'{fraction:g}·T'}",
                        diagnostics=diagnostics, steady=steady, verdict=verdict,
                        deadline_fraction=fraction,
                        cycle_ms=None if cycle is None else float(cycle * 1000),
                        command=command))
    return out


@dataclass(frozen=True)
class EmulatedCycle:
    """The timed bus's shortest cycle with no command late over `cycles` cycles."""

    bitrate: int
    diagnostics: bool
    cycles: int
    cycle_us: int  # the shortest period found (whole µs, to `resolution_us`)
    resolution_us: int
    checked_us: list[int]  # periods above it also checked: no miss at any
    misses_below: int  # deadline misses one step below
    bisected_us: int  # where the bisection ended (the bus is not quite monotone in dt)
    late_above_bisected_us: list[int]  # periods above that with a command late after all

    def to_json(self) -> JsonDict:
        return fields_json(self)


@dataclass(frozen=True)
class Emulated:
    """Case 1 on the timed bus at one period: the commands that missed their instant."""

    dt_us: int
    misses: int  # deadline misses: the command late or never there, the last one held
    cycles: int  # completed (fewer: held commands ran the law away)
    error: str | None

    @property
    def per_cycle(self) -> float:
        return self.misses / max(self.cycles, 1)

    def to_json(self) -> JsonDict:
        return fields_json(self)


def emulated(dt_us: int, bitrate: int, diagnostics: bool, cycles: int) -> Emulated:
    """Case 1 over `cycles` cycles at `dt_us` with α1 at 90 % of the discrete-time bound,
    so that only the bus can run the law away."""
    dt = dt_us * 1e-6
    scenario = scenario_at("case1", dt=dt, end=cycles * dt)
    scenario = scenario_at("case1", dt=dt, end=cycles * dt, alpha1=stable_alpha1(scenario))
    try:
        run = run_timed(scenario, None, options=TimedBusOptions(bitrate=bitrate),
                        diagnostics=diagnostics)
    except RunFailed as exc:  # held and stale commands can run even these gains away
        run = exc.run
    misses = sum(run.plant.timing.deadline_misses.values())
    if run.error and not misses:
        raise RuntimeError(f"{dt_us} µs: the run failed with no command late: {run.error}")
    return Emulated(dt_us, misses, run.trace.length, run.error)


def emulated_misses(dt_us: int, bitrate: int, diagnostics: bool, cycles: int) -> int:
    return emulated(dt_us, bitrate, diagnostics, cycles).misses


def shortest_emulated_cycle(bitrate: int = STUDY_BITRATE, diagnostics: bool = False, *,
                            cycles: int = 200, low_us: int = 1000, high_us: int = 20_000,
                            resolution_us: int = 10, confirm: int = 5) -> EmulatedCycle:
    """Bisection on the period (whole µs) for the shortest with no command late, then
    upwards until `confirm` periods in a row above it are clean too (the bus is not quite
    monotone in dt: the stuff bits follow the payloads, the diagnostics' blocking the
    phase of the cycles)."""
    if emulated_misses(high_us, bitrate, diagnostics, cycles):
        raise ValueError(f"commands miss even at {high_us} µs")
    low, high = low_us, high_us
    while high - low > resolution_us:
        middle = (low + high) // 2
        if emulated_misses(middle, bitrate, diagnostics, cycles):
            low = middle
        else:
            high = middle
    bisected, late_above = high, []
    checked: list[int] = []
    while len(checked) < confirm:  # `confirm` clean periods in a row above, else move up
        dt = high + resolution_us * (len(checked) + 1)
        if emulated_misses(dt, bitrate, diagnostics, cycles):
            late_above.append(dt)
            high, checked = dt, []
        else:
            checked.append(dt)
    return EmulatedCycle(bitrate=bitrate, diagnostics=diagnostics, cycles=cycles,
                         cycle_us=high, resolution_us=resolution_us, checked_us=checked,
                         misses_below=emulated_misses(high - resolution_us, bitrate,
                                                      diagnostics, cycles),
                         bisected_us=bisected, late_above_bisected_us=late_above)


def miss_scan(bitrate: int, diagnostics: bool, periods_us: Sequence[int], cycles: int
              ) -> list[Emulated]:
    """`emulated` over a range of periods."""
    return [emulated(dt, bitrate, diagnostics, cycles) for dt in periods_us]


# -- Table 2's gains at that cycle -----------------------------------------------------

@dataclass(frozen=True)
class GainsRun:
    """A case at a period: which gains, which harness, and what came of it."""

    case: str
    label: str
    harness: str  # "reference" or the bus
    window: str  # the metrics window the settle and errors are of (case 2: after recovery)
    dt_s: float
    alpha1: float
    stability_ratio: float  # (α1(n + a0) + k)·dt / 2
    error: str | None  # runaway or the out-of-range signal that stopped it
    ran_s: float
    settle_s: float | None
    rms_kmh: float | None
    max_kmh: float | None
    max_abs_dl_cm: float | None
    max_brake_demand_mps2: float | None
    misses_per_cycle: float | None  # None: the bus-free reference has no deadline
    command: str

    def to_json(self) -> JsonDict:
        return fields_json(self)


def _gains_row(case: str, label: str, harness: str, scenario: Scenario, trace: Trace,
               error: str | None, misses: float | None, command: str) -> GainsRun:
    g = scenario.gains
    m = compute_metrics(trace, scenario=scenario.name, harness=harness, dt=scenario.dt,
                        events=scenario.events, band=(g.theta1, g.theta2),
                        decel=scenario.curve.decel)
    w = m.windows[-1] if m.windows else None
    return GainsRun(case=case, label=label, harness=harness,
                    window="-" if w is None else w.label, dt_s=scenario.dt, alpha1=g.alpha1,
                    stability_ratio=stability_ratio(g, scenario.n, scenario.dt,
                                                    scenario.switches),
                    error=error, ran_s=trace.length * scenario.dt,
                    settle_s=None if w is None else w.settle_time,
                    rms_kmh=None if w is None else w.rms_error_kmh,
                    max_kmh=None if w is None else w.max_error_kmh,
                    max_abs_dl_cm=None if _worst(m.max_abs_dl_m) is None
                    else 100 * (_worst(m.max_abs_dl_m) or 0.0),
                    max_brake_demand_mps2=_worst(m.max_brake_demand_decel_mps2),
                    misses_per_cycle=misses, command=command)


def gains_at(dt_us: int, bitrate: int = STUDY_BITRATE
             ) -> tuple[list[GainsRun], dict[str, Trace]]:
    """Case 1 at `dt_us` with Table 2's gains and with α1 at 90 % of the bound, bus-free
    and on the timed bus; case 2 with the lowered α1; each case at 1 ms on the ideal bus
    for comparison."""
    dt = dt_us * 1e-6
    rows, traces = [], {}
    setting = BusSetting(rate_name(bitrate), TimedBusOptions(bitrate=bitrate))
    for case in ("case1", "case2"):
        end = 2.0 if case == "case1" else CASE_END_S[case]
        paper = scenario_at(case, dt=dt, end=end)
        capped = scenario_at(case, dt=dt, end=end, alpha1=round(stable_alpha1(paper), 2))
        runs = [("Table 2", paper)] if case == "case1" else []
        runs.append((f"α1 at {MARGIN:.0%} of the bound", capped))
        for label, scenario in runs:
            toml = f"{case} with run.dt = {dt:g}, controller.alpha1 = {scenario.gains.alpha1:g}"
            try:
                trace, error = run_reference(scenario), None
            except RunawayError as exc:
                assert exc.trace is not None
                trace, error = exc.trace, str(exc)
            rows.append(_gains_row(case, label, "reference", scenario, trace, error, None,
                                   f"hil reference ({toml})"))
            traces[f"{case}, {label}, reference"] = trace
            for diagnostics in (False, True):
                point, _, trace = run_point(case, setting, diagnostics, scenario=scenario)
                rows.append(_gains_row(
                    case, label, f"simcan {setting.name}{'' if diagnostics else ' no diag'}",
                    scenario, trace, point.error, point.misses_per_cycle,
                    f"hil run ({toml}) --bus {setting.spec}"
                    + ("" if diagnostics else " --no-diag")))
                if not diagnostics:
                    traces[f"{case}, {label}, {setting.name}"] = trace
        ideal = scenario_at(case, end=end)
        point, _, trace = run_point(case, BUSES[0], False, scenario=ideal)
        rows.append(_gains_row(case, "Table 2 at 1 ms", "simcan ideal", ideal, trace,
                               point.error, 0.0, f"hil run {case} --end {end:g} --no-diag"))
        traces[f"{case}, Table 2 at 1 ms, ideal"] = trace
    return rows, traces


def shortest_tables(analysed: Sequence[AnalysedCycle], emulated: Sequence[EmulatedCycle]
                    ) -> str:
    """The shortest cycle at 500 kbit/s: the analysis' rows, then the emulation's."""
    lines = ["| frame set | verdict | shortest cycle ms | command |", "|---|---|---|---|"]
    lines += [f"| {a.label} | {a.verdict} | {_fmt(a.cycle_ms, digits=4)} | `{a.command}` |"
              for a in analysed]
    lines += ["", "| emulated, case 1 | shortest cycle µs | commands late one step below "
              "| checked clean above µs |", "|---|---|---|---|"]
    lines += [f"| {'with' if e.diagnostics else 'no'} diagnostics, {e.cycles} cycles, "
              f"{e.resolution_us} µs steps | {e.cycle_us} | {e.misses_below} | "
              f"{', '.join(str(c) for c in e.checked_us)} |" for e in emulated]
    return "\n".join(lines)


def gains_table(rows: Sequence[GainsRun]) -> str:
    """The cases at the shortest cycle: Table 2's gains against α1 at 90 % of the bound."""
    lines = ["| case | gains | α1 1/s | ratio | harness | dt ms | window | settle s "
             "| RMS / max km/h | max \\|Δl\\| cm | misses/cycle | stopped |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(
            f"| {r.case} | {r.label} | {r.alpha1:g} | {r.stability_ratio:.3f} | {r.harness} | "
            f"{r.dt_s * 1e3:g} | {r.window} | {_fmt(r.settle_s)} | {_fmt(r.rms_kmh)} / "
            f"{_fmt(r.max_kmh)} | {_fmt(r.max_abs_dl_cm)} | "
            f"{'-' if r.misses_per_cycle is None else f'{r.misses_per_cycle:.3g}'} | "
            f"{(r.error or '-').replace('|', chr(92) + '|')} |")
    return "\n".join(lines)


# -- figures ---------------------------------------------------------------------------

def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plt.rcParams.update({"font.size": 10, "axes.grid": True, "grid.alpha": 0.3})
    return plt


def figure_matrix(points: Sequence[StudyPoint], out: Path) -> Path:
    """What each bus does to the commands (case 1; case 2's bus behaves the same) and to
    the train (both cases): commands per cycle on time / late / never there, their delay,
    max |Δl| and max |v − v*|."""
    plt = _plt()
    names = [b.name for b in BUSES]
    x = np.arange(len(names))
    fig, axes = plt.subplots(2, 2, figsize=(13, 9), sharex=True)
    ax = axes[0, 0]
    for shift, diag, hatch in ((-0.2, False, ""), (0.2, True, "//")):
        rows = points_for(points, "case1", diag, names)
        c = np.array([max(p.cycles, 1) if p else 1 for p in rows], dtype=float)
        on = np.array([p.delays.on_time if p else 0 for p in rows]) / c
        late = np.array([p.delays.late if p else 0 for p in rows]) / c
        never = np.array([p.delays.never if p else 0 for p in rows]) / c
        kw = {"width": 0.38, "hatch": hatch, "edgecolor": "k", "linewidth": 0.4}
        ax.bar(x + shift, on, color="C2", **kw)
        ax.bar(x + shift, late, bottom=on, color="C1", **kw)
        ax.bar(x + shift, never, bottom=on + late, color="0.75", **kw)
    ax.set_title("case 1: the 6 commands of a cycle (left bar no diagnostics, right with)")
    ax.set_ylabel("commands per cycle")
    ax.set_ylim(0, 8.2)
    ax.legend([plt.Rectangle((0, 0), 1, 1, color=c) for c in ("C2", "C1", "0.75")],
              ["by the actuation instant", "after it (ignored, last one held)",
               "never reached the plant (overwritten)"], loc="upper center", fontsize=8,
              ncol=2)
    ax = axes[0, 1]
    for shift, diag, colour in ((-0.1, False, "C0"), (0.1, True, "C3")):
        rows = points_for(points, "case1", diag, names)
        for i, p in enumerate(rows):
            d = None if p is None else p.delays.delay
            if d is None or not d.samples:
                continue
            assert d.p50_us is not None and d.max_us is not None
            ax.plot([x[i] + shift] * 2, [d.p50_us / 1e3, d.max_us / 1e3], color=colour, lw=2)
            ax.plot(x[i] + shift, d.p50_us / 1e3, "o", color=colour, ms=5)
    ax.plot([], [], "o-", color="C0", label="no diagnostics")
    ax.plot([], [], "o-", color="C3", label="with diagnostics")
    ax.axhline(DEADLINE_FRACTION, color="k", lw=1, ls=":")
    ax.annotate("actuation instant, 0.8 ms", (len(names) - 1, DEADLINE_FRACTION),
                textcoords="offset points", xytext=(-110, -12), fontsize=8)
    ax.set_title("case 1: delay of the commands that reached the plant\n(dot p50, bar up to "
                 "the max; none reached it where nothing is drawn)", fontsize=10)
    ax.set_ylabel("from the cycle start, ms")
    ax.set_ylim(0, 6.8)
    ax.legend(loc="upper right", fontsize=8)
    styles = {("case1", True): ("C0", "o", "-"), ("case1", False): ("C0", "s", "--"),
              ("case2", True): ("C3", "o", "-"), ("case2", False): ("C3", "s", "--")}
    panels = [(axes[1, 0], "max |Δl|, cm (band ±1 cm dotted)",
               lambda p: None if _worst(p.metrics.max_abs_dl_m) is None
               else 100 * (_worst(p.metrics.max_abs_dl_m) or 0.0)),
              (axes[1, 1], "max |v − v*|, km/h (case 1 from 0.1 s, case 2 from 3.5 s)",
               lambda p: p.tracking.max_kmh)]
    for ax, title, get in panels:
        for (case, diag), (colour, marker, line) in styles.items():
            rows = points_for(points, case, diag, names)
            y = np.array([np.nan if p is None or (v := get(p)) is None else v for p in rows],
                         dtype=float)
            ax.plot(x, y, color=colour, marker=marker, linestyle=line, ms=6,
                    label=f"{case}, {'with' if diag else 'no'} diagnostics")
        ax.set_title(title)
        ax.set_yscale("log")
    axes[1, 0].axhline(1.0, color="k", lw=1, ls=":")
    stopped = [i for i, p in enumerate(points_for(points, "case1", False, names))
               if p is not None and p.error]
    for i in stopped:
        for ax in axes[1]:
            ax.axvspan(x[i] - 0.4, x[i] + 0.4, color="C3", alpha=0.08)
        axes[1, 1].annotate("stopped at\n51 ms:\nlaw ran\naway", (x[i], 0.05), ha="center",
                            fontsize=8, color="C3")
    axes[1, 1].legend(loc="center left", fontsize=8)
    for ax in axes[1]:
        ax.set_xticks(x, names, rotation=30, ha="right")
    fig.suptitle("The paper's 1 ms cycle on CAN (simcan, n = 6): classic 125k..1M, CAN FD "
                 "nominal/data rate; the plant applies what is in at 0.8 ms, else holds")
    fig.tight_layout()
    path = out / "bus-cycle-matrix.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def points_for(points: Sequence[StudyPoint], case: str, diag: bool, names: Sequence[str]
               ) -> list[StudyPoint | None]:
    by = {p.bus: p for p in points if p.case == case and p.diagnostics == diag}
    return [by.get(b) for b in names]


KIND_COLOURS = {"sensor": "C0", "state": "C2", "command": "C3", "diag": "C7",
                "control": "C4", "run info": "C4", "status": "C5"}


def _kind(frame_id: int) -> str:
    for kind, base in (("sensor", layout.sensor_id(1)), ("state", layout.state_id(1)),
                       ("command", layout.command_id(1)), ("diag", layout.diag_id(1)),
                       ("status", layout.status_id(1))):
        if base <= frame_id < base + layout.MAX_CARRIAGES:
            return kind
    return "control" if frame_id == layout.CONTROL_ID else "run info"


def figure_timeline(records_by_bus: dict[str, tuple[list[FrameRecord], float, float]],
                    out: Path, first_cycle: int, cycles: int = 3) -> Path:
    """Which frames get the bus over a few cycles: one row per node, a bar per frame on
    the wire, a cross where a waiting frame was overwritten by its next cycle's."""
    plt = _plt()
    fig, axes = plt.subplots(len(records_by_bus), 1, figsize=(13, 3.2 * len(records_by_bus)),
                             sharex=True)
    axes = np.atleast_1d(axes)
    nodes = ["PLANT", *(layout.ecu_node(k) for k in range(1, 7))]
    for ax, (title, (records, t0, dt)) in zip(axes, records_by_bus.items(), strict=True):
        lo, hi = t0 + first_cycle * dt, t0 + (first_cycle + cycles) * dt
        for r in records:
            if r.end < lo or r.start > hi or r.node not in nodes:
                continue
            y = nodes.index(r.node)
            colour = KIND_COLOURS[_kind(r.arbitration_id)]
            if r.outcome == "overwritten":
                ax.plot([(r.start - lo) * 1e3], [y], marker="x", color=colour, ms=5)
            elif r.outcome == "ok":
                ax.barh(y, (r.end - r.start) * 1e3, left=(r.start - lo) * 1e3, height=0.7,
                        color=colour, edgecolor="k", linewidth=0.3)
        for c in range(cycles + 1):
            ax.axvline(c * dt * 1e3, color="k", lw=1)
            if c < cycles:
                ax.axvline((c + DEADLINE_FRACTION) * dt * 1e3, color="r", lw=1, ls="--")
        ax.set_yticks(range(len(nodes)), nodes)
        ax.invert_yaxis()
        ax.set_title(title, fontsize=10)
    axes[-1].set_xlabel(f"ms from the start of cycle {first_cycle} (black: cycle starts, "
                        "red dashed: actuation instants at 0.8·dt)")
    handles = [plt.Rectangle((0, 0), 1, 1, color=c) for c in
               ("C0", "C2", "C3", "C7")]
    labels = ["PLANT_Sensor", "ECU_State", "ECU_Command", "ECU_Diag"]
    handles.append(plt.Line2D([], [], marker="x", color="k", ls=""))
    labels.append("overwritten while waiting")
    fig.legend(handles, labels, loc="upper center", fontsize=9, ncol=5)
    fig.tight_layout(rect=(0, 0, 1, 0.97))
    path = out / "bus-cycle-timeline.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def figure_shortest(scan: dict[str, list[Emulated]], analysed: Sequence[AnalysedCycle],
                    shortest: Sequence[EmulatedCycle], out: Path) -> Path:
    """Commands missing their instant per cycle against the period at 500 kbit/s, with the
    analysis' and the emulation's shortest cycles."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(11, 4.8))
    for (label, rows), colour in zip(scan.items(), ("C0", "C3"), strict=False):
        x = np.array([e.dt_us / 1e3 for e in rows])
        y = np.array([e.per_cycle for e in rows])
        away = np.array([e.error is not None for e in rows])
        ax.plot(x, y, color=colour, lw=1, label=f"emulated, {label}")
        ax.plot(x[~away], y[~away], ".", color=colour, ms=7)
        ax.plot(x[away], y[away], "x", color=colour, ms=7)
    ax.plot([], [], "kx", label="run stopped: held commands ran the law away")
    top = 6.0
    chain = [a for a in analysed if a.steady and a.deadline_fraction == DEADLINE_FRACTION
             and a.cycle_ms is not None and not a.diagnostics]
    for a in chain[:1]:
        assert a.cycle_ms is not None
        ax.axvline(a.cycle_ms, color="k", ls="--", lw=1.2)
        ax.annotate(f"analysis, commands by 0.8·T\n(worst-case stuffing): {a.cycle_ms:.2f} ms",
                    (a.cycle_ms, top * 0.85), xytext=(4, 0), textcoords="offset points",
                    fontsize=8)
    period = [a for a in analysed if a.steady and a.deadline_fraction is None
              and a.cycle_ms is not None and not a.diagnostics]
    for a in period[:1]:
        assert a.cycle_ms is not None
        ax.axvline(a.cycle_ms, color="0.5", ls="--", lw=1)
        ax.annotate(f"analysis, deadline T:\n{a.cycle_ms:.2f} ms", (a.cycle_ms, top * 0.93),
                    xytext=(-4, 0), textcoords="offset points", fontsize=8, ha="right",
                    color="0.4")
    ax.annotate("(Table 2's gains need dt < 2.28 ms, left of this plot)", (3.0, 0.3),
                fontsize=8, color="C2")
    for e, colour, frac in zip(shortest, ("C0", "C3"), (0.7, 0.55), strict=False):
        ax.axvline(e.cycle_us / 1e3, color=colour, ls="-", lw=1.5, alpha=0.6)
        ax.annotate(f"emulated, {'with' if e.diagnostics else 'no'} diagnostics: "
                    f"{e.cycle_us / 1e3:.2f} ms", (e.cycle_us / 1e3, top * frac),
                    xytext=(4, 0),
                    textcoords="offset points", fontsize=8, color=colour)
    ax.set_xlabel("control cycle dt, ms")
    ax.set_ylabel("commands missing their instant per cycle (of 6)")
    ax.set_ylim(-0.1, top + 0.2)
    ax.set_title("Classic CAN at 500 kbit/s: the shortest cycle at which every command "
                 "makes its 0.8·dt instant\n(case 1, 200 cycles per point, α1 at 90 % of "
                 "the discrete-time bound)", fontsize=10)
    ax.legend(loc="lower left", bbox_to_anchor=(0.0, 0.12), fontsize=8)
    fig.tight_layout()
    path = out / "bus-cycle-shortest.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def figure_gains(traces: dict[str, Trace], dt_ms: float, out: Path) -> Path:
    """The cases at the shortest cycle on 500 kbit/s: Table 2's gains against α1 at 90 %
    of the bound, next to the paper's 1 ms on the ideal bus. Case 1: the velocities over
    the first 0.5 s; case 2: v − v* around the adhesion loss."""
    plt = _plt()
    capped = f"α1 at {MARGIN:.0%} of the bound"
    top = [("case1, Table 2, 500k", f"Table 2 at {dt_ms:g} ms, 500 kbit/s"),
           (f"case1, {capped}, 500k", f"{capped} at {dt_ms:g} ms, 500 kbit/s"),
           ("case1, Table 2 at 1 ms, ideal", "Table 2 at 1 ms, ideal bus")]
    bottom = [(f"case2, {capped}, 500k", f"{capped} at {dt_ms:g} ms, 500 kbit/s"),
              ("case2, Table 2 at 1 ms, ideal", "Table 2 at 1 ms, ideal bus")]
    fig = plt.figure(figsize=(14, 7.5))
    grid = fig.add_gridspec(2, 6)
    upper = [fig.add_subplot(grid[0, 2 * i:2 * i + 2]) for i in range(3)]
    lower = [fig.add_subplot(grid[1, 3 * i:3 * i + 3]) for i in range(2)]
    for ax, (key, title) in zip(upper, top, strict=True):
        tr = traces[key].view()
        for i in range(tr.n):
            ax.plot(tr.t, tr.v[:, i] * 3.6, lw=1, label=f"carriage {i + 1}")
        ax.plot(tr.t, tr.v_ref * 3.6, "k--", lw=1, label="v*")
        ax.set_title(f"case 1, {title}", fontsize=9)
        ax.set_xlim(0, 0.5)
        ax.set_ylim(80, 100)
        ax.set_xlabel("t, s")
        if tr.length and tr.t[-1] < 0.45:  # the run stopped: the law ran away
            ax.annotate(f"stopped after {tr.length} cycles ({tr.length * dt_ms:.0f} ms):\n"
                        "a sensor velocity beyond ±52.4 m/s", (0.05, 96), fontsize=9,
                        color="C3")
    upper[0].set_ylabel("v, km/h")
    upper[2].legend(loc="upper right", fontsize=7, ncol=2)
    for ax, (key, title) in zip(lower, bottom, strict=True):
        tr = traces[key].view()
        err = (tr.v - tr.v_ref[:, None]) * 3.6
        for i in range(tr.n):
            ax.plot(tr.t, err[:, i], lw=1)
        ax.axvspan(3.5, 4.5, color="0.9", zorder=0)
        ax.set_xlim(3.3, 5.0)
        ax.set_title(f"case 2, {title}", fontsize=9)
        ax.set_xlabel("t, s (grey: adhesion lost)")
        ax.set_ylim(-2, 2)
    lower[0].set_ylabel("v − v*, km/h (one line per carriage)")
    fig.tight_layout()
    path = out / "bus-cycle-gains.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# -- command line ----------------------------------------------------------------------

def _scan() -> dict[str, list[Emulated]]:
    """Misses per cycle at 500 kbit/s over 3..7 ms in 100 µs steps, 200 cycles each."""
    periods = list(range(3000, 7001, 100))
    out = {}
    for d in (False, True):
        rows = miss_scan(STUDY_BITRATE, d, periods, 200)
        out[f"{'with' if d else 'no'} diagnostics"] = rows
        print(", ".join(f"{e.dt_us}: {e.per_cycle:.2f}{'*' if e.error else ''}"
                        for e in rows), flush=True)
    return out


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("what", choices=["matrix", "shortest", "scan", "gains", "figures",
                                    "tables"])
    p.add_argument("--out", type=Path, default=ROOT / "runs" / "bus-cycle")
    p.add_argument("--figures", type=Path, default=FIGURES)
    p.add_argument("--cases", nargs="+", default=["case1", "case2"])
    p.add_argument("--end", type=float, default=None,
                   help="matrix: cut every run here instead (a smoke run)")
    args = p.parse_args(argv)
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    if args.what == "matrix":
        print(matrix_tables(run_matrix(out, cases=args.cases, end=args.end)))
    elif args.what == "tables":
        print(matrix_tables(load_points(out / "matrix.json")))
        if (out / "shortest.json").exists():
            data = strict_loads((out / "shortest.json").read_text())
            print()
            print(shortest_tables([AnalysedCycle(**a) for a in data["analysed"]],
                                  [EmulatedCycle(**e) for e in data["emulated"]]))
        if (out / "gains.json").exists():
            print()
            print(gains_table([GainsRun(**g) for g in strict_loads(
                (out / "gains.json").read_text())]))
    elif args.what == "shortest":
        analysed = analysed_cycles()
        for a in analysed:
            print(f"analysis {a.label:<48} {a.verdict:<20} "
                  f"{_fmt(a.cycle_ms, digits=4)} ms   ({a.command})")
        shortest = [shortest_emulated_cycle(diagnostics=d) for d in (False, True)]
        for e in shortest:
            print(f"emulation {'diag' if e.diagnostics else 'no diag'}: {e.cycle_us} µs "
                  f"(no command late over {e.cycles} cycles; {e.misses_below} late at "
                  f"{e.cycle_us - e.resolution_us} µs)")
        write_json(out / "shortest.json", {"analysed": analysed, "emulated": shortest,
                                           "scan": _scan()})
    elif args.what == "scan":  # the scan again, the bisection kept
        data = strict_loads((out / "shortest.json").read_text())
        data["scan"] = _scan()
        write_json(out / "shortest.json", data)
    elif args.what == "gains":
        shortest = strict_loads((out / "shortest.json").read_text())
        dt_us = max(e["cycle_us"] for e in shortest["emulated"])
        rows, traces = gains_at(dt_us)
        for r in rows:
            print(f"{r.case} {r.label:<26} {r.harness:<22} dt {r.dt_s * 1e3:g} ms α1 {r.alpha1:g} "
                  f"ratio {r.stability_ratio:.3f}: settle {_fmt(r.settle_s)} s, rms "
                  f"{_fmt(r.rms_kmh)}, max {_fmt(r.max_kmh)} km/h, |Δl| "
                  f"{_fmt(r.max_abs_dl_cm)} cm, misses/cycle {_fmt(r.misses_per_cycle)}"
                  f"{', ' + r.error if r.error else ''}")
        write_json(out / "gains.json", rows)
        args.figures.mkdir(parents=True, exist_ok=True)
        print(figure_gains(traces, dt_us / 1e3, args.figures))
    else:
        args.figures.mkdir(parents=True, exist_ok=True)
        print(figure_matrix(load_points(out / "matrix.json"), args.figures))
        timelines = {}
        by_name = {b.name: b for b in BUSES}
        for name, diagnostics in (("500k", True), ("1M", False), ("FD 1M/8M", False),
                                  ("FD 1M/8M", True)):
            setting = by_name[name]
            scenario = scenario_at("case1", end=0.02)
            _, records, _ = run_point("case1", setting, diagnostics, scenario=scenario,
                                      keep_records=True)
            t0 = next(r.request for r in records if r.arbitration_id == layout.sensor_id(1))
            timelines[f"{setting.name} ({setting.spec}), "
                      f"{'with' if diagnostics else 'no'} diagnostics"] = \
                (records, t0, scenario.dt)
        print(figure_timeline(timelines, args.figures, first_cycle=11, cycles=2))
        if (out / "shortest.json").exists():
            data = strict_loads((out / "shortest.json").read_text())
            analysed = [AnalysedCycle(**a) for a in data["analysed"]]
            shortest = [EmulatedCycle(**e) for e in data["emulated"]]
            scan = {k: [Emulated(**e) for e in v] for k, v in data["scan"].items()}
            print(figure_shortest(scan, analysed, shortest, args.figures))
    return 0


if __name__ == "__main__":
    sys.exit(main())
