"""The runaway detector every harness shares: stop at the first state that is not physical.

A run whose law is unstable for its period (ecu.stability) grows without bound and would
end in inf and NaN. Each harness calls `RunawayCheck` once per step with the state the
step produced; it raises `RunawayError` naming the time, the carriage and the cause at the
first step whose new state is non-finite or leaves the physical range. The range is wide
on purpose, so that no physical transient meets it:
- speed: |v| below 2 × the highest initial speed (train or curve) + 10 m/s; a train that
  brakes cannot legitimately double its speed, nor reverse that fast; and below what a
  sensor frame's Velocity carries (`bus.layout.SPEED_MAX`, 52.4 m/s = 189 km/h), which
  is lower for trains that start above 76 km/h: a bus run cannot send such a state, and
  would otherwise stop on the frame ("PLANT_Sensor_4.Velocity: 55.6 outside [...]")
  instead of on the cause, and the reference at another step;
- couplers: |Δl| below 1 m; the band is ±1 cm and a real draw gear travels about 0.1 m
  (case1-dry-rail peaks at 0.37 m; case1-metro, whose initial speeds differ by up to
  8.5 km/h on 80 kN/m couplers, at 0.55 m).
The reference harness checks after recording the step; the bus harnesses check in the
plant's recorder (`hil.harness.lifecycle.plant_for`), where the plant's state is, so the
reference, embedded and processes harnesses stop at the same step with the same message,
as long as the plant takes the commands as they are. It bounds those beyond the
actuators' limits (`plant.node.force_limits`; ±1500 m/s² × mass for ideal actuators):
a law that asks more runs saturated on the bus, and may stop later than the bus-free
reference or not at all (case 1 at 3 ms: the reference runs away at 0.021 s, `hil run
--force` ends with couplers at 11.6 cm; the report counts the bounded commands).
The check reads lists the step has already computed (min, max and a sum over n floats):
about 1 µs of a 110 µs step at n = 6 (docs/performance.md).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from bus.layout import SPEED_MAX
from hil.harness.errors import RunawayError
from hil.results.trace import Trace
from hil.scenario import Scenario

RUNAWAY_SPEED_FACTOR = 2.0  # x the highest initial speed ...
RUNAWAY_SPEED_MARGIN = 10.0  # ... + this many m/s
RUNAWAY_DEFORMATION = 1.0  # m, |Δl| of any coupler


def runaway_speed(scenario: Scenario) -> float:
    """The speed (m/s) beyond which a run of `scenario` counts as running away.

    A train that starts at or beyond what a frame carries (189 km/h) can only run on the
    bus-free reference (a bus run fails on its first sensor frame, naming it): there the
    frame's range is no limit."""
    top = max([abs(v) for v in scenario.v0] + [abs(scenario.curve.v0)])
    physical = RUNAWAY_SPEED_FACTOR * top + RUNAWAY_SPEED_MARGIN
    return physical if top >= SPEED_MAX else min(physical, SPEED_MAX)


def _speed_bound(v_limit: float) -> str:
    """What the speed limit of the message is."""
    if v_limit == SPEED_MAX:
        return "the most a sensor frame's Velocity carries"
    return "2 x the initial top speed + 10 m/s"


def runaway_of(scenario: Scenario, t: float, v: Sequence[float], x: Sequence[float],
               trace: Trace | None = None) -> RunawayError | None:
    """The RunawayError for a plant state out of range, else None: the same test for a
    bus run that stopped (its frames cannot carry a runaway's values)."""
    dl = [x[i] - x[i + 1] - scenario.params.gaps[i] for i in range(len(x) - 1)]
    limit = runaway_speed(scenario)
    if all(math.isfinite(a) and abs(a) < limit for a in v) and all(
            abs(d) < RUNAWAY_DEFORMATION for d in dl):
        return None
    return _runaway(t, 0.0, v, x, dl, limit, trace)


def _runaway(t: float, dt: float, v: Sequence[float], x: Sequence[float],
             dl: Sequence[float], v_limit: float, trace: Trace | None) -> RunawayError:
    """The error naming the first carriage out of range and why: the state after the step
    (at t + dt) for speed, or the period's couplers (at t)."""
    for i, (vi, xi) in enumerate(zip(v, x, strict=True)):
        if not (math.isfinite(vi) and math.isfinite(xi)):
            return RunawayError(t + dt, i + 1, f"non-finite state (v = {vi}, x = {xi})", trace)
    for i, vi in enumerate(v):
        if abs(vi) >= v_limit:
            return RunawayError(t + dt, i + 1, f"|v| = {abs(vi):.4g} m/s exceeds "
                                f"{v_limit:.4g} m/s ({_speed_bound(v_limit)})", trace)
    for i, d in enumerate(dl):
        if not abs(d) < RUNAWAY_DEFORMATION:
            return RunawayError(t, i + 1, f"coupler {i + 1}-{i + 2} deviates {d:.4g} m "
                                f"from nominal (beyond ±{RUNAWAY_DEFORMATION:g} m)", trace)
    raise AssertionError("no state out of range")  # pragma: no cover


class RunawayCheck:
    """The detector of one run: `check(t, v, x, dl)` after the step that starts at t."""

    def __init__(self, scenario: Scenario, trace: Trace | None = None) -> None:
        self.dt = scenario.dt
        self.v_limit = runaway_speed(scenario)
        self.trace = trace

    def check(self, t: float, v: Sequence[float], x: Sequence[float],
              dl: Sequence[float]) -> None:
        """Raise RunawayError if the new state (v, x) or the period's couplers (dl) are out
        of range; NaN fails every comparison but may hide from min/max: the sum catches it."""
        lim = self.v_limit
        if not (-lim < min(v) and max(v) < lim and math.isfinite(sum(v))
                and math.isfinite(sum(x))
                and min(dl) > -RUNAWAY_DEFORMATION and max(dl) < RUNAWAY_DEFORMATION):
            raise self.error(t, v, x, dl)

    def error(self, t: float, v: Sequence[float], x: Sequence[float],
              dl: Sequence[float]) -> RunawayError:
        """The error `check` raises for a state it refuses (the compiled reference loop
        checks the same conditions and names its state here)."""
        return _runaway(t, self.dt, v, x, dl, self.v_limit, self.trace)
