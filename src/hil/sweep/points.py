"""A sweep's points, and one point run: scenario built, harness run, metrics kept.

The plan is fixed before anything runs: the grid in file order (first axis outermost),
Monte Carlo draws from one seeded generator, each point with a stable id (a hash of its
parameters). A worker gets the `Sweep` and a batch of points and returns plain dicts, so
the same function runs in this process, in a process pool and on a Dask worker, and the
results cannot depend on where they ran.
"""

from __future__ import annotations

import copy
import hashlib
import itertools
import json
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from ecu.stability import max_stable_alpha1, stability_ratio
from hil.harness.errors import RunawayError, describe
from hil.results.metrics import compute_metrics
from hil.scenario import Scenario, ScenarioError, load_text
from hil.sweep.pointmetrics import extract
from hil.sweep.spec import BITRATE_KEY, CARRIAGES_KEY, Sweep, dumps_toml, set_key

OK, UNSTABLE, FAILED = "ok", "unstable", "failed"


@dataclass(frozen=True)
class Point:
    index: int
    params: tuple[tuple[str, Any], ...]  # (scenario key, value), axis order
    sample: int | None = None  # Monte Carlo sample number within its grid point

    @property
    def id(self) -> str:
        return point_id(self.params, self.sample)


def point_id(params: tuple[tuple[str, Any], ...] | list, sample: int | None) -> str:
    blob = json.dumps([[k, v] for k, v in params] + [sample], separators=(",", ":"))
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def plan(sweep: Sweep) -> list[Point]:
    """Every point of the sweep, in table order."""
    grid = sweep.grid_axes
    combos = list(itertools.product(*[a.values for a in grid])) if grid else [()]
    if not sweep.monte_carlo:
        return [Point(i, tuple(zip([a.key for a in grid], c, strict=True)))
                for i, c in enumerate(combos)]
    total = len(combos) * sweep.samples
    rng = np.random.default_rng(sweep.seed)
    draws = {}
    for axis in sweep.random_axes:  # one vector per axis, in file order: independent of n
        assert axis.distribution is not None
        dist, a, b = axis.distribution
        if dist == "uniform":
            draws[axis.key] = rng.uniform(a, b, total)
        elif dist == "normal":
            draws[axis.key] = rng.normal(a, b, total)
        else:
            draws[axis.key] = rng.lognormal(a, b, total)
    points = []
    for i in range(total):
        combo = combos[i // sweep.samples]
        params = dict(zip([a.key for a in grid], combo, strict=True))
        params.update({k: float(v[i]) for k, v in draws.items()})
        ordered = tuple((a.key, params[a.key]) for a in sweep.axes)
        points.append(Point(i, ordered, i % sweep.samples))
    return points


def point_scenario(sweep: Sweep, point: Point) -> Scenario:
    """The point's scenario, validated by the scenario loader like any file."""
    doc = copy.deepcopy(sweep.base_doc)
    carriages = sweep.carriages
    for key, value in point_settings(sweep, point):
        if key == CARRIAGES_KEY:
            carriages = value
            continue
        if key == BITRATE_KEY:  # the harness', applied in _run_trace
            continue
        try:
            set_key(doc, key, value)
        except ValueError as exc:
            raise ScenarioError(f"{sweep.source} point {point.index}", key, str(exc)) from exc
    scenario = load_text(dumps_toml(doc), source=f"{sweep.source} point {point.index}")
    if carriages is not None:
        scenario = scenario.with_carriages(int(carriages))
    if sweep.stable_margin is not None:
        scenario = _within_margin(sweep, scenario, sweep.stable_margin)
    return scenario


def _within_margin(sweep: Sweep, scenario: Scenario, margin: float) -> Scenario:
    """[stable_gains]: the paper's gains brought within `margin` of its bound, α1 alone or
    α1 and k by one factor (`sweep.stable_scale`); gains already within it are kept."""
    if scenario.law != "paper":
        raise ScenarioError(scenario.source, "stable_gains", "caps the paper's gains by its "
                            f"bound; this point runs the {scenario.law} law")
    if sweep.stable_scale == "alpha1_and_k":
        g = scenario.gains
        ratio = stability_ratio(g, scenario.n, scenario.dt, scenario.switches)
        factor = margin / ratio if ratio > 0 else 1.0
        if factor < 1.0:
            scenario = replace(scenario, gains=replace(g, alpha1=g.alpha1 * factor,
                                                       k=g.k * factor))
    else:
        g = scenario.gains
        cap = max_stable_alpha1(g, scenario.n, scenario.dt, scenario.switches, margin)
        if cap <= 0:
            raise ScenarioError(scenario.source, "stable_gains",
                                f"k = {g.k:g} alone exceeds the bound at dt = "
                                f"{scenario.dt:g} s: no α1 is stable")
        if g.alpha1 > cap:
            scenario = replace(scenario, gains=replace(g, alpha1=cap))
    return scenario


def point_settings(sweep: Sweep, point: Point) -> list[tuple[str, Any]]:
    """Every key the point sets: each axis' value, then the keys paired with it."""
    axes = {a.key: a for a in sweep.axes}
    out: list[tuple[str, Any]] = []
    for key, value in point.params:
        out.append((key, value))
        axis = axes.get(key)
        if axis is not None:
            out.extend(axis.companions(value))
    return out


def point_bitrate(sweep: Sweep, point: Point) -> int | None:
    """The point's simcan bit rate: its bus.bitrate axis value, or [set]'s, or None (the
    harness' bus spec decides)."""
    for key, value in point.params:
        if key == BITRATE_KEY:
            return int(value)
    return sweep.bitrate


def _run_trace(sweep: Sweep, scenario: Scenario, point: Point):
    """(the harness's trace, its BusRun or None); raises RunawayError, RunFailed or
    anything else."""
    if sweep.harness.kind == "reference":
        from hil.harness.reference import run_reference

        link = None
        if sweep.harness.quantised:
            from hil.harness.links import QuantisedLink

            link = QuantisedLink(scenario.n)
        return run_reference(scenario, link=link), None
    from hil.harness.embedded import run_embedded
    from hil.harness.errors import RunFailed
    from hil.harness.reference import runaway_of

    try:
        if sweep.harness.timed:
            from hil.harness.timed import run_timed

            options = sweep.harness.timed_options(point_bitrate(sweep, point))
            run = run_timed(scenario, None, options=options,
                            diagnostics=sweep.harness.diagnostics)
        else:
            channel = sweep.harness.bus.partition(":")[2] or None
            run = run_embedded(scenario, None, channel=channel,
                               diagnostics=sweep.harness.diagnostics)
        return run.trace, run
    except RunFailed as exc:  # a bus run that ran away is an unstable point, as a reference's
        if isinstance(exc.cause, RunawayError):  # the plant's recorder caught it
            raise exc.cause from exc
        # diverged? then the frames could not carry the plant's state
        model = exc.run.plant.model
        runaway = runaway_of(scenario, model.t, model.v, model.x, exc.run.trace)
        if runaway is not None:
            raise runaway from exc
        raise


def run_point(sweep: Sweep, point: Point) -> dict:
    """One point's record: parameters, status, reason and metrics (never raises)."""
    scenario: Scenario | None = None
    metrics = run = None
    status, reason = OK, ""
    runaway = None
    try:
        scenario = point_scenario(sweep, point)
        trace, run = _run_trace(sweep, scenario, point)
        harness = "reference" if sweep.harness.kind == "reference" else "embedded"
        metrics = compute_metrics(trace, scenario=scenario.name, harness=harness,
                                  dt=scenario.dt, events=scenario.events,
                                  band=(scenario.gains.theta1, scenario.gains.theta2),
                                  decel=scenario.curve.decel)
    except RunawayError as exc:
        status, reason = UNSTABLE, str(exc)
        run = _bus_run_of(exc)
        runaway = float(exc.t)
    except Exception as exc:  # a point's failure is recorded, never fatal to the sweep
        status, reason = FAILED, f"{type(exc).__name__}: {describe(exc)}"
        run = _bus_run_of(exc)
    record = {"id": point.id, "index": point.index, "sample": point.sample,
              "params": [[k, v] for k, v in point.params], "status": status,
              "reason": reason, "metrics": extract(sweep.metrics, metrics, scenario, run)}
    if status == UNSTABLE:
        record["runaway_s"] = runaway  # when it ran away (the reason says it in words)
    return record


def _bus_run_of(exc: BaseException):
    """The BusRun a failed bus run left (RunFailed.run, or its cause's), else None: its
    bus metrics say why an unstable point ran away."""
    from hil.harness.errors import RunFailed

    for e in (exc, exc.__cause__):
        if isinstance(e, RunFailed):
            return e.run
    return None


def run_batch(sweep: Sweep, batch: list[Point]) -> list[dict]:
    """A batch of points, one after the other (the unit a pool or a cluster schedules)."""
    return [run_point(sweep, p) for p in batch]
