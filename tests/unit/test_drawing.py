"""hil.results.drawing: figures drawn by forked workers are the ones one process draws."""

from __future__ import annotations

import hashlib
import os
import threading
from pathlib import Path

import numpy as np
import pytest

from hil.results import drawing
from hil.results.drawing import FigureError, FigureJob, draw_figures
from hil.results.figures import figure_jobs, force_axis, pyplot
from hil.results.trace import Trace

needs_fork = pytest.mark.skipif(not hasattr(os, "fork"), reason="needs os.fork (POSIX)")


def _trace(n: int = 4, steps: int = 3000) -> Trace:
    """A trace with the shapes of a run: a ramp down, a skid, forces over decades."""
    trace = Trace.allocate(n, steps, [40_000.0] * n)
    t = np.arange(steps) * 0.001
    rng = np.random.default_rng(7)
    trace.t[:] = t
    trace.v_ref[:] = np.maximum(20.0 - 1.0 * t, 0.0)
    for i in range(n):
        trace.v[:, i] = trace.v_ref + 0.01 * np.sin(t * (i + 1))
        trace.x[:, i] = -20.0 * i + 20.0 * t
        trace.u[:, i] = 40e3 + 1e3 * rng.standard_normal(steps)
        trace.u[:5, i] = [3e6, -2e6, 5e5, -1e4, 8e4]
        trace.applied[:, i] = np.minimum(trace.u[:, i], 60e3)
        trace.phi[:, i] = 1e3 * np.cos(t)
        trace.phi_hat[:, i] = trace.phi[:, i] + 50.0 * rng.standard_normal(steps)
        trace.limited[:, i] = (t > 1.0) & (t < 1.5) & (i == 1)
    for j in range(n - 1):
        trace.dl[:, j] = 0.004 * np.sin(t * (j + 2))
    trace.length = steps
    return trace


def _digests(out: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(out.glob("*.png"))}


def _isolated(case: str, tmp_path: Path) -> None:
    """Run `case(tmp_path)` of this module in a fresh interpreter. draw_figures forks only
    in a process without other threads, and a test session has them (the vcan guest's
    reader, pytest's timeout): there it would draw everything itself and these tests
    would prove nothing."""
    import subprocess
    import sys

    code = ("import importlib.util, pathlib\n"
            f"spec = importlib.util.spec_from_file_location('drawing_cases', {__file__!r})\n"
            "module = importlib.util.module_from_spec(spec)\n"
            "spec.loader.exec_module(module)\n"
            f"module.{case}(pathlib.Path({str(tmp_path)!r}))\n")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                            timeout=300)
    assert result.returncode == 0, result.stdout + result.stderr


def _with_pids(jobs: list[FigureJob], out: Path) -> list[FigureJob]:
    """The jobs, each also writing the pid of the process that drew it."""
    def wrap(job: FigureJob) -> FigureJob:
        def draw() -> Path:
            (out / f"{job.name}.pid").write_text(str(os.getpid()))
            return job.draw()
        return FigureJob(job.name, draw, job.cost)
    return [wrap(j) for j in jobs]


@needs_fork
def test_forked_workers_write_the_bytes_one_process_writes(tmp_path: Path) -> None:
    _isolated("_case_forked_bytes", tmp_path)


def _case_forked_bytes(tmp_path: Path) -> None:
    trace = _trace()
    serial, forked = tmp_path / "serial", tmp_path / "forked"
    serial.mkdir()
    forked.mkdir()
    events = [(1.0, "adhesion recovered")]
    one = draw_figures(figure_jobs(trace, serial, title="t", band=(-0.01, 0.01),
                                   events=events), workers=1)
    seen: list[tuple[int, int]] = []
    two = draw_figures(_with_pids(figure_jobs(trace, forked, title="t", band=(-0.01, 0.01),
                                              events=events), forked),
                       workers=3, progress=lambda done, total: seen.append((done, total)))
    assert [p.name for p in one] == [p.name for p in two] == [
        "velocity.png", "displacement.png", "tracking_error.png", "observer_c2.png",
        "brake_force.png"]
    assert _digests(serial) == _digests(forked) and len(_digests(serial)) == 5
    pids = {p.read_text() for p in forked.glob("*.pid")}
    assert pids - {str(os.getpid())}, "no figure was drawn by a forked worker"
    assert seen[0] == (0, 5) and seen[-1] == (5, 5)
    assert [d for d, _ in seen] == sorted(d for d, _ in seen)


@needs_fork
def test_beside_runs_in_this_process_while_workers_draw(tmp_path: Path) -> None:
    _isolated("_case_beside", tmp_path)


def _case_beside(tmp_path: Path) -> None:
    import time

    pids: list[int] = []

    def job(k: int) -> FigureJob:
        def draw() -> Path:
            path = tmp_path / f"{k}.txt"
            path.write_text(str(os.getpid()))
            time.sleep(0.05)
            return path
        return FigureJob(f"{k}.txt", draw, cost=float(k))

    def beside() -> None:  # as trace.csv takes its time: the worker starts meanwhile
        pids.append(os.getpid())
        time.sleep(0.5)

    paths = draw_figures([job(k) for k in range(6)], workers=2, beside=beside)
    assert pids == [os.getpid()]
    assert [p.name for p in paths] == [f"{k}.txt" for k in range(6)]
    assert all(p.exists() for p in paths)
    drawn_by = {p.read_text() for p in paths}
    assert drawn_by - {str(os.getpid())}, "no job ran in a forked worker"


@needs_fork
def test_a_failing_figure_in_a_worker_is_named(tmp_path: Path) -> None:
    _isolated("_case_failing_worker", tmp_path)


