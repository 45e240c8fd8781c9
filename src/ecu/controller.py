"""Observer-driven consensus braking law of section 3.2, one carriage.

    u_i = u_i1 + u_i2 + u_i3                      (eq. 24), brake force in N, + retards
    u_i1 = m_i [α1 (Σ_j a_ij (v_i - v_j) + a_0 (v_i - v*)) + α2 Σ_j b_ij ξ_ij]
    u_i2 = m_i δ Σ_j b_ij U'(ξ_ij / L)
    u_i3 = m_i (k_i (v_i - v*) - dv*/dt) + φ̂_i

with ξ_ij = x_i - x_j - θ_ij the deviation of the relative position from its nominal
value (m) and L the length unit of the potential field (the cm the paper states its
band in). `docs/paper-notes.md` gives the
reasons for the per-unit-mass form, the pinning weight a_0, the barrier U and L.

The controller is pure and steppable: no I/O, no globals, no bus. Its inputs are its
own measurements, its neighbours' values and time; it returns the demand and its
diagnostics. The same object runs in the reference harness and inside the ECU node.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from itertools import repeat
from operator import itemgetter, sub
from typing import NamedTuple

from ecu.observer import ObserverGains, SlidingModeObserver


@dataclass(frozen=True)
class ControllerGains:
    """Table 2 gains plus the values the paper leaves unstated (see paper-notes)."""

    alpha1: float = 120.0  # velocity consensus, 1/s
    alpha2: float = 100.0  # displacement consensus, 1/s² (on ξ in m)
    delta: float = 2.0  # potential field weight, m/s²
    k: float = 36.0  # tracking gain k_i, 1/s
    kd: float = 50.0  # k_di: bandwidth of the φ̂ filter, rad/s
    pinning: float = 1.0  # a_i0: weight of the virtual leader (desired curve)
    theta1: float = -0.01  # lower bound of the coupler deviation, m
    theta2: float = 0.01  # upper bound, m
    length_unit: float = 0.01  # L: the potential field works on ξ in this unit (m)
    gamma1: float = 0.05  # observer position gain, m/s
    gamma2: float = 3.0  # observer velocity gain, m/s² (must exceed |φ|/m)
    barrier_margin: float = 0.01  # fraction of the band where U' is held at its edge value
    layer_periods: float = 2.0  # observer boundary layer, in γ·dt (0: plain sign())


@dataclass(frozen=True)
class TermSwitches:
    """Each term can be switched off (case 3 compares with and without compensation)."""

    consensus: bool = True  # u_i1
    potential: bool = True  # u_i2
    tracking: bool = True  # the k_i / feed-forward part of u_i3
    compensation: bool = True  # the φ̂ part of u_i3 (the anti-disturbance compensation)


@dataclass(frozen=True)
class BrakingCurve:
    """Desired braking curve of the virtual leader, eq. (9): v*(t) = v0 - a_r t, v* >= 0."""

    v0: float  # m/s
    decel: float  # a_r, m/s²

    def velocity(self, t: float) -> float:
        return max(self.v0 - self.decel * t, 0.0)

    def acceleration(self, t: float) -> float:
        return -self.decel if self.v0 - self.decel * t > 0.0 else 0.0

    def at(self, t: float) -> tuple[float, float]:
        """(velocity(t), acceleration(t)) in one call: the controller needs both."""
        r = self.v0 - self.decel * t
        return (0.0 if r < 0.0 else r), (-self.decel if r > 0.0 else 0.0)  # max(r, 0.0)


class ControlOutput(NamedTuple):
    """Brake demand and diagnostics of one control period.

    Immutable like the frozen dataclass it was, and a tenth of its cost to build (a
    frozen dataclass's __init__ took 2 µs, half of a controller step at n = 6).
    """

    u: float
    u1: float
    u2: float
    u3: float
    phi_hat: float
    v_ref: float
    barrier_saturated: bool


def barrier_gradient(s: float, lo: float, hi: float) -> float:
    """dU/ds of U(s) = 2 / ((s - lo)(hi - s)), the two-sided barrier on lo < s < hi.

    For a symmetric band this is the paper's eq. (26) with its lost signs restored,
    1/(θ1² - s²) + 1/(θ2² - s²); it is zero at the band centre and grows without
    bound at either edge.
    """
    g = (s - lo) * (hi - s)
    return 2.0 * (2.0 * s - lo - hi) / (g * g)


class ConsensusBrakeController:
    """The brake ECU's control law for carriage `index` (0-based) of an n-carriage train."""

    def __init__(
        self,
        *,
        index: int,
        mass: float,
        dt: float,
        curve: BrakingCurve,
        velocity_neighbours: tuple[int, ...],
        displacement_offsets: Mapping[int, float],
        gains: ControllerGains | None = None,
        switches: TermSwitches | None = None,
    ) -> None:
        """`displacement_offsets[j]` is θ_ij, the nominal x_i - x_j for each coupled j."""
        self.index = index
        self.mass = mass
        self.dt = dt
        self.curve = curve
        self._gains = gains or ControllerGains()
        self._switches = switches or TermSwitches()
        self.velocity_neighbours = tuple(velocity_neighbours)
        self.displacement_offsets = dict(displacement_offsets)
        g = self.gains
        if not g.theta1 < 0.0 < g.theta2:
            raise ValueError("the coupler band needs theta1 < 0 < theta2")
        gains_obs = ObserverGains(g.gamma1, g.gamma2, g.kd, g.layer_periods)
        self.observer = SlidingModeObserver(mass, gains_obs, dt)
        # the neighbours' velocities, in the order of `velocity_neighbours`, come out of
        # one C-level itemgetter call (neighbours are fixed for the controller's life)
        nb = self.velocity_neighbours
        self._velocities = (itemgetter(*nb) if len(nb) > 1
                            else (lambda m, j=nb[0]: (m[j],)) if nb else (lambda m: ()))
        self._offsets = tuple(self.displacement_offsets.items())
        self._prepare()

    @property
    def gains(self) -> ControllerGains:
        return self._gains

    @gains.setter
    def gains(self, gains: ControllerGains) -> None:
        self._gains = gains
        self._prepare()

    @property
    def switches(self) -> TermSwitches:
        return self._switches

    @switches.setter
    def switches(self, switches: TermSwitches) -> None:
        self._switches = switches
        self._prepare()

    def _prepare(self) -> None:
        """What `step` reads of the gains and switches, in one tuple (one lookup a step)."""
        g, sw = self._gains, self._switches
        lo, hi = g.theta1 / g.length_unit, g.theta2 / g.length_unit
        margin = g.barrier_margin * (hi - lo)
        self._band = (lo, hi, lo + margin, hi - margin)
        self._law = (g.alpha1, g.alpha2, g.delta, g.k, g.pinning, g.length_unit,
                     sw.consensus, sw.potential, sw.tracking, sw.compensation)

    def step(
        self,
        t: float,
        x: float,
        v: float,
        neighbour_v: Mapping[int, float],
        neighbour_x: Mapping[int, float],
        brake_limited: bool = False,
    ) -> ControlOutput:
        """One control period: measurements in, brake demand (N) and diagnostics out.

        `brake_limited` is the wheel-slide protection's flag for the last period
        (the brake force did not follow the demand); it only affects the observer.
        """
        (alpha1, alpha2, delta, k, pinning, unit, consensus, potential, tracking,
         compensation) = self._law
        m = self.mass
        v_ref, a_ref = self.curve.at(t)
        phi_hat = self.observer.correct(x, v, brake_limited)

        u1 = u2 = 0.0
        saturated = False
        if consensus or potential:
            # Σ_j (v - v_j) in neighbour order, summed by sum() as ever (its result, not
            # a rearrangement: (n-1) v - Σ v_j would round differently)
            velocity_sum = sum(map(sub, repeat(v), self._velocities(neighbour_v)))
            velocity_sum += pinning * (v - v_ref)
            displacement_sum = 0.0
            gradient_sum = 0.0
            lo, hi, lo_in, hi_in = self._band
            for j, offset in self._offsets:
                xi = x - neighbour_x[j] - offset
                displacement_sum += xi
                s = xi / unit
                if s < lo_in or s > hi_in:
                    saturated = True
                    s = min(max(s, lo_in), hi_in)
                # barrier_gradient(s, lo, hi), written out (same operations, same order)
                w = (s - lo) * (hi - s)
                gradient_sum += 2.0 * (2.0 * s - lo - hi) / (w * w)
            if consensus:
                u1 = m * (alpha1 * velocity_sum + alpha2 * displacement_sum)
            if potential:
                u2 = m * delta * gradient_sum
        u3 = 0.0
        if tracking:
            u3 += m * (k * (v - v_ref) - a_ref)
        if compensation:
            u3 += phi_hat
        u = u1 + u2 + u3
        self.observer.predict(u)
        return _new(ControlOutput, (u, u1, u2, u3, phi_hat, v_ref, saturated))


_new = tuple.__new__  # ControlOutput._make without its call: a ControlOutput of 7 values
