"""Multi-mass braking model of an n-carriage train, eq. (1)-(5) of the paper.

Carriage 1 leads; positions and velocities are positive forward. Coupler i joins
carriage i and i+1; its deformation Δl_i = x_i - x_{i+1} - gap_i is positive when
stretched, and its force Φ_i pulls carriage i back and carriage i+1 forward:

    m_i dv_i/dt = -F_i + Φ_{i-1} - Φ_i - f_i + d_i(t)

with F_i the applied brake force (positive retarding, limited by adhesion μ_i m_i g),
f_i the Davis + slope + curvature resistance and d_i an external disturbance.
The lumped disturbance of eq. (10) is φ_i = Φ_{i-1} - Φ_i - f_i + d_i.

The model is a description plus a state; `TrainModel.step` integrates it with
classical RK4 over one control period with the brake demand held (zero-order hold).
Pure Python floats: for the paper's n = 6 this is faster than numpy's per-call cost.

Real brakes (`plant.brakes.BrakeConfig` in `TrainParams.brakes`: friction and ED
actuators, a creep-force law under which a wheel slides, WSP) are `BrakedTrainModel`;
`TrainModel(params, ...)` returns one when the config is not ideal. Without a config, or
with the ideal one, the paper's path below runs unchanged.
"""

from __future__ import annotations

import bisect
import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from itertools import repeat

from plant import rk4
from plant.actuators import ActuatorState, actuator_step, settled
from plant.adhesion import mu0_for_level, wheel_step
from plant.brakes import BrakeConfig
from plant.wsp import WSPState, WSPTrainState, wsp_step

GRAVITY = 9.81  # m/s², as in the paper's adhesion and slope terms
CURVE_RESISTANCE_COEFF = 0.004  # eq. (5): f = 0.004 m D, N per (kg·degree of curvature)


@dataclass(frozen=True)
class TrackPoint:
    """Grade and curvature at one position; the track interpolates linearly between points."""

    position: float  # m
    grade: float = 0.0  # sin θ, positive uphill (adds resistance)
    curvature: float = 0.0  # D, degree of curvature (≈ 1746 / radius in m)


@dataclass(frozen=True)
class TrackProfile:
    """Slope and curvature as functions of position.

    Linear between points (a vertical curve or a transition spiral rather than a step,
    which no real track has) and constant before the first and after the last point.
    """

    points: tuple[TrackPoint, ...] = (TrackPoint(position=0.0),)

    def __post_init__(self) -> None:
        pos = [p.position for p in self.points]
        if not pos or any(b <= a for a, b in itertools.pairwise(pos)):
            raise ValueError("track points must be non-empty with increasing positions")
        object.__setattr__(self, "_pos", pos)

    def at(self, x: float) -> tuple[float, float]:
        """(grade, curvature) at position x."""
        pts = self.points
        idx = bisect.bisect_right(self._pos, x)  # type: ignore[attr-defined]
        if idx == 0:
            return pts[0].grade, pts[0].curvature
        if idx == len(pts):
            return pts[-1].grade, pts[-1].curvature
        a, b = pts[idx - 1], pts[idx]
        w = (x - a.position) / (b.position - a.position)
        return a.grade + w * (b.grade - a.grade), a.curvature + w * (b.curvature - a.curvature)


@dataclass(frozen=True)
class AdhesionEvent:
    """Low adhesion (wheel skid) on one carriage: μ = `mu` for start <= t < start+duration."""

    carriage: int  # 0-based
    start: float
    duration: float
    mu: float


@dataclass(frozen=True)
class Disturbance:
    """Sinusoidal external force on one carriage (N), positive forward, from `start` on."""

    carriage: int  # 0-based
    amplitude: float
    frequency: float  # Hz
    phase: float = 0.0  # rad
    start: float = 0.0

    def force(self, t: float) -> float:
        if t < self.start:
            return 0.0
        return self.amplitude * math.sin(2.0 * math.pi * self.frequency * (t - self.start)
                                         + self.phase)


