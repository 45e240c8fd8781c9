"""The written-out RK4 step (plant.rk4) equals the model's list code bit for bit."""

import math
import random

import pytest

from plant import rk4
from plant.model import (
    AdhesionEvent,
    Disturbance,
    TrackPoint,
    TrackProfile,
    TrainModel,
    TrainParams,
)

# flat, a vertical curve, flat at -5 ‰, a transition into a curve, the curve (case 1's)
TRACK = TrackProfile((TrackPoint(-1000.0), TrackPoint(100.0), TrackPoint(150.0, -0.005),
                      TrackPoint(200.0, -0.005), TrackPoint(250.0, -0.005, 2.0)))


def train(n: int, rng: random.Random, disturbed: bool, track: TrackProfile) -> TrainParams:
    return TrainParams(
        masses=tuple(rng.uniform(15e3, 25e3) for _ in range(n)),
        stiffness=tuple(rng.uniform(5e4, 1e5) for _ in range(n - 1)),
        hardening=tuple(rng.uniform(0.0, 1.0) for _ in range(n - 1)),
        gaps=tuple(rng.uniform(9.0, 11.0) for _ in range(n - 1)),
        davis=tuple((rng.uniform(0, 700), rng.uniform(0, 10), rng.uniform(0, 6))
                    for _ in range(n)),
        base_adhesion=tuple(rng.choice([None, 0.3]) for _ in range(n)),
        track=track,
        adhesion_events=(AdhesionEvent(n - 1, 0.01, 0.02, 0.05),),
        disturbances=(Disturbance(0, 800.0, 2.0, 0.3, 0.005),
                      Disturbance(n // 2, -500.0, 0.5)) if disturbed else ())


def bits(values) -> list[str]:
    return [float(a).hex() for a in values]  # hex tells -0.0 from 0.0, and every ulp


def run_both(params: TrainParams, x0, v0, rng: random.Random, steps: int) -> None:
    fast, lists = TrainModel(params, x0, v0), TrainModel(params, x0, v0)
    lists._rk4 = None  # the list code: truth() and _integrate()
    n = params.n
    for _ in range(steps):
        demand = [rng.uniform(-2e4, 6e4) for _ in range(n)]
        a, b = fast.step(demand, 1e-3), lists.step(demand, 1e-3)
        for field in ("x", "v", "deformation", "coupler", "resistance", "disturbance", "phi",
                      "applied"):
            assert bits(getattr(a, field)) == bits(getattr(b, field)), field
        assert a.limited == b.limited and a.t == b.t
        assert bits(fast.x) == bits(lists.x) and bits(fast.v) == bits(lists.v)


@pytest.mark.parametrize("n", [2, 3, 6, 17])
@pytest.mark.parametrize("disturbed", [False, True])
def test_written_out_step_equals_the_list_code(n: int, disturbed: bool) -> None:
    rng = random.Random(n * 2 + disturbed)
    params = train(n, rng, disturbed, TRACK)
    # carriages on flat and changing segments, and crossing from one region into another
    for head in (98.0, 149.0, 199.5, 260.0, -1000.3 + 10.0 * (n - 1)):
        x0 = [head - 10.0 * i + rng.uniform(-0.02, 0.02) for i in range(n)]
        v0 = [25.0 + rng.uniform(-1.0, 1.0) for _ in range(n)]
        run_both(params, x0, v0, rng, 60)


def test_standstill_and_a_single_point_track() -> None:
    rng = random.Random(7)
    params = train(4, rng, True, TrackProfile((TrackPoint(0.0, 0.002, 1.0),)))
    run_both(params, [-10.0, -20.0, -30.0, -40.0], [0.0, -0.0, 1e-3, -1e-3], rng, 30)


def test_a_position_out_of_every_region_takes_the_list_code() -> None:
    params = train(3, random.Random(1), False, TRACK)
    fast, lists = TrainModel(params, [5.0, -5.0, -15.0], [1.0] * 3), None
    fast.x[2] = math.nan
    lists = TrainModel(params, [5.0, -5.0, -15.0], [1.0] * 3)
    lists.x[2] = math.nan
    lists._rk4 = None
    a, b = fast.step([0.0] * 3, 1e-3), lists.step([0.0] * 3, 1e-3)
    assert bits(a.resistance) == bits(b.resistance)
    assert bits(fast.v) == bits(lists.v)


def test_one_compiled_step_per_train_length() -> None:
    assert rk4.compiled(6, False) is rk4.compiled(6, False)
    assert "def rk4(" in rk4.source(2, True)