def _case_failing_worker(tmp_path: Path) -> None:
    parent = os.getpid()

    def job(k: int) -> FigureJob:
        def draw() -> Path:  # fails in a worker; this process takes its time
            if os.getpid() != parent:
                raise ValueError("no data in panel 3")
            import time
            time.sleep(0.5)
            return tmp_path / f"{k}.png"
        return FigureJob(f"{k}.png", draw)

    with pytest.raises(FigureError, match=r"figure \d\.png \(in a figure worker\): "
                                          r"ValueError: no data in panel 3"):
        draw_figures([job(k) for k in range(3)], workers=2)


def test_a_failing_figure_in_this_process_is_named(tmp_path: Path) -> None:
    def bad() -> Path:
        raise KeyError("phi")

    with pytest.raises(FigureError, match=r"figure observer_c2\.png: KeyError"):
        draw_figures([FigureJob("observer_c2.png", bad)], workers=1)


@needs_fork
def test_a_worker_that_dies_is_reported_not_waited_for(tmp_path: Path) -> None:
    _isolated("_case_dying_worker", tmp_path)


def _case_dying_worker(tmp_path: Path) -> None:
    drawing.WORKER_TIMEOUT_S = 30.0
    parent = os.getpid()

    def job(k: int) -> FigureJob:
        def draw() -> Path:  # a worker dies at once; this process takes its time
            if os.getpid() != parent:
                os._exit(9)
            import time
            time.sleep(0.5)
            return tmp_path / f"{k}.png"
        return FigureJob(f"{k}.png", draw)

    with pytest.raises(FigureError, match=r"\d\.png: the figure workers ended .*exit code 9"):
        draw_figures([job(k) for k in range(3)], workers=2)


def test_with_another_thread_running_it_does_not_fork(tmp_path: Path) -> None:
    stop = threading.Event()
    other = threading.Thread(target=stop.wait, daemon=True)
    other.start()
    try:
        paths = draw_figures([FigureJob(f"{k}", lambda k=k: tmp_path / str(os.getpid()))
                              for k in range(3)], workers=2)
    finally:
        stop.set()
        other.join()
    assert {p.name for p in paths} == {str(os.getpid())}


def _force_panels(plt, real_minor_ticks: bool):
    """Two panels on the brake-force axis (shared y, one with negative values), with its
    minor marks, or with matplotlib's own minor ticks at the same locations instead."""
    from matplotlib.ticker import FixedLocator, NullFormatter

    from hil.results.figures import FORCE_MINOR_KN

    fig, axes = plt.subplots(1, 2, sharey=True, layout="constrained", figsize=(6, 3))
    values = np.array([-3e3, 0.0, 40.0, 2e4])
    for ax in axes:
        ax.plot([0, 1, 2, 3], values)
        force_axis(ax, values)
        ax.grid(alpha=0.3, which="major")
        if real_minor_ticks:
            for artist in list(ax.artists) + [a for a in ax.get_children()
                                              if type(a).__name__ == "MinorMarks"]:
                artist.remove()
            ax.yaxis.set_minor_locator(FixedLocator(FORCE_MINOR_KN))
            ax.yaxis.set_minor_formatter(NullFormatter())
    fig.canvas.draw()
    return fig, np.asarray(fig.canvas.buffer_rgba()).copy()


@pytest.mark.parametrize("style", [{}, {"ytick.direction": "in", "ytick.right": True,
                                      "ytick.minor.size": 4, "ytick.color": "red"}])
def test_force_axis_minor_marks_draw_what_minor_ticks_would(tmp_path: Path, style) -> None:
    """The brake-force axis draws its minor ticks as lines of tick markers (a Tick per
    location cost most of the figures' time): the picture is the same, pixel for pixel,
    in the default style and with ticks inside on both sides, and no minor Tick is
    built."""
    import matplotlib as mpl

    plt = pyplot()
    with mpl.rc_context(style):
        fig, marks = _force_panels(plt, real_minor_ticks=False)
        built = len(fig.axes[0].yaxis.minorTicks)
        plt.close(fig)
        fig, ticks = _force_panels(plt, real_minor_ticks=True)
        drawn = len(fig.axes[0].yaxis.minorTicks)
        plt.close(fig)
    assert marks.shape == ticks.shape
    assert np.array_equal(marks, ticks)
    assert built <= 1 < drawn


def test_in_a_daemonic_pool_worker_it_draws_there(tmp_path: Path) -> None:
    """A sweep's pool workers are daemonic and may not start children."""
    import multiprocessing

    with multiprocessing.get_context("fork").Pool(1) as pool:
        pids = pool.apply(_draw_three_pids, (str(tmp_path),))
    assert len(set(pids)) == 1


def _draw_three_pids(out: str) -> list[str]:
    paths = draw_figures([FigureJob(f"{k}", lambda: Path(out) / str(os.getpid()))
                          for k in range(3)], workers=2)
    return [p.name for p in paths]


@needs_fork
def test_what_was_printed_before_appears_once(tmp_path: Path) -> None:
    """Block-buffered stdout (a pipe) is flushed before the fork: a worker's exit would
    otherwise write its inherited copy a second time."""
    import subprocess
    import sys

    script = (
        "import sys\n"
        "from pathlib import Path\n"
        "from hil.results.drawing import FigureJob, draw_figures\n"
        "print('report line')\n"
        f"out = Path({str(tmp_path)!r})\n"
        "draw_figures([FigureJob(str(k), lambda k=k: out / str(k)) for k in range(4)],"
        " workers=2)\n"
    )
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                            timeout=120, check=True)
    assert result.stdout.count("report line") == 1, result.stdout
