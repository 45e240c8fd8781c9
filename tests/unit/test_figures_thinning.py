"""Long lines are drawn through fewer points without changing the picture: `envelope`
keeps every span's first, last, lowest and highest point and the breaks at NaN, and
`plot_steps` draws the same step path through the points where the level changes."""

from __future__ import annotations

import numpy as np
import pytest

from hil.results.figures import LINE_SPANS, envelope, plot_line, plot_steps, pyplot


def _spans(x: np.ndarray) -> np.ndarray:
    return np.minimum(((x - x[0]) * (LINE_SPANS / (x[-1] - x[0]))).astype(int), LINE_SPANS - 1)


@pytest.mark.parametrize("seed", range(4))
def test_envelope_keeps_each_spans_extremes_and_ends(seed: int) -> None:
    rng = np.random.default_rng(seed)
    x = np.cumsum(rng.random(25_000)) * 1e-3
    y = np.cumsum(rng.normal(size=25_000))
    y[rng.integers(0, 25_000, 30)] = np.nan
    tx, ty = envelope(x, y)
    assert len(ty) < len(y) / 2
    assert tx[0] == x[0] and tx[-1] == x[-1]
    assert np.all(np.diff(tx) > 0)  # a subsequence, in order
    assert np.nanmin(ty) == np.nanmin(y) and np.nanmax(ty) == np.nanmax(y)
    full, thin = _spans(x), _spans(tx)
    for s in np.unique(full):
        here, kept = y[full == s], ty[thin == s]
        if np.isfinite(here).any():
            assert np.nanmin(kept) == np.nanmin(here) and np.nanmax(kept) == np.nanmax(here)
    # every NaN (a break in the line) is kept with its neighbours
    nan = np.flatnonzero(np.isnan(y))
    for i in nan:
        for j in (i - 1, i, i + 1):
            if 0 <= j < len(x):
                assert x[j] in set(tx.tolist())


def test_short_or_empty_lines_are_drawn_as_they_are() -> None:
    x = np.arange(100.0)
    assert envelope(x, np.sin(x))[1].size == 100
    _, ty = envelope(np.arange(30_000.0), np.full(30_000, np.nan))
    assert len(ty) == 1 and np.isnan(ty[0])  # nothing to draw either way


def test_plot_line_and_steps_keep_the_limits_and_the_path() -> None:
    plt = pyplot()
    x = np.linspace(0.0, 25.0, 25_000)
    y = np.sin(x * 40) + x
    flags = (np.sin(x) > 0.3).astype(float) * 0.8 + 2
    fig, (a, b) = plt.subplots(2, 1)
    try:
        a.plot(x, y)
        b.step(x, flags, where="post")
        a.relim(), b.relim()
        fig2, (c, d) = plt.subplots(2, 1)
        (line,) = plot_line(c, x, y)
        (steps,) = plot_steps(d, x, flags)
        assert len(line.get_xdata()) < 25_000 and line.get_snap() is False
        assert len(steps.get_xdata()) < 100 and steps.get_snap() is False
        assert c.dataLim.bounds == pytest.approx(a.dataLim.bounds, abs=0)
        assert d.dataLim.bounds == pytest.approx(b.dataLim.bounds, abs=0)
        # the step path visits the same (x, level) corners
        full = b.lines[0].get_path().vertices
        thin = steps.get_path().vertices
        corners = {tuple(v) for v in full}
        assert {tuple(v) for v in thin} <= corners
        plt.close(fig2)
    finally:
        plt.close(fig)