@dataclass(frozen=True)
class TrainParams:
    """Everything that describes the train and its environment; no state."""

    masses: tuple[float, ...]  # kg
    stiffness: tuple[float, ...]  # κ_i, N/m, one per coupler (n-1)
    hardening: tuple[float, ...]  # ε_i, 1/m², one per coupler
    gaps: tuple[float, ...]  # nominal x_i - x_{i+1} = 2d + l0, m, one per coupler
    davis: tuple[tuple[float, float, float], ...]  # (c0 N, c1 N·s/m, c2 N·s²/m²) per carriage
    base_adhesion: tuple[float | None, ...]  # μ per carriage when no event; None: unlimited
    track: TrackProfile = field(default_factory=TrackProfile)
    adhesion_events: tuple[AdhesionEvent, ...] = ()
    disturbances: tuple[Disturbance, ...] = ()
    brakes: BrakeConfig | None = None  # None (or ideal): the paper's ideal force and clamp

    @property
    def n(self) -> int:
        return len(self.masses)

    def __post_init__(self) -> None:
        n = len(self.masses)
        if n < 2:
            raise ValueError("a train needs at least 2 carriages")
        for name, values, want in (
            ("stiffness", self.stiffness, n - 1),
            ("hardening", self.hardening, n - 1),
            ("gaps", self.gaps, n - 1),
            ("davis", self.davis, n),
            ("base_adhesion", self.base_adhesion, n),
        ):
            if len(values) != want:
                raise ValueError(f"{name} has {len(values)} entries, expected {want}")
        if any(m <= 0 for m in self.masses):
            raise ValueError("masses must be positive")
        if self.brakes is not None:
            self.brakes.check(n)
            if self.brakes.creep is not None and any(mu is None for mu in self.base_adhesion):
                raise ValueError("the creep-force law needs a finite base adhesion on every "
                                 "carriage (the level of its curve)")

    def adhesion(self, carriage: int, t: float) -> float | None:
        """μ of one carriage at time t; the latest-starting active event wins."""
        mu = self.base_adhesion[carriage]
        for ev in self.adhesion_events:
            if ev.carriage == carriage and ev.start <= t < ev.start + ev.duration:
                mu = ev.mu
        return mu


def coupler_force(stiffness: float, hardening: float, deformation: float) -> float:
    """Hardening-spring coupler, eq. (2): Φ = κ (1 + ε Δl²) Δl."""
    return stiffness * (1.0 + hardening * deformation * deformation) * deformation


def davis_resistance(c0: float, c1: float, c2: float, v: float) -> float:
    """Running resistance, eq. (4), opposing the motion (zero at standstill)."""
    if v == 0.0:
        return 0.0
    speed = abs(v)
    return math.copysign(c0 + c1 * speed + c2 * speed * speed, v)


def track_resistance(mass: float, grade: float, curvature: float) -> float:
    """Slope and curvature resistance, eq. (5): m g sin θ + 0.004 m D."""
    return mass * GRAVITY * grade + CURVE_RESISTANCE_COEFF * mass * curvature


@dataclass
class PlantTruth:
    """What the plant knows at the start of a control period (the simulation's truth)."""

    t: float
    x: list[float]
    v: list[float]
    deformation: list[float]  # Δl_i, n-1
    coupler: list[float]  # Φ_i, n-1
    resistance: list[float]  # f_i, n
    disturbance: list[float]  # d_i, n
    phi: list[float]  # lumped φ_i of eq. (10), n
    demanded: list[float]  # brake demand u_i held over the period, n
    applied: list[float]  # brake force after the adhesion limit, n
    limited: list[bool]  # True where adhesion limited the demand


