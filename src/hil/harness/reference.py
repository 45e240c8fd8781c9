"""Bus-free reference run: the plant and n controllers stepped in one loop.

Communication is ideal by default. With a quantising `Link` the controllers see
exactly the values the CAN frames would carry (the DBC's resolutions, float32
forces), which is what the bus harnesses are compared against number for number.

A run that runs away (non-finite, or out of the physical range) stops at the first such
step with `RunawayError` holding the trace so far (every row finite): the detector is
`hil.harness.runaway`, which the bus harnesses share.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from itertools import chain
from typing import Protocol

import numpy as np

from ecu.controller import ControlOutput
from hil.harness.runaway import RunawayCheck, runaway_of, runaway_speed
from hil.results.trace import Trace
from hil.scenario import Scenario

__all__ = ["IdealLink", "Link", "run_reference", "runaway_of", "runaway_speed"]


class Link(Protocol):
    """What a transport does to the values it carries."""

    def sensor(self, v: float, x: float) -> tuple[float, float]: ...

    def command(self, u: float) -> float: ...

    def diag(self, phi_hat: float, u1: float, u2: float, u3: float
             ) -> tuple[float, float, float, float]: ...


class IdealLink:
    """Communication without delay or quantisation (the paper's simulation)."""

    def sensor(self, v: float, x: float) -> tuple[float, float]:
        return v, x

    def command(self, u: float) -> float:
        return u

    def diag(self, phi_hat: float, u1: float, u2: float, u3: float
             ) -> tuple[float, float, float, float]:
        return phi_hat, u1, u2, u3


# Trace arrays and the PlantTruth lists that fill them (Trace.record_truth's pairs)
_TRUTH_ROWS = (("v", "v"), ("x", "x"), ("phi", "phi"), ("applied", "applied"),
               ("limited", "limited"), ("dl", "deformation"), ("coupler", "coupler"))
_DIAG_ROWS = ("phi_hat", "u1", "u2", "u3")  # the order of Link.diag
# run_reference unpacks a step's ControlOutputs by column
assert ControlOutput._fields[:5] == ("u", "u1", "u2", "u3", "phi_hat")


class _Rows:
    """The trace's rows, kept a block of steps at a time and written one signal a block.

    `Trace.record` costs a numpy row assignment per signal and step (14 a step, a
    microsecond each at n = 6); here a step appends its truth, demand and diagnostics,
    and `flush` converts each signal's block with one np.fromiter. The values are those
    `record` writes (numpy converts a float, bool or int the same way in both); `flush`
    writes what is pending, so a run that stops (`RunawayError` holds the trace) keeps
    every row it made."""

    BLOCK = 256  # steps per flush

    def __init__(self, trace: Trace, v_ref: Callable[[float], float], dt: float) -> None:
        self.trace, self.v_ref, self.dt = trace, v_ref, dt
        self.start = 0  # the row of the first pending step
        self.truths: list = []
        self.demands: list[Sequence[float]] = []
        self.diags: list[Sequence[Sequence[float]]] = []  # (phi_hat, u1, u2, u3) rows

    def flush(self) -> None:
        truths = self.truths
        if not truths:
            return
        tr, k0 = self.trace, self.start
        k1 = k0 + len(truths)
        rows = slice(k0, k1)

        def put(name: str, values: Iterable[Sequence[float]]) -> None:
            block = getattr(tr, name)[rows]
            block[...] = np.fromiter(chain.from_iterable(values), float,
                                     block.size).reshape(block.shape)

        tr.t[rows] = [truth.t for truth in truths]
        tr.v_ref[rows] = [self.v_ref(k * self.dt) for k in range(k0, k1)]
        for name, attr in _TRUTH_ROWS:
            put(name, [getattr(truth, attr) for truth in truths])
        if any(hasattr(truth, "slip") for truth in truths):  # plant.model.BrakedTruth
            zero = [0.0] * tr.n
            put("slip", [getattr(truth, "slip", zero) for truth in truths])
            put("wsp", [getattr(truth, "wsp", zero) for truth in truths])
        else:  # the ideal plant has no wheel: no slip, no WSP (as Trace.record_truth)
            tr.slip[rows] = 0.0
            tr.wsp[rows] = 0.0
        put("u", self.demands)
        for j, name in enumerate(_DIAG_ROWS):
            put(name, [diag[j] for diag in self.diags])
        tr.length = max(tr.length, k1)
        self.start = k1
        truths.clear()
        self.demands.clear()
        self.diags.clear()


def run_reference(
    scenario: Scenario,
    *,
    link: Link | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> Trace:
    """Run the scenario to its end; returns the full trace.

    Raises `RunawayError` (holding the trace so far) at the first step that diverges.
    """
    link = link or IdealLink()
    ideal = type(link) is IdealLink  # values pass unchanged: no per-value calls
    n, dt, steps = scenario.n, scenario.dt, scenario.steps
    model = scenario.build_model()
    controllers = [scenario.build_controller(i) for i in range(n)]
    laws = [c.step for c in controllers]
    trace = Trace.allocate(n, steps, scenario.params.masses)
    rows = _Rows(trace, scenario.curve.velocity, dt)
    limited = [False] * n
    every = max(steps // 200, 1)
    check = RunawayCheck(scenario, trace).check
    step, block = model.step, rows.BLOCK
    truths, demands, diags = rows.truths, rows.demands, rows.diags
    try:
        for k in range(steps):
            t = k * dt
            if ideal:
                x, v = model.x, model.v
                vs, xs = dict(enumerate(v)), dict(enumerate(x))
                outs = [law(t, xi, vi, vs, xs, lim)
                        for law, xi, vi, lim in zip(laws, x, v, limited, strict=True)]
                # ControlOutput's columns: u, u1, u2, u3, phi_hat, ...
                u, u1, u2, u3, phi_hat = list(zip(*outs, strict=True))[:5]
                demand = list(u)
                diag: Sequence[Sequence[float]] = (phi_hat, u1, u2, u3)
            else:
                measured = [link.sensor(model.v[i], model.x[i]) for i in range(n)]
                vs = {i: m[0] for i, m in enumerate(measured)}
                xs = {i: m[1] for i, m in enumerate(measured)}
                outs = [c.step(t, xs[i], vs[i], vs, xs, limited[i])
                        for i, c in enumerate(controllers)]
                demand = [link.command(o.u) for o in outs]
                diag = list(zip(*[link.diag(o.phi_hat, o.u1, o.u2, o.u3) for o in outs],
                                strict=True))
            truth = step(demand, dt)
            truths.append(truth)
            demands.append(demand)
            diags.append(diag)
            limited = truth.limited
            check(t, model.v, model.x, truth.deformation)
            if len(truths) == block:
                rows.flush()
            if progress and k % every == 0:
                progress(k, steps)
    finally:
        rows.flush()  # also the rows of a run that stopped (RunawayError holds the trace)
    if progress:
        progress(steps, steps)
    return trace
