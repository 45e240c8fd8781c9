"""The reference run's trace stays what it was, bit for bit, however it is computed.

Two holds: digests of traces from before the reference run was made faster (commit
d3efd52: list-based plant, dataclass outputs, one `Trace.record` per step), and the
straightforward loop below (that commit's `run_reference`, on the plant's list code)
against `run_reference` row for row. The digests use libm's exp (the observer filter)
and sin (case 3's disturbances): on a platform whose libm rounds those differently they
would differ while the loop comparison still holds.
"""

from __future__ import annotations

import hashlib
from dataclasses import replace

import numpy as np
import pytest

from hil.harness.errors import RunawayError
from hil.harness.links import QuantisedLink
from hil.harness.reference import run_reference
from hil.harness.runaway import RunawayCheck
from hil.results.trace import Trace
from hil.scenario import Scenario, load_scenario

# sha256 of Trace.view().matrix().tobytes() at commit d3efd52
BEFORE = [
    ("case1", 5.0, False, "c5af2cca90bfc2b670e9024a23e9a5a476eb43bf8ac411f8ee7b82a7424494f4"),
    ("case2", 5.0, False, "ac5632a3782deb4b9d7acce8070eff202f7dfaadb949c8970dd4bb67ac61adf0"),
    ("case3", 8.0, False, "8158f21ab53ad6cb715a0577ce47d7c73ebb85c912fdfa447d9c3a106b81db2b"),
    ("case1-metro", 2.0, False, "a629b955cefee6085df9a5c26df3b82c387783de5343135c4c1258a9453510d7"),
    ("case1", 1.0, True, "9d7737638372a0c64f00f039397fc4fa37fa9d89047a9bb13c9869441cc3c897"),
]


@pytest.mark.parametrize(("case", "end", "quantised", "digest"), BEFORE)
def test_trace_is_the_one_before_the_speed_up(case: str, end: float, quantised: bool,
                                              digest: str) -> None:
    s = load_scenario(case).with_end(end)
    trace = run_reference(s, link=QuantisedLink(s.n) if quantised else None)
    assert hashlib.sha256(trace.view().matrix().tobytes()).hexdigest() == digest


def straightforward(scenario: Scenario, link=None) -> Trace:
    """The reference run as it was written before: the plant's list code, a dict of
    measurements per step, `Trace.record` per step."""
    n, dt = scenario.n, scenario.dt
    model = scenario.build_model()
    model._rk4 = None
    controllers = [scenario.build_controller(i) for i in range(n)]
    trace = Trace.allocate(n, scenario.steps, scenario.params.masses)
    runaway = RunawayCheck(scenario, trace)
    limited = [False] * n
    for k in range(scenario.steps):
        t = k * dt
        measured = [link.sensor(model.v[i], model.x[i]) if link else (model.v[i], model.x[i])
                    for i in range(n)]
        vs = {i: m[0] for i, m in enumerate(measured)}
        xs = {i: m[1] for i, m in enumerate(measured)}
        outs = [c.step(t, xs[i], vs[i], vs, xs, limited[i]) for i, c in enumerate(controllers)]
        demand = [link.command(o.u) if link else o.u for o in outs]
        truth = model.step(demand, dt)
        diags = [link.diag(o.phi_hat, o.u1, o.u2, o.u3) if link else
                 (o.phi_hat, o.u1, o.u2, o.u3) for o in outs]
        trace.record(k, truth, scenario.curve.velocity(t), demand, [d[1] for d in diags],
                     [d[2] for d in diags], [d[3] for d in diags], [d[0] for d in diags])
        limited = truth.limited
        runaway.check(t, model.v, model.x, truth.deformation)
    return trace


def same(a: Trace, b: Trace) -> None:
    assert a.length == b.length
    for name in Trace._array_names():
        assert np.array_equal(getattr(a, name), getattr(b, name), equal_nan=True), name


def long_train(n: int, end: float) -> Scenario:
    s = load_scenario("case1").with_carriages(n)
    alpha1 = 0.9 * (2 / s.dt - s.gains.k) / (n + 1)  # within the discrete-time bound
    return replace(s, gains=replace(s.gains, alpha1=alpha1)).with_end(end)


@pytest.mark.parametrize("scenario", [
    load_scenario("case3").with_end(6.5),  # skid, disturbances from 6 s
    load_scenario("case1-metro").with_end(0.5),  # real brakes
    long_train(64, 0.6),  # several trace blocks
], ids=["case3", "case1-metro", "n64"])
def test_run_equals_the_straightforward_loop(scenario: Scenario) -> None:
    same(run_reference(scenario), straightforward(scenario))


def test_quantised_run_equals_the_straightforward_loop() -> None:
    s = load_scenario("case2").with_end(0.7)
    same(run_reference(s, link=QuantisedLink(s.n)), straightforward(s, QuantisedLink(s.n)))


def test_runaway_keeps_the_same_rows_and_message() -> None:
    s = load_scenario("case1").with_carriages(16).with_end(1.0)  # α1 = 120: unstable at n=16
    with pytest.raises(RunawayError) as fast:
        run_reference(s)
    with pytest.raises(RunawayError) as slow:
        straightforward(s)
    assert str(fast.value) == str(slow.value)
    assert fast.value.trace is not None and slow.value.trace is not None
    same(fast.value.trace, slow.value.trace)