class TrainModel:
    """State of the train plus the integrator; `step` advances one control period."""

    def __new__(cls, params: TrainParams, x0: Sequence[float], v0: Sequence[float]):
        # real brakes are a subclass, so that the ideal path below stays as it was
        if cls is TrainModel and params.brakes is not None and not params.brakes.ideal:
            cls = BrakedTrainModel
        return super().__new__(cls)

    def __init__(self, params: TrainParams, x0: Sequence[float], v0: Sequence[float]) -> None:
        n = params.n
        if len(x0) != n or len(v0) != n:
            raise ValueError(f"initial x and v need {n} entries each")
        self.params = params
        self.t = 0.0
        self.steps = 0  # t = steps * dt exactly, not a running sum that drifts
        self.x = [float(v) for v in x0]
        self.v = [float(v) for v in v0]
        self._inv_mass = [1.0 / m for m in params.masses]
        self._tables(params)

    def _tables(self, p: TrainParams) -> None:
        """What the force evaluation reads per carriage and coupler, looked up once (the
        params are frozen): the same numbers `_forces` used to fetch from `p` each call,
        and the parts of each term that do not change within a run, computed as the
        terms compute them (m·g and 0.004·m are the first product of eq. (5)'s terms)."""
        n = p.n
        self._couplers = tuple(zip(p.gaps, p.stiffness, p.hardening, strict=True))
        self._carriages = tuple((c0, c1, c2, inv) for (c0, c1, c2), inv
                                in zip(p.davis, self._inv_mass, strict=True))
        mg = [m * GRAVITY for m in p.masses]
        cm = [CURVE_RESISTANCE_COEFF * m for m in p.masses]
        self._mass_terms = tuple(zip(mg, cm, strict=True))
        pts = p.track.points
        self._track_pos = [q.position for q in pts]
        # segment k joins points k and k+1: (start, length, grade, Δgrade, curvature, Δcurv.)
        self._segments = [(a.position, b.position - a.position, a.grade, b.grade - a.grade,
                           a.curvature, b.curvature - a.curvature)
                          for a, b in itertools.pairwise(pts)]
        # the track term of each carriage in each region r = bisect_right(positions, x)
        # where it does not depend on x: before the first point (r = 0), after the last
        # (r = len), and on a segment without change (w·0 is a zero of Δ's sign for every
        # w >= 0, so the term is that of w = 0); None on a segment that changes
        region: list[tuple[float, float] | None] = [(pts[0].grade, pts[0].curvature)]
        region += [(g0 + 0.0 * dg, c0 + 0.0 * dc) if dg == 0.0 and dc == 0.0 else None
                   for _, _, g0, dg, c0, dc in self._segments]
        region.append((pts[-1].grade, pts[-1].curvature))
        self._region_terms = [None if gc is None else [g * gc[0] + c * gc[1] for g, c
                                                       in self._mass_terms] for gc in region]
        self._carriage_regions = [tuple(None if terms is None else terms[i]
                                        for terms in self._region_terms) for i in range(n)]
        # one point: the grade and curvature are the same everywhere, so is their term
        self._track_fixed = self._region_terms[0] if len(pts) == 1 else None
        # plant.rk4's view of region r for carriage i: [lo, hi), the fixed term (None on a
        # changing segment) and that segment's (start, length, grade, Δgrade, curvature,
        # Δcurvature); zeros where the term is fixed
        edges = [-math.inf, *self._track_pos, math.inf]
        self._region_params = [
            [(edges[r], edges[r + 1], fixed, *(self._segments[r - 1] if fixed is None
                                               else (0.0,) * 6))
             for r, fixed in enumerate(by_region)]
            for by_region in self._carriage_regions]
        self._disturbances = p.disturbances
        self._no_disturbance = [0.0] * n  # shared by the RK4 stages; never handed out
        # adhesion: the cap μ m g of each carriage without events (None: unlimited), and
        # each carriage's events in the params' order (the latest-starting wins)
        self._caps = [None if mu is None else mu * m * GRAVITY
                      for mu, m in zip(p.base_adhesion, p.masses, strict=True)]
        events: dict[int, list[AdhesionEvent]] = {}
        for ev in p.adhesion_events:
            if 0 <= ev.carriage < n:
                events.setdefault(ev.carriage, []).append(ev)
        self._events = {i: tuple(evs) for i, evs in events.items()}
        self._regions: dict[tuple[int, ...], list[tuple]] = {}  # plant.rk4's, by region
        # the step written out for this n (plant.rk4); None: the list code below
        self._rk4: rk4.Rk4 | None = rk4.compiled(n, bool(p.disturbances))
        self._rk4_constants = rk4.constants(p.gaps, p.stiffness, p.hardening, p.davis,
                                            self._inv_mass, self._mass_terms)

    def compiled_tables(self) -> tuple | None:
        """The constants of the ideal train in the layout of the compiled reference loop
        (`hil.harness._fastref.Reference`'s arguments after dt), or None where that loop
        does not model this train (real brakes). The same numbers `plant.rk4` and
        `apply_adhesion` read: gaps, κ, ε; Davis c0, c1, c2 and 1/m; masses; m g and
        0.004 m; the track points, segments and each carriage's fixed term per region
        (None on a segment that changes); μ per carriage (None: unlimited); the
        adhesion events flat as (carriage, start, duration, μ), in the params' order."""
        if type(self) is not TrainModel or self._rk4 is None:
            return None
        p = self.params
        events = [value for ev in p.adhesion_events if 0 <= ev.carriage < p.n
                  for value in (float(ev.carriage), ev.start, ev.duration, ev.mu)]
        return ((tuple(p.gaps), tuple(p.stiffness), tuple(p.hardening)),
                tuple(tuple(c[k] for c in self._carriages) for k in range(4)),
                tuple(p.masses),
                tuple(tuple(t[k] for t in self._mass_terms) for k in range(2)),
                tuple(self._track_pos), tuple(v for seg in self._segments for v in seg),
                tuple(self._carriage_regions), tuple(p.base_adhesion), tuple(events))

    # -- forces -------------------------------------------------------------------------
    def _track_terms(self, x: Sequence[float]) -> list[float]:
        """m g sin θ + 0.004 m D of each carriage at its position (eq. (5), `TrackProfile.at`
        and `track_resistance` written out: the same operations in the same order)."""
        fixed = self._track_fixed
        if fixed is not None:
            return fixed
        regions = list(map(bisect.bisect_right, repeat(self._track_pos), x))
        first = regions[0]
        if regions.count(first) == len(regions):  # the whole train in one region
            terms = self._region_terms[first]
            if terms is not None:
                return terms
        return [self._track_term(xi, i, r) for i, (xi, r) in enumerate(zip(x, regions,
                                                                         strict=True))]

    def _track_term(self, x: float, i: int, region: int | None = None) -> float:
        """The track term of carriage i at position x (in `region`, if known)."""
        r = bisect.bisect_right(self._track_pos, x) if region is None else region
        term = self._carriage_regions[i][r]
        if term is None:
            start, length, g0, dg, c0, dc = self._segments[r - 1]
            mg, cm = self._mass_terms[i]
            w = (x - start) / length
            term = mg * (g0 + w * dg) + cm * (c0 + w * dc)
        return term

    def disturbance(self, t: float) -> list[float]:
        """d_i(t) of each carriage (N), a new list: what a step at t takes."""
        return self._disturbance(t)

    def _disturbance(self, t: float) -> list[float]:
        """d_i(t) of each carriage, a new list."""
        disturbance = [0.0] * self.params.n
        for d in self._disturbances:
            disturbance[d.carriage] += d.force(t)
        return disturbance

    def _forces(self, t: float, x: Sequence[float], v: Sequence[float]):
        """Coupler deformations and forces, resistances, disturbances and φ at (t, x, v).

        The truth of each period (once a step): `coupler_force`, `davis_resistance` and
        `track_resistance` are written out here with the same operations in the same
        order, so the numbers are theirs to the bit (a test holds the ideal trace bit for
        bit), without a Python call per carriage and term. `_accel` is the same
        arithmetic for the RK4 stages, which need only the accelerations.
        """
        copysign = math.copysign
        deformation = [xa - xb - gap for xa, xb, (gap, _, _)
                       in zip(x, x[1:], self._couplers, strict=False)]
        coupler = [k * (1.0 + e * d * d) * d
                   for d, (_, k, e) in zip(deformation, self._couplers, strict=True)]
        resistance = [(copysign(c0 + c1 * (speed := abs(vi)) + c2 * speed * speed, vi)
                       if vi != 0.0 else 0.0) + track
                      for vi, (c0, c1, c2, _), track
                      in zip(v, self._carriages, self._track_terms(x), strict=True)]
        disturbance = self._disturbance(t)
        # φ_i = Φ_{i-1} - Φ_i - f_i + d_i, with Φ_0 = Φ_n = 0 (no coupler beyond the ends)
        phi = [ahead - behind - f + d for ahead, behind, f, d
               in zip([0.0, *coupler], [*coupler, 0.0], resistance, disturbance, strict=True)]
        return deformation, coupler, resistance, disturbance, phi

    def _accel(self, x: Sequence[float], v: Sequence[float], brake: Sequence[float],
               disturbance: Sequence[float]) -> list[float]:
        """dv/dt = (φ - F) / m at (x, v): `_forces`'s arithmetic fused into one pass per
        carriage, with the disturbance d(t) of the stage's time given."""
        copysign = math.copysign
        coupler = [k * (1.0 + e * (d := xa - xb - gap) * d) * d
                   for xa, xb, (gap, k, e) in zip(x, x[1:], self._couplers, strict=False)]
        return [(ahead - behind
                 - ((copysign(c0 + c1 * (speed := abs(vi)) + c2 * speed * speed, vi)
                     if vi != 0.0 else 0.0) + track)
                 + d - b) * inv
                for ahead, behind, vi, (c0, c1, c2, inv), track, d, b
                in zip([0.0, *coupler], [*coupler, 0.0], v, self._carriages,
                       self._track_terms(x), disturbance, brake, strict=True)]

    def _stage_disturbance(self, t: float) -> list[float]:
        return self._disturbance(t) if self._disturbances else self._no_disturbance

    def apply_adhesion(self, t: float, demand: Sequence[float]) -> tuple[list[float], list[bool]]:
        """Brake force each carriage can transmit: |F| <= μ m g (the braking capacity)."""
        caps = self._caps
        if self._events:  # `TrainParams.adhesion` for the carriages that have events
            caps = list(caps)
            base, masses = self.params.base_adhesion, self.params.masses
            for i, events in self._events.items():
                mu = base[i]
                for ev in events:
                    if ev.start <= t < ev.start + ev.duration:
                        mu = ev.mu
                caps[i] = None if mu is None else mu * masses[i] * GRAVITY
        applied: list[float] = []
        limited: list[bool] = []
        add_applied, add_limited = applied.append, limited.append
        for u, cap in zip(demand, caps, strict=True):
            f = float(u)
            if cap is not None:  # min(max(u, -cap), cap), as the builtins compare
                low = -cap
                if low > f:
                    f = low
                if cap < f:
                    f = cap
                add_limited(f != u)
            else:
                add_limited(False)
            add_applied(f)
        return applied, limited

    def truth(self, demand: Sequence[float] | None = None) -> PlantTruth:
        """The plant's truth at the current time for a given held demand."""
        n = self.params.n
        demand = list(demand) if demand is not None else [0.0] * n
        applied, limited = self.apply_adhesion(self.t, demand)
        deformation, coupler, resistance, disturbance, phi = self._forces(self.t, self.x, self.v)
        return PlantTruth(self.t, list(self.x), list(self.v), deformation, coupler, resistance,
                          disturbance, phi, demand, applied, limited)

    # -- integration --------------------------------------------------------------------
    def step(self, demand: Sequence[float], dt: float) -> PlantTruth:
        """Hold `demand` for dt, integrate with RK4; return the truth at the period's start.

        Runs `plant.rk4`'s written-out step, which computes what `truth` and `_integrate`
        compute, to the bit, at a third of their cost; with `_rk4` None it runs those."""
        fast = self._rk4
        if fast is None:
            truth = self.truth(demand)
            self._integrate(truth.applied, dt, truth.phi)
            return truth
        t, x, v = self.t, self.x, self.v
        demand = list(demand) if demand is not None else [0.0] * self.params.n
        applied, limited = self.apply_adhesion(t, demand)
        h2 = 0.5 * dt
        if self._disturbances:
            d1 = self._disturbance(t)
            d2, d4 = self._disturbance(t + h2), self._disturbance(t + dt)
        else:
            d1, d2, d4 = [0.0] * self.params.n, None, None
        # each carriage's track region at the period's start (plant.rk4 checks that the
        # stages stay in it)
        key = tuple(map(bisect.bisect_right, repeat(self._track_pos), x))
        regions = self._regions.get(key)
        if regions is None:
            if len(self._regions) > 4096:  # a train that wanders over many points
                self._regions.clear()
            regions = self._regions[key] = [self._region_params[i][r]
                                            for i, r in enumerate(key)]
        deformation, coupler, resistance, phi, self.x, self.v = fast(
            x, v, applied, d1, d2, d4, h2, dt, dt / 6.0, regions, self._track_term,
            self._rk4_constants)
        self.steps += 1
        self.t = self.steps * dt
        return PlantTruth(t, list(x), list(v), deformation, coupler, resistance, d1, phi,
                          demand, applied, limited)

    def _integrate(self, brake: Sequence[float], dt: float,
                   phi: Sequence[float] | None = None) -> None:
        """Classical RK4 over dt with the carriage forces `brake` held. `phi`: the forces at
        (t, x, v) when the caller has them already (the truth of the period's start): the
        first stage then costs no force evaluation (four per step, not five). The two
        midpoint stages share their d(t + dt/2)."""
        t, x, v = self.t, self.x, self.v
        h2 = 0.5 * dt
        accel = self._accel
        if phi is None:
            a1 = accel(x, v, brake, self._stage_disturbance(t))
        else:
            a1 = [(f - b) * inv for f, b, inv in zip(phi, brake, self._inv_mass, strict=True)]
        mid = self._stage_disturbance(t + h2)
        x2 = [xi + h2 * vi for xi, vi in zip(x, v, strict=True)]
        v2 = [vi + h2 * ai for vi, ai in zip(v, a1, strict=True)]
        a2 = accel(x2, v2, brake, mid)
        x3 = [xi + h2 * vi for xi, vi in zip(x, v2, strict=True)]
        v3 = [vi + h2 * ai for vi, ai in zip(v, a2, strict=True)]
        a3 = accel(x3, v3, brake, mid)
        x4 = [xi + dt * vi for xi, vi in zip(x, v3, strict=True)]
        v4 = [vi + dt * ai for vi, ai in zip(v, a3, strict=True)]
        a4 = accel(x4, v4, brake, self._stage_disturbance(t + dt))
        h6 = dt / 6.0
        self.x = [xi + h6 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
                  for xi, k1, k2, k3, k4 in zip(x, v, v2, v3, v4, strict=True)]
        self.v = [vi + h6 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
                  for vi, k1, k2, k3, k4 in zip(v, a1, a2, a3, a4, strict=True)]
        self.steps += 1
        self.t = self.steps * dt


