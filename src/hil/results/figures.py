"""PNG figures of a run, in the layout of the paper's Figures 3-17.

One look across every figure a run or an analysis writes: carriage k has the same colour
everywhere (`carriage_colour`), couplers have their own palette, speeds are km/h, forces
kN, displacements cm, and every line drawn has a legend entry. Brake forces span five
decades (a 10 kN service brake, MN demands while the wheels slide), so their axis is
linear within ±50 kN and logarithmic beyond, with ticks that cannot collide
(`force_axis`).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from functools import cache
from pathlib import Path
from types import ModuleType

import numpy as np

from hil.results.drawing import FigureJob, draw_figures
from hil.results.trace import Trace
from plant.units import KMH_PER_MS

#: Brake force axis: linear within ±FORCE_LINEAR_KN, logarithmic beyond.
FORCE_LINEAR_KN = 50.0
#: Up to this many carriages each gets a legend entry; beyond, a colour bar says which.
LEGEND_MAX = 10
#: A solid line of more than 4 x this many points is drawn through the extremes of this
#: many equal spans of its x range (`envelope`): more spans than any axes has pixels.
LINE_SPANS = 2048
FIGURE_NAMES = ("velocity.png", "displacement.png", "tracking_error.png", "observer_c{c}.png",
                "brake_force.png")

Progress = Callable[[int, int], None]


def pyplot() -> ModuleType:
    """matplotlib.pyplot on the Agg backend, imported on first use: importing matplotlib
    takes about a second, which a run or an analysis without figures does not pay."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def envelope(x: np.ndarray, y: np.ndarray, spans: int = LINE_SPANS
             ) -> tuple[np.ndarray, np.ndarray]:
    """The points of a solid line (x ascending) that draw it: in each of `spans` equal
    spans of x the first, the last, the lowest and the highest point, and every NaN
    with its neighbours (where the line breaks). Through them the line covers the same
    range in every span as through all points, so at fewer pixels than spans across
    the axes it draws the same picture (up to antialiasing) with a fraction of the
    points: a 25 s trace has 25 000 per line. Limits (autoscale) are the same too:
    the first, last, lowest and highest points are kept."""
    count = len(y)
    if count <= 4 * spans:
        return x, y
    finite = ~np.isnan(y)
    if not finite.any():
        return x[:1], y[:1]  # draws nothing, as the whole line would
    width = float(x[-1] - x[0])
    if not width > 0:
        return x, y
    span = np.minimum(((x - x[0]) * (spans / width)).astype(np.int64), spans - 1)
    starts = np.flatnonzero(np.diff(span, prepend=-1))
    ends = np.append(starts[1:], count)
    which = np.repeat(np.arange(len(starts)), ends - starts)
    index = np.arange(count)
    keep = np.zeros(count, dtype=bool)
    keep[starts] = keep[ends - 1] = True
    for values, extreme in ((np.where(finite, y, np.inf), np.minimum),
                            (np.where(finite, y, -np.inf), np.maximum)):
        at = extreme.reduceat(values, starts)
        first = np.minimum.reduceat(np.where(values == at[which], index, count), starts)
        keep[first[first < count]] = True
    if not finite.all():
        gaps = ~finite
        keep |= gaps
        keep[1:] |= gaps[:-1]
        keep[:-1] |= gaps[1:]
    sel = np.flatnonzero(keep)
    return x[sel], y[sel]


#: Agg snaps a path of horizontal and vertical segments to whole pixels only when it has
#: at most this many vertices (matplotlib's path_converters.h, SNAP_AUTO).
SNAP_MAX_VERTICES = 1024


def plot_line(ax, x: np.ndarray, y: np.ndarray, *fmt: str, **kwargs):
    """``ax.plot(x, y, ...)`` of a solid line through `envelope`'s points. A thinned line
    is not snapped to pixels, as the whole one is not: it has more vertices than
    SNAP_MAX_VERTICES, and a flat stretch of few points would be snapped."""
    thin_x, thin_y = envelope(x, y)
    if len(thin_y) < len(y):
        kwargs.setdefault("snap", False)
    return ax.plot(thin_x, thin_y, *fmt, **kwargs)


