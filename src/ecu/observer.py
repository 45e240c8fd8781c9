"""Sliding-mode disturbance observer of eq. (11)-(22), one carriage.

The observer runs on the carriage's own measured position and velocity and on its
own brake demand. Its velocity channel slides on e2 = v - v̂; once sliding, the
average of the switching term γ2·sign(e2) equals φ/m (the equivalent output
injection, eq. (19)). A first-order low-pass filter of bandwidth `bandwidth` turns
that switching term into the estimate φ̂ = m · LPF(γ2 sign(e2)) in newtons.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


def switching(error: float, layer: float) -> float:
    """sign(error) outside a boundary layer of half-width `layer`, linear inside it.

    A discrete-time sign() chatters at the sampling rate with amplitude γ·dt; the
    boundary layer (quasi-sliding mode) keeps the finite-time reaching of sign() for
    large errors and removes the chatter once sliding (paper-notes, eq. 11).
    """
    if layer <= 0.0:
        return 1.0 if error > 0.0 else (-1.0 if error < 0.0 else 0.0)
    r = error / layer
    return 1.0 if r > 1.0 else (-1.0 if r < -1.0 else r)


@dataclass(frozen=True)
class ObserverGains:
    """γ1 (m/s), γ2 (m/s²), the φ̂ filter bandwidth (rad/s) and the boundary layer.

    The layer is given in control periods: e.g. 2.0 means a half-width of 2·γ·dt.
    0 gives the plain sign() of the paper.
    """

    gamma1: float
    gamma2: float
    bandwidth: float
    layer_periods: float = 2.0


class SlidingModeObserver:
    """Discrete-time form (forward Euler at the control period, like an ECU would run it)."""

    def __init__(self, mass: float, gains: ObserverGains, dt: float) -> None:
        if mass <= 0 or dt <= 0:
            raise ValueError("mass and dt must be positive")
        self.mass = mass
        self.gains = gains
        self.dt = dt
        self._alpha = 1.0 - math.exp(-gains.bandwidth * dt)
        self._layer1 = gains.layer_periods * gains.gamma1 * dt
        self._layer2 = gains.layer_periods * gains.gamma2 * dt
        self._gamma1 = gains.gamma1
        self._gamma2 = gains.gamma2
        self.x_hat: float | None = None
        self.v_hat = 0.0
        self.e1 = 0.0
        self.e2 = 0.0
        self._s1 = 0.0
        self._s2 = 0.0
        self._phi_acc = 0.0  # filtered switching term, m/s²

    @property
    def phi_hat(self) -> float:
        """The lumped disturbance estimate φ̂ in N (positive forward, like φ)."""
        return self.mass * self._phi_acc

    def correct(self, x: float, v: float, brake_limited: bool = False) -> float:
        """Take this period's measurement; return φ̂ (N) for this period's control.

        `brake_limited` says the brake force of the last period fell short of the demand
        (adhesion limit, reported by the wheel-slide protection). The prediction of v̂
        used that demand, so it is wrong by the unknown shortfall: the observer re-syncs
        to the measurement and holds φ̂ instead of learning the shortfall as a
        disturbance (conditional integration; without it the estimate winds up to
        m·γ2 during a skid and takes seconds to slide again, paper-notes).
        """
        if self.x_hat is None or brake_limited:
            self.x_hat, self.v_hat = x, v
        e1 = self.e1 = x - self.x_hat
        e2 = self.e2 = v - self.v_hat
        # gamma * switching(e, layer), written out (same operations, same order)
        layer = self._layer1
        if layer <= 0.0:
            r = 1.0 if e1 > 0.0 else (-1.0 if e1 < 0.0 else 0.0)
        else:
            r = e1 / layer
            r = 1.0 if r > 1.0 else (-1.0 if r < -1.0 else r)
        self._s1 = self._gamma1 * r
        layer = self._layer2
        if layer <= 0.0:
            r = 1.0 if e2 > 0.0 else (-1.0 if e2 < 0.0 else 0.0)
        else:
            r = e2 / layer
            r = 1.0 if r > 1.0 else (-1.0 if r < -1.0 else r)
        s2 = self._s2 = self._gamma2 * r
        if not brake_limited:
            self._phi_acc += self._alpha * (s2 - self._phi_acc)
        return self.mass * self._phi_acc

    def predict(self, brake_demand: float) -> None:
        """Advance x̂, v̂ over one period with the demand that was sent (eq. (11))."""
        assert self.x_hat is not None, "predict() before the first correct()"
        self.x_hat += self.dt * (self.v_hat + self._s1)
        self.v_hat += self.dt * (-brake_demand / self.mass + self._s2)