@dataclass
class BrakedTruth(PlantTruth):
    """The truth of a train with real brakes: `applied` is the force on each carriage
    body (the creep force, or the clamped actuator force), `limited` is true while the
    WSP acts, or the wheel runs past the peak of its creep curve or is locked (or, with
    the clamp, while the clamp bites).
    Slip, wheel speed and WSP state are those at the end of the period."""

    friction: list[float]  # friction brake force at the wheel, N
    electric: list[float]  # ED (positive) or traction (negative) force, N
    slip: list[float]  # creep (v - v_w) / v, 0 with the clamp
    wheel_speed: list[float]  # wheel tread speed ω r, m/s (v with the clamp)
    wsp: list[int]  # WSPState per carriage (OFF with no WSP)


class BrakedTrainModel(TrainModel):
    """The train with real brakes: actuators, creep adhesion and WSP per `params.brakes`.

    Per period: the actuators turn the held demand into friction and ED forces (with
    the WSP command of the last period); the creep law and the implicit wheel step turn
    those into the force on each carriage body, held for the carriages' RK4; then the
    WSP reads the new wheel speeds. `emergency` raises the brake limit to the emergency
    force and lifts the jerk limit.
    """

    def __init__(self, params: TrainParams, x0: Sequence[float], v0: Sequence[float]) -> None:
        super().__init__(params, x0, v0)
        b = params.brakes
        assert b is not None
        n = params.n
        self.brakes: BrakeConfig = b
        self.emergency = False
        self._actuators = [ActuatorState() for _ in range(n)] if b.actuators else None
        self.wheel_speed = list(self.v)  # rolling without slip at the start
        self._wsp = WSPTrainState.start(n, max(self.v)) if b.wsp is not None else None
        self.wsp_state: list[int] = [WSPState.OFF] * n
        self._last: BrakedTruth | None = None
        self._mu0: dict[float, float] = {}  # adhesion level -> Polach's μ0
        self._rotating = [w.rotating_mass for w in b.wheels] if b.wheels else []

    def truth(self, demand: Sequence[float] | None = None) -> PlantTruth:
        """The truth of the last period (forces need a step; before any, none act)."""
        if self._last is not None:
            return self._last
        n = self.params.n
        deformation, coupler, resistance, disturbance, phi = self._forces(self.t, self.x, self.v)
        zero = [0.0] * n
        return BrakedTruth(self.t, list(self.x), list(self.v), deformation, coupler,
                           resistance, disturbance, phi, list(demand or zero), zero, [False] * n,
                           zero, zero, zero, list(self.wheel_speed), list(self.wsp_state))

    def step(self, demand: Sequence[float], dt: float) -> PlantTruth:
        p, b = self.params, self.brakes
        n = p.n
        t, x, v = self.t, self.x, self.v
        deformation, coupler, resistance, disturbance, phi = self._forces(t, x, v)
        masses = p.masses
        creep = b.creep
        speed = self.wheel_speed if creep is not None else v

        # actuators: held demand -> friction and ED (traction) forces at the wheel
        if self._actuators is not None:
            acts = b.actuators
            assert acts is not None
            friction, electric = [0.0] * n, [0.0] * n
            for i in range(n):
                friction[i], electric[i] = actuator_step(
                    acts[i], self._actuators[i], float(demand[i]), masses[i], speed[i], dt,
                    emergency=self.emergency, wsp=self.wsp_state[i])
        else:  # the paper's ideal force: braking holds a wheel like friction, pulling drives
            friction = [max(float(u), 0.0) for u in demand]
            electric = [min(float(u), 0.0) for u in demand]

        if creep is None:  # today's clamp on what the actuators deliver
            applied, limited = [], []
            for i in range(n):
                f = friction[i] + electric[i]
                mu = p.adhesion(i, t)
                if mu is not None:
                    cap = mu * masses[i] * GRAVITY
                    f = min(max(f, -cap), cap)
                applied.append(f)
                limited.append(f != friction[i] + electric[i])
            self._integrate(applied, dt)
            slip, wheel = [0.0] * n, list(self.v)
            self.wheel_speed = wheel
        else:
            applied, new_wheel, falling = [0.0] * n, [0.0] * n, [False] * n
            mu0_of = self._mu0
            for i in range(n):
                mu = p.adhesion(i, t)
                assert mu is not None
                mu0 = mu0_of.get(mu)
                if mu0 is None:
                    mu0 = mu0_of[mu] = mu0_for_level(creep, mu)
                m = masses[i]
                applied[i], new_wheel[i], dF = wheel_step(
                    creep, mu0, v[i], speed[i], phi[i], friction[i], electric[i], m,
                    self._rotating[i], m * GRAVITY, dt, b.substeps)
                falling[i] = dF < 0.0
            old_wheel = speed
            self._integrate(applied, dt)
            self.wheel_speed = new_wheel
            vmin = creep.min_speed
            slip = [(vi - wi) / max(abs(vi), vmin) for vi, wi in zip(self.v, new_wheel,
                                                                      strict=True)]
            if self._wsp is not None:
                assert b.wsp is not None and self._actuators is not None
                inv_dt = 1.0 / dt
                decel = [(o - w) * inv_dt for o, w in zip(old_wheel, new_wheel, strict=True)]
                braking = [s.demand > 0.0 for s in self._actuators]
                done = [settled(s) for s in self._actuators]
                self.wsp_state = list(wsp_step(b.wsp, self._wsp, new_wheel, decel, braking,
                                               done, dt, self.v))
            limited = [falling[i] or self.wsp_state[i] != WSPState.OFF
                       or (new_wheel[i] == 0.0 and abs(self.v[i]) > vmin) for i in range(n)]
            wheel = list(new_wheel)
        self._last = BrakedTruth(t, list(x), list(v), deformation, coupler, resistance,
                                 disturbance, phi, list(demand), applied, limited, friction,
                                 electric, slip, wheel, list(self.wsp_state))
        return self._last