def plot_steps(ax, x: np.ndarray, y: np.ndarray, **kwargs):
    """``ax.step(x, y, where="post", ...)`` through the points where the level changes
    (the first, the last and every one whose value differs from the one before): the
    same path, and snapped only if the whole one would be (2n - 1 vertices)."""
    if len(y) > 2:
        keep = np.ones(len(y), dtype=bool)
        keep[1:-1] = y[1:-1] != y[:-2]  # NaN differs from everything: kept
        if 2 * len(y) - 1 > SNAP_MAX_VERTICES:
            kwargs.setdefault("snap", False)
        x, y = x[keep], y[keep]
    return ax.step(x, y, where="post", **kwargs)


def carriage_colour(k: int, n: int) -> tuple[float, float, float, float]:
    """The colour of carriage k (1-based) of n in every figure: tab10, or viridis beyond 10."""
    import matplotlib

    if n <= 10:
        return matplotlib.colormaps["tab10"](k - 1)
    return matplotlib.colormaps["viridis"](0.0 if n == 1 else (k - 1) / (n - 1))


def coupler_colour(i: int, n: int) -> tuple[float, float, float, float]:
    """Coupler i (between carriages i and i+1): a palette of its own, not a carriage's."""
    import matplotlib

    if n - 1 <= 8:
        return matplotlib.colormaps["Dark2"](i - 1)
    return matplotlib.colormaps["plasma"](0.85 * (i - 1) / max(n - 2, 1))


def carriage_legend(ax, fig, n: int, *, loc: str = "best", ncol: int = 2) -> None:
    """A legend of every line, or for long trains a colour bar of the carriage numbers."""
    if n <= LEGEND_MAX:
        ax.legend(fontsize=7, ncol=ncol, loc=loc)
        return
    handles, labels = ax.get_legend_handles_labels()
    keep = [(h, lab) for h, lab in zip(handles, labels, strict=True)
            if not lab.startswith("carriage")]
    if keep:
        ax.legend(*zip(*keep, strict=True), fontsize=7, loc=loc)
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize

    mappable = ScalarMappable(norm=Normalize(1, n), cmap="viridis")
    fig.colorbar(mappable, ax=ax, label="carriage", pad=0.01)


def force_axis(ax, values_kn: np.ndarray) -> None:
    """Symlog brake-force axis whose tick labels never overlap: 0, ±25, then decades."""
    from matplotlib.ticker import FixedLocator, FuncFormatter, NullLocator

    finite = values_kn[np.isfinite(values_kn)]
    top = float(finite.max()) if finite.size else FORCE_LINEAR_KN
    bottom = float(finite.min()) if finite.size else 0.0
    ax.set_yscale("symlog", linthresh=FORCE_LINEAR_KN, linscale=2.0)
    ticks = [0.0, FORCE_LINEAR_KN / 2]
    if bottom < 0:
        ticks.append(-FORCE_LINEAR_KN / 2)
    decade = 100.0
    while decade <= max(abs(top), abs(bottom)) * 1.01:
        if top >= decade:
            ticks.append(decade)
        if bottom <= -decade:
            ticks.append(-decade)
        decade *= 10
    ax.yaxis.set_major_locator(FixedLocator(sorted(ticks)))
    ax.yaxis.set_major_formatter(FuncFormatter(_force_label))
    ax.yaxis.set_minor_locator(NullLocator())
    for side in ("left", "right"):  # each shown where rcParams put minor ticks
        ax.add_artist(_minor_marks()(ax, FORCE_MINOR_KN, side))


#: The brake-force axis' minor tick locations (kN): 2..9 per decade, 10..40 in the
#: linear part.
FORCE_MINOR_KN = tuple(sorted(
    [s * m * 10.0 ** e for s in (-1, 1) for e in range(2, 8) for m in range(2, 10)]
    + [s * v for s in (-1, 1) for v in (10.0, 20.0, 30.0, 40.0)]))


