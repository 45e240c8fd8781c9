"""Draw a set of independent figures on every core: forked workers share the data.

A figure costs matplotlib 0.2-1.5 s of CPU (layout and ticks, not pixels), and a run or
an analysis draws five to eight of them after its real work is done: on a 2-core machine
one core sat idle for most of `hil analyze`'s time. Here the jobs are drawn by this
process and by forked copies of it, each taking the next job from a shared counter
(the costliest first), so the data (a trace, an analysis) is inherited, never pickled,
and the PNGs are the bytes one process would write (Agg is deterministic; a test holds
the two equal).

Forking is used only where it is safe and pays: `os.fork` exists, more than one core is
usable, more than one job is left, this process runs no other thread (a fork copies
only the calling thread; a lock held by another would stay locked in the child), and
it is not a daemonic process (a pool worker of a sweep may not start children).
Otherwise the jobs run here, one after the other, with the same results.
"""

from __future__ import annotations

import os
import threading
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from bus.errors import RailbrakeError

#: How long the parent waits for a worker's figure before it names it and gives up.
WORKER_TIMEOUT_S = 600.0


class FigureError(RailbrakeError, RuntimeError):
    """A figure could not be drawn: names the file and the reason (the worker's
    traceback when a forked worker failed). Exit code 1: what was written stays."""


@dataclass(frozen=True)
class FigureJob:
    """One PNG: `draw()` writes it and returns its path. `cost` orders the jobs
    (costliest first), so that the last job to finish is a short one."""

    name: str
    draw: Callable[[], Path]
    cost: float = 1.0


def usable_cores() -> int:
    """Cores this process may run on (its affinity mask, where the OS has one): the
    default number of figure workers and of a sweep's local pool."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # not Linux
        return max(1, os.cpu_count() or 1)


def draw_figures(jobs: Sequence[FigureJob], *,
                 progress: Callable[[int, int], None] | None = None,
                 workers: int | None = None,
                 beside: Callable[[], object] | None = None) -> list[Path]:
    """Draw every job; returns the paths in the order of `jobs`.

    `workers`: processes in all, this one included (default: the usable cores).
    `beside`: other work for this process (writing trace.csv, say), done while the
    forked workers start on the figures. `progress(done, total)` is called before the
    first figure and as figures are done, in this process.
    """
    total = len(jobs)
    if progress is not None:
        progress(0, total)
    count = min(workers if workers is not None else usable_cores(), total)
    if count < 2 or not _may_fork():
        if beside is not None:
            beside()
        return _serial(jobs, progress)
    return _forked(jobs, count - 1, progress, beside)


def _may_fork() -> bool:
    """os.fork exists, no other thread runs here, and this is not a daemonic process
    (a multiprocessing pool's worker, as in a sweep, may not start children)."""
    import multiprocessing

    return (hasattr(os, "fork") and threading.active_count() == 1
            and not multiprocessing.current_process().daemon)


def _serial(jobs: Sequence[FigureJob], progress) -> list[Path]:
    paths = []
    for job in jobs:
        paths.append(_draw(job))
        if progress is not None:
            progress(len(paths), len(jobs))
    return paths


def _draw(job: FigureJob) -> Path:
    try:
        return job.draw()
    except Exception as exc:
        raise FigureError(f"figure {job.name}: {type(exc).__name__}: {exc}") from exc


def _forked(jobs: Sequence[FigureJob], children: int, progress, beside) -> list[Path]:
    import multiprocessing

    ctx = multiprocessing.get_context("fork")
    order = sorted(range(len(jobs)), key=lambda i: -jobs[i].cost)
    taken = ctx.Value("i", 0)
    results = ctx.SimpleQueue()

    def take() -> int | None:
        with taken.get_lock():
            slot = taken.value
            taken.value = slot + 1
        return order[slot] if slot < len(order) else None

    def work() -> None:  # in a forked worker: report each figure, never raise
        while (i := take()) is not None:
            try:
                results.put((i, str(jobs[i].draw()), None))
            except BaseException as exc:
                results.put((i, None, f"{type(exc).__name__}: {exc}\n"
                                      f"{traceback.format_exc()}"))
                return

    # (multiprocessing flushes stdout and stderr before it forks: what this process
    # printed does not appear twice; tests/unit/test_drawing.py holds it)
    procs = [ctx.Process(target=work, name=f"figures-{k + 1}", daemon=True)
             for k in range(children)]
    for proc in procs:
        proc.start()
    paths: dict[int, Path] = {}
    failure: str | None = None
    try:
        if beside is not None:
            beside()
        while failure is None and (i := take()) is not None:
            paths[i] = _draw(jobs[i])
            failure = _drain(results, jobs, paths)
            if progress is not None:
                progress(len(paths), len(jobs))
        failure = failure or _collect(results, jobs, paths, procs, progress)
    finally:
        for proc in procs:
            if proc.is_alive():
                proc.terminate()
            proc.join(5.0)
    if failure:
        raise FigureError(failure)
    return [paths[i] for i in range(len(jobs))]


def _drain(results, jobs, paths: dict[int, Path]) -> str | None:
    """Take the workers' finished figures that are waiting; the first failure's text."""
    while not results.empty():
        i, path, error = results.get()
        if error is not None:
            return f"figure {jobs[i].name} (in a figure worker): {error}"
        paths[i] = Path(path)
    return None


def _collect(results, jobs, paths: dict[int, Path], procs, progress) -> str | None:
    """Wait for the workers' remaining figures, each wait bounded by WORKER_TIMEOUT_S."""
    import time

    deadline = time.monotonic() + WORKER_TIMEOUT_S
    reported = len(paths)
    while len(paths) < len(jobs):
        failure = _drain(results, jobs, paths)
        if failure:
            return failure
        if len(paths) > reported:  # a figure came: the next one has its own time
            reported = len(paths)
            deadline = time.monotonic() + WORKER_TIMEOUT_S
            if progress is not None:
                progress(reported, len(jobs))
        if len(paths) == len(jobs):
            break
        if not any(p.is_alive() for p in procs) and results.empty():
            missing = [jobs[i].name for i in range(len(jobs)) if i not in paths]
            codes = ", ".join(f"{p.name} exit code {p.exitcode}" for p in procs)
            return (f"figures {', '.join(missing)}: the figure workers ended without "
                    f"drawing them ({codes})")
        if time.monotonic() > deadline:
            missing = [jobs[i].name for i in range(len(jobs)) if i not in paths]
            return (f"figures {', '.join(missing)}: no figure worker finished them within "
                    f"{WORKER_TIMEOUT_S:g} s")
        time.sleep(0.01)
    return None


__all__ = ["WORKER_TIMEOUT_S", "FigureError", "FigureJob", "draw_figures", "usable_cores"]
