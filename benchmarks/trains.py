"""The scenario every benchmark runs for a train of n carriages (imported by the scripts).

Case 1 with n carriages; for n > 12, α1 at 90 % of the discrete-time bound,
0.9 (2/dt - k)/(n + 1): Table 2's α1 = 120 diverges at 1 ms from n = 16 on, since
(α1 (n + a_0) + k) dt > 2 (docs/paper-notes.md).
"""

from __future__ import annotations

from dataclasses import replace

from hil.scenario import Scenario, load_scenario


def train_scenario(n: int, end: float | None = None, case: str = "case1") -> Scenario:
    """`case` with n carriages and a stable α1, stopped at `end` s (None: its own end)."""
    s = load_scenario(case)
    if n != s.n:
        s = s.with_carriages(n)
    if n > 12:
        alpha1 = 0.9 * (2 / s.dt - s.gains.k) / (n + 1)
        s = replace(s, gains=replace(s.gains, alpha1=min(alpha1, s.gains.alpha1)))
    return s.with_end(end) if end else s
