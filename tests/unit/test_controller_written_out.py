"""What the controller's step writes out equals the functions it stands for, bit for bit."""

import math
import random
import struct
from dataclasses import replace

import pytest

from ecu.controller import (
    BrakingCurve,
    ConsensusBrakeController,
    ControllerGains,
    ControlOutput,
    TermSwitches,
    barrier_gradient,
)
from ecu.observer import ObserverGains, SlidingModeObserver, switching


def same(a: float, b: float) -> bool:
    """The same double, bit for bit (-0.0 is not 0.0)."""
    return struct.pack("<d", a) == struct.pack("<d", b)


def test_curve_at_is_velocity_and_acceleration() -> None:
    curve = BrakingCurve(25.0, 0.97)
    end = 25.0 / 0.97
    for t in [-1.0, 0.0, 1e-3, 12.5, end, math.nextafter(end, 0.0), 30.0, math.nan]:
        v, a = curve.at(t)
        assert same(v, curve.velocity(t)) and same(a, curve.acceleration(t)), t


def controller(switches: TermSwitches, gains: ControllerGains | None = None):
    return ConsensusBrakeController(
        index=1, mass=20000.0, dt=1e-3, curve=BrakingCurve(25.0, 1.0),
        velocity_neighbours=(0, 2), displacement_offsets={0: -10.0, 2: 10.0},
        gains=gains, switches=switches)


def test_potential_term_is_barrier_gradient() -> None:
    g = ControllerGains()
    c = controller(TermSwitches(consensus=False, tracking=False, compensation=False))
    rng = random.Random(3)
    for k in range(500):
        x = rng.uniform(-0.012, 0.012)  # inside the band, and now and then beyond its edge
        nx = {0: 10.0 + rng.uniform(-0.012, 0.012), 2: -10.0 + rng.uniform(-0.012, 0.012)}
        out = c.step(k * 1e-3, x, 25.0, {0: 25.0, 2: 25.0}, nx)
        lo, hi = g.theta1 / g.length_unit, g.theta2 / g.length_unit
        margin = g.barrier_margin * (hi - lo)
        total = 0.0
        for j, offset in ((0, -10.0), (2, 10.0)):
            s = (x - nx[j] - offset) / g.length_unit
            total += barrier_gradient(min(max(s, lo + margin), hi - margin), lo, hi)
        assert same(out.u2, 20000.0 * g.delta * total)


@pytest.mark.parametrize("layer_periods", [0.0, 2.0])
def test_observer_switching_is_the_function(layer_periods: float) -> None:
    gains = ObserverGains(0.05, 3.0, 50.0, layer_periods)
    obs = SlidingModeObserver(20000.0, gains, 1e-3)
    rng = random.Random(5)
    x, v = 0.0, 20.0
    for _ in range(300):
        x, v = x + rng.gauss(0.02, 1e-4), v + rng.gauss(0.0, 1e-3)
        obs.correct(x, v, rng.random() < 0.05)
        assert same(obs._s1, gains.gamma1 * switching(obs.e1, obs._layer1))
        assert same(obs._s2, gains.gamma2 * switching(obs.e2, obs._layer2))
        obs.predict(rng.uniform(0.0, 5e4))


def test_new_gains_and_switches_take_effect() -> None:
    nv, nx = {0: 25.1, 2: 24.9}, {0: 10.003, 2: -10.001}
    c = controller(TermSwitches())
    c.gains = replace(c.gains, alpha1=60.0)
    c.switches = TermSwitches(potential=False)
    fresh = controller(TermSwitches(potential=False), replace(ControllerGains(), alpha1=60.0))
    assert c.step(0.0, 0.0, 25.2, nv, nx) == fresh.step(0.0, 0.0, 25.2, nv, nx)


def test_output_is_an_immutable_record() -> None:
    out = controller(TermSwitches()).step(0.0, 0.0, 25.2, {0: 25.1, 2: 24.9},
                                          {0: 10.003, 2: -10.001})
    assert type(out) is ControlOutput and out.u == out[0]
    with pytest.raises(AttributeError):
        out.u = 1.0  # type: ignore[misc]
