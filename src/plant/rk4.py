"""One RK4 step of the ideal train, written out for a given n: `TrainModel.step`'s fast path.

`TrainModel._forces`, `_accel` and `_integrate` compute the step with lists, a
comprehension per stage and term. This module writes the same arithmetic out as
straight-line Python for n carriages: every carriage's and coupler's value is a local
variable, so a step costs its floating-point operations and little else (no list, zip
or tuple per stage and carriage). The source is generated once per (n, disturbed) and
compiled with `exec`, as `collections.namedtuple` and `dataclasses` do.

Each expression is the list code's expression, operand for operand, in the same order:
the results are the same doubles (tests/unit/test_rk4.py holds the two paths equal bit
for bit, and tests/unit/test_brakes.py holds the ideal trace to a digest of the plant
before any of this). Change the arithmetic in `plant.model` and here together.

The track term m g sin θ + 0.004 m D of carriage i comes from `regions[i]`, the track
region its position was in at the period's start (`TrainModel._region_params`): its
fixed term, or the interpolation on its segment, while the stage's position stays in
that region's [lo, hi); otherwise from `track(x, i)`, the list code's
`TrainModel._track_term`. NaN fails both comparisons, so it takes the list code too.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from functools import cache
from typing import Any

# rk4(x, v, b, d1, d2, d4, h2, dt, h6, regions, track, P)
#   -> (deformation, coupler, resistance, phi, x_new, v_new)
Rk4 = Callable[..., tuple[list[float], list[float], list[float], list[float], list[float],
                          list[float]]]


def constants(gaps: Sequence[float], stiffness: Sequence[float],
              hardening: Sequence[float], davis: Sequence[tuple[float, float, float]],
              inv_mass: Sequence[float], mass_terms: Sequence[tuple[float, float]]
              ) -> tuple[float, ...]:
    """The `P` argument: the train's constants in the order the generated code unpacks
    (`mass_terms`: m g and 0.004 m of each carriage)."""
    return (*gaps, *stiffness, *hardening, *(d[0] for d in davis), *(d[1] for d in davis),
            *(d[2] for d in davis), *inv_mass, *(t[0] for t in mass_terms),
            *(t[1] for t in mass_terms))


def source(n: int, disturbed: bool) -> str:
    """The Python source of `rk4` for n carriages (with disturbances d_i(t) or without)."""
    cars, joints = range(n), range(n - 1)

    def names(fmt: str, idx: range) -> str:
        return ", ".join(fmt.format(i) for i in idx) + ","

    out = ["def rk4(x, v, b, d1, d2, d4, h2, dt, h6, regions, track, P, "
           "copysign=math.copysign):",
           f"    {names('x{}', cars)} = x",
           f"    {names('v{}', cars)} = v",
           f"    {names('b{}', cars)} = b",
           # gaps, κ, ε per coupler; Davis c0, c1, c2 and 1/m per carriage
           f"    {names('g{}', joints)} {names('k{}', joints)} {names('e{}', joints)} "
           f"{names('p{}', cars)} {names('q{}', cars)} {names('w{}', cars)} "
           f"{names('m{}', cars)} {names('n{}', cars)} {names('o{}', cars)} = P",
           # each carriage's track region: [lo, hi), fixed term, segment
           "    " + " ".join(f"({names(f'r{{}}_{i}', range(9))})," for i in cars) + " = regions"]
    if disturbed:
        out += [f"    {names('d1_{}', cars)} = d1", f"    {names('d2_{}', cars)} = d2",
                f"    {names('d4_{}', cars)} = d4"]

    def stage(s: int, xs: str, vs: str, dist: str) -> None:
        """Lines that set a{s}_i, the accelerations at positions xs.format(i) and
        velocities vs.format(i), with the disturbance names dist.format(i)."""
        pos = [xs.format(i) for i in cars]
        for i, p in enumerate(pos):
            # r0..r8: lo, hi, fixed, start, length, grade, Δgrade, curvature, Δcurvature;
            # out of [lo, hi) (or NaN): TrainModel._track_term finds the region
            out.append(f"    if r0_{i} <= {p} < r1_{i}:")
            out.append(f"        T{i} = r2_{i} if r2_{i} is not None else "
                       f"n{i} * (r5_{i} + (w := ({p} - r3_{i}) / r4_{i}) * r6_{i}) "
                       f"+ o{i} * (r7_{i} + w * r8_{i})")
            out.append("    else:")
            out.append(f"        T{i} = track({p}, {i})")
        first = s == 1  # the truth of the period: keep Δl, Φ, f and φ
        for j in joints:  # Δl = x_j - x_{j+1} - gap; Φ = κ (1 + ε Δl²) Δl
            if first:
                out.append(f"    D{j} = {pos[j]} - {pos[j + 1]} - g{j}")
                out.append(f"    C{j} = k{j} * (1.0 + e{j} * D{j} * D{j}) * D{j}")
            else:
                out.append(f"    z = {pos[j]} - {pos[j + 1]} - g{j}")
                out.append(f"    c{j} = k{j} * (1.0 + e{j} * z * z) * z")
        coupler = "C{}" if first else "c{}"
        for i in cars:
            vel = vs.format(i)
            ahead = coupler.format(i - 1) if i > 0 else "0.0"
            behind = coupler.format(i) if i < n - 1 else "0.0"
            d = dist.format(i) if disturbed else "0.0"
            # f = Davis (zero at standstill, opposing v) + track; φ = Φ_{i-1} - Φ_i - f + d
            out.append(f"    s = abs({vel})")
            running = f"(copysign(p{i} + q{i} * s + w{i} * s * s, {vel}) if {vel} != 0.0 else 0.0)"
            if first:
                out.append(f"    R{i} = {running} + T{i}")
                out.append(f"    P{i} = {ahead} - {behind} - R{i} + {d}")
                out.append(f"    a1_{i} = (P{i} - b{i}) * m{i}")
            else:
                out.append(f"    a{s}_{i} = ({ahead} - {behind} - ({running} + T{i}) + {d} "
                           f"- b{i}) * m{i}")

    stage(1, "x{}", "v{}", "d1_{}")
    for i in cars:
        out.append(f"    X2_{i} = x{i} + h2 * v{i}")
        out.append(f"    V2_{i} = v{i} + h2 * a1_{i}")
    stage(2, "X2_{}", "V2_{}", "d2_{}")
    for i in cars:
        out.append(f"    X3_{i} = x{i} + h2 * V2_{i}")
        out.append(f"    V3_{i} = v{i} + h2 * a2_{i}")
    stage(3, "X3_{}", "V3_{}", "d2_{}")
    for i in cars:
        out.append(f"    X4_{i} = x{i} + dt * V3_{i}")
        out.append(f"    V4_{i} = v{i} + dt * a3_{i}")
    stage(4, "X4_{}", "V4_{}", "d4_{}")
    new_x = ", ".join(f"x{i} + h6 * (v{i} + 2.0 * V2_{i} + 2.0 * V3_{i} + V4_{i})"
                      for i in cars)
    new_v = ", ".join(f"v{i} + h6 * (a1_{i} + 2.0 * a2_{i} + 2.0 * a3_{i} + a4_{i})"
                      for i in cars)
    out.append(f"    return ([{', '.join(f'D{j}' for j in joints)}], "
               f"[{', '.join(f'C{j}' for j in joints)}], "
               f"[{', '.join(f'R{i}' for i in cars)}], [{', '.join(f'P{i}' for i in cars)}], "
               f"[{new_x}], [{new_v}])")
    return "\n".join(out) + "\n"


@cache
def compiled(n: int, disturbed: bool) -> Rk4:
    """The compiled `rk4` for n carriages (once per process and (n, disturbed))."""
    namespace: dict[str, Any] = {"math": math}
    exec(compile(source(n, disturbed), f"<plant.rk4 n={n}>", "exec"), namespace)
    fn: Rk4 = namespace["rk4"]
    return fn