@cache
def _minor_marks() -> type:
    """The y axis' minor tick marks as one line of tick markers, at the locations in view.

    matplotlib builds a Tick (two lines, two texts) for every minor location and
    constrained layout measures each on every pass: on the brake-force figure that was
    most of the cost of all figures of a run (docs/performance.md, "Capture analysis").
    A tick's mark is a TICKLEFT marker at x = 0 in the axis' tick transform; this line
    is that marker, with the minor tick's size, width and colour, at every location
    inside the view, so the picture is the same (a test compares the pixels, for the
    default style and for ticks inside on both sides). It follows the rcParams in force
    when it is made (ytick.direction, .color, .minor.size, .minor.width, .left/.right and
    .minor.left/.minor.right), not a later `tick_params`; it is added with `add_artist`
    (no autoscaling) and kept out of the layout."""
    import matplotlib as mpl
    from matplotlib.lines import Line2D
    from matplotlib.markers import TICKLEFT, TICKRIGHT

    class MinorMarks(Line2D):
        def __init__(self, ax, locations: Sequence[float], side: str = "left") -> None:
            rc = mpl.rcParams
            direction = rc["ytick.direction"]
            outward, inward = (TICKLEFT, TICKRIGHT) if side == "left" else (TICKRIGHT,
                                                                              TICKLEFT)
            marker: int | str = {"out": outward, "in": inward}.get(direction, "_")
            colour = rc["ytick.color"]
            super().__init__([], [], linestyle="none", marker=marker,  # type: ignore[arg-type]
                             color=colour,
                             markeredgecolor=colour, markersize=rc["ytick.minor.size"],
                             markeredgewidth=rc["ytick.minor.width"],
                             # drawn right after the axis (its major ticks and grid), as
                             # the axis drew its minor ticks, and before the data
                             zorder=ax.yaxis.get_zorder() + 0.01,
                             transform=ax.get_yaxis_transform(
                                 which="tick1" if side == "left" else "tick2"),
                             clip_on=False)
            self.set_in_layout(False)  # inside the major tick labels' room, as ticks are
            self._axis, self._locations = ax.yaxis, np.asarray(locations, dtype=float)
            self._x = 0.0 if side == "left" else 1.0
            shown = ((rc["ytick.left"] and rc["ytick.minor.left"]) if side == "left"
                     else (rc["ytick.right"] and rc["ytick.minor.right"]))
            self.set_visible(bool(shown))

        def draw(self, renderer) -> None:
            if not self.get_visible():
                return
            lo, hi = sorted(self._axis.get_view_interval())
            ys = self._locations[(self._locations >= lo) & (self._locations <= hi)]
            self.set_data(np.full(len(ys), self._x), ys)
            super().draw(renderer)

    return MinorMarks


def _force_label(value: float, _pos: int) -> str:
    if value == 0:
        return "0"
    exponent = math.log10(abs(value))
    if abs(exponent - round(exponent)) < 1e-9 and abs(value) >= 100:
        return f"${'-' if value < 0 else ''}10^{{{round(exponent)}}}$"
    return f"{value:g}".replace("-", "−")


def _zoom_windows(t: np.ndarray, events: Sequence[tuple[float, str]]) -> list[tuple[float, float,
                                                                                    str]]:
    end = float(t[-1])
    wins = [(0.0, min(0.15, end), "start")]
    for want, before, after, name in (("adhesion recovered", 0.05, 0.2, "after recovery"),
                                      ("disturbance on", 0.0, 2.0, "with disturbance")):
        for te, label in events:
            if label == want and te < end:
                wins.append((te - before, min(te + after, end), name))
                break
    return wins


def _save(fig, path: Path) -> Path:
    fig.savefig(path, dpi=110)
    pyplot().close(fig)
    return path


def _zoomed(t: np.ndarray, zooms, draw, ylabel: str, title: str, path: Path, n: int) -> Path:
    """The whole run on the left, then one narrow panel per zoom window."""
    fig, axes = pyplot().subplots(1, 1 + len(zooms), figsize=(5 + 3.5 * len(zooms), 4),
                             gridspec_kw={"width_ratios": [2] + [1] * len(zooms)},
                             layout="constrained")
    for ax, (t0, t1, name) in zip(axes, [(t[0], t[-1], "whole run"), *zooms], strict=True):
        draw(ax, (t >= t0) & (t <= t1))
        ax.set_xlabel("t [s]")
        ax.set_title(name, fontsize=9)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel(ylabel)
    carriage_legend(axes[0], fig, n)
    fig.suptitle(title)
    return _save(fig, path)


def _per_carriage(ax, t, values, label_fmt: str, scale: float = 1.0) -> None:
    n = values.shape[1]
    for i in range(n):
        plot_line(ax, t, values[:, i] * scale, lw=1.0, color=carriage_colour(i + 1, n),
                  label=label_fmt.format(i + 1))


def brake_force_figure(tr: Trace, path: Path, title: str) -> Path:
    """Demand and applied force per carriage, applied drawn over the demand.

    Where the adhesion limit holds the applied force below the demand, the demand stands
    out in the light shade of the carriage's colour; where they agree, the applied line
    covers it. A capture has no applied force (it is not on the bus): the legend says so.
    """
    n, t = tr.n, tr.t
    ncols = 1 if n <= 3 else 2 if n <= 8 else 4
    nrows = math.ceil(n / ncols)
    fig, axes = pyplot().subplots(nrows, ncols, figsize=(5 * ncols, 2.5 * nrows + 0.8),
                             sharex=True, sharey=True, squeeze=False, layout="constrained")
    u, applied = tr.u / 1e3, tr.applied / 1e3
    known = bool(np.isfinite(applied).any())
    for i in range(nrows * ncols):
        ax = axes[i // ncols, i % ncols]
        if i >= n:
            ax.set_visible(False)
            continue
        colour = carriage_colour(i + 1, n)
        plot_line(ax, t, u[:, i], lw=0.8, color=colour, alpha=0.4 if known else 1.0,
                  label="demand u (ECU command)")
        if known:
            plot_line(ax, t, applied[:, i], lw=1.5, color=colour, zorder=3,
                      label="applied (after the adhesion limit)")
        else:  # a legend entry without a line: there is nothing to draw
            ax.plot([], [], ls="none", label="applied: not on the bus")
        force_axis(ax, np.concatenate([u.ravel(), applied.ravel()]))
        ax.set_title(f"carriage {i + 1}", fontsize=9, color=colour, loc="left")
        ax.grid(alpha=0.3, which="major")
        ax.legend(fontsize=7, loc="upper right")
        if i % ncols == 0:
            ax.set_ylabel("force [kN]")
        if i // ncols == nrows - 1 or i + ncols >= n:
            ax.set_xlabel("t [s]")
            ax.xaxis.set_tick_params(labelbottom=True)
    fig.suptitle(f"{title}: brake force demanded and applied (positive = braking; linear "
                 f"within ±{FORCE_LINEAR_KN:g} kN, logarithmic beyond)", fontsize=10)
    return _save(fig, path)


def make_figures(trace: Trace, out: Path, *, title: str, band: tuple[float, ...],
                 events: Sequence[tuple[float, str]] = (),
                 progress: Progress | None = None, workers: int | None = None) -> list[Path]:
    """Write velocity, displacement, tracking error, observer and brake-force figures.

    `band` is (θ1, θ2), drawn dotted on the displacement figure; () when not known.
    `progress(done, total)` is called before the first figure and after each one: drawing
    them takes seconds, longer than some runs. `workers`: processes that draw them
    (`hil.results.drawing.draw_figures`; default every usable core).
    """
    return draw_figures(figure_jobs(trace, out, title=title, band=band, events=events),
                        progress=progress, workers=workers)


def figure_jobs(trace: Trace, out: Path, *, title: str, band: tuple[float, ...],
                events: Sequence[tuple[float, str]] = ()) -> list[FigureJob]:
    """`make_figures`' figures as jobs for `draw_figures` (in FIGURE_NAMES' order)."""
    tr = trace.view()
    if tr.length == 0:
        return []
    pyplot()  # imported here, before any worker is forked: they inherit it
    t, n = tr.t, tr.n
    zooms = _zoom_windows(t, events)

    def velocity(ax, sel) -> None:
        ax.plot(t[sel], tr.v_ref[sel] * KMH_PER_MS, "k--", lw=1.2, label="v* (desired)")
        _per_carriage(ax, t[sel], tr.v[sel], "carriage {}", KMH_PER_MS)

    def velocity_figure() -> Path:
        return _zoomed(t, zooms, velocity, "velocity [km/h]",
                       f"{title}: velocity of each carriage", out / "velocity.png", n)

    def displacement_figure() -> Path:
        fig, ax = pyplot().subplots(figsize=(8, 4), layout="constrained")
        for i in range(n - 1):
            plot_line(ax, t, tr.dl[:, i] * 100.0, lw=1.0, color=coupler_colour(i + 1, n),
                      label=f"coupler {i + 1}–{i + 2}")
        for j, b in enumerate(band):
            ax.axhline(b * 100, color="r", ls=":", lw=1,
                       label="band θ1, θ2" if j == 0 else None)
        ax.set_xlabel("t [s]")
        ax.set_ylabel("relative displacement Δl [cm]")
        ax.set_title(f"{title}: relative displacement of adjacent carriages", fontsize=10)
        ax.legend(fontsize=7, ncol=3 if n <= LEGEND_MAX else 6)
        ax.grid(alpha=0.3)
        return _save(fig, out / "displacement.png")

    def tracking(ax, sel) -> None:
        err = (tr.v[sel] - tr.v_ref[sel][:, None]) * KMH_PER_MS
        _per_carriage(ax, t[sel], err, "carriage {}")
        ax.axhline(0.1, color="grey", ls=":", lw=0.8, label="±0.1 km/h")
        ax.axhline(-0.1, color="grey", ls=":", lw=0.8)

    def tracking_figure() -> Path:
        return _zoomed(t, zooms, tracking, "tracking error v − v* [km/h]",
                       f"{title}: velocity tracking error", out / "tracking_error.png", n)

    c = 1 if n > 1 else 0

    def observer_figure() -> Path:
        colour = carriage_colour(c + 1, n)
        fig, axes = pyplot().subplots(2, 1, figsize=(8, 5), sharex=True,
                                      gridspec_kw={"height_ratios": [2, 1]},
                                      layout="constrained")
        axes[0].plot(t, tr.phi[:, c] / 1e3, "k", lw=1.2, label=f"φ{c + 1} actual")
        axes[0].plot(t, tr.phi_hat[:, c] / 1e3, "--", color=colour, lw=1.0,
                     label=f"φ̂{c + 1} estimate")
        axes[0].set_ylabel("lumped disturbance [kN]")
        axes[0].legend(fontsize=8)
        axes[0].grid(alpha=0.3)
        plot_line(axes[1], t, (tr.phi_hat[:, c] - tr.phi[:, c]) / 1e3, color=colour, lw=0.8,
                  label=f"φ̂{c + 1} − φ{c + 1}")
        axes[1].set_ylabel("error [kN]")
        axes[1].set_xlabel("t [s]")
        axes[1].legend(fontsize=8)
        axes[1].grid(alpha=0.3)
        fig.suptitle(f"{title}: observer estimate for carriage {c + 1}")
        return _save(fig, out / f"observer_c{c + 1}.png")

    # cost: seconds measured for case 1 (n = 6); only the order of drawing depends on it
    return [FigureJob("velocity.png", velocity_figure, 0.3),
            FigureJob("displacement.png", displacement_figure, 0.3),
            FigureJob("tracking_error.png", tracking_figure, 0.3),
            FigureJob(f"observer_c{c + 1}.png", observer_figure, 0.25),
            FigureJob("brake_force.png",
                      lambda: brake_force_figure(tr, out / "brake_force.png", title), 1.6)]
