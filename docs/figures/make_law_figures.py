"""The two laws on the metro cases, side by side, and the frontier over actuator lag and cycle.

    PYTHONPATH=src python docs/figures/make_law_figures.py            # everything (~10 min)
    PYTHONPATH=src python docs/figures/make_law_figures.py --table    # the table only

Writes docs/figures/law-metro-cases.png, docs/figures/law-frontier.png and
docs/figures/law-results.json (the numbers docs/paper-notes.md quotes). Runs in worker
processes (--workers, default 2).

Side by side: case{1,2,3}-metro (the paper's law, forced past its refusal) and
case{1,2,3}-metro-predictive, each on the ideal bus (simcan, no bit rate) and on the timed
bus (simcan at 500 kbit/s, no ECU_Diag: the frame set that fits a 10 ms cycle).

Frontier: the built-in sweeps `hil sweep law-frontier-paper`, `law-frontier-paper-retuned`
and `law-frontier-predictive` (src/hil/sweep/builtin/): case2-metro from a steady start
(every carriage on v* at t = 0, so that the adhesion loss is the only event) over the
friction brake's dead time T_d (as its EN 14531 delay t_a = T_d + 0.125 s, the ED's lag
with it) and the CAN cycle dt, reference harness. Per point: the band held (max |Δl| over
the run) and the tracking held (max |v - v*| from 1 s after adhesion recovers to the end).
Laws: the paper's with Table 2's gains, the paper's retuned to half its discrete-time
bound at each dt (α1 and k scaled down together), and the predictive law. This script
draws the three side by side and adds the mismatch row (the ECU keeps the preset's brake
model), which is not a scenario key.
"""

from __future__ import annotations

import argparse
import csv
import json
import tempfile
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ecu.laws import BrakeLaw, TrainView, build
from hil.harness.errors import RunawayError, RunFailed
from hil.harness.reference import run_reference
from hil.harness.timed import TimedBusOptions, run_timed
from hil.results.metrics import compute_metrics, max_jerk
from hil.results.trace import Trace
from hil.scenario import Scenario, load_scenario
from hil.sweep import load_sweep, run_sweep
from hil.sweep.points import plan, point_scenario

OUT = Path(__file__).resolve().parent
KMH = 3.6
CASES = ("case1", "case2", "case3")
# s, friction dead time T_d (preset 0.175). Not 0: with an instant brake the WSP, whose
# thresholds assume a pneumatic brake's lag, falls into a hold/reapply limit cycle at
# dt = 2-5 ms (the plant's, whatever the law; measured 35 cm at 2 ms)
LAG_AXIS = (0.025, 0.05, 0.1, 0.175, 0.3, 0.5)
DT_AXIS = (0.001, 0.002, 0.005, 0.01, 0.02, 0.04)  # s, CAN cycle


# -- what a run says -----------------------------------------------------------------------

def _low_adhesion(s: Scenario, t: np.ndarray) -> np.ndarray:
    low = np.zeros(len(t), bool)
    for e in s.params.adhesion_events:
        low |= (t >= e.start - 1e-9) & (t < e.start + e.duration - 1e-9)
    return low


def summarise(s: Scenario, trace: Trace, error: str | None) -> dict[str, Any]:
    """The side-by-side numbers of one run (docs/paper-notes.md defines them)."""
    tr = trace.view()
    t, dt = tr.t, s.dt
    err = np.abs(tr.v - tr.v_ref[:, None]) * KMH
    low = _low_adhesion(s, t)
    ok = np.all(err < 0.5, axis=1) | low
    bad = np.flatnonzero(~ok)
    complete = error is None
    settled = complete and (bad.size == 0 or bad[-1] + 1 < len(t))
    settle = (float(t[bad[-1] + 1]) if bad.size else 0.0) if settled else None
    after = (t >= settle) & ~low if settle is not None else np.zeros(len(t), bool)
    # reconvergence as metrics.json has it (hil.results.metrics); a stopped run has none
    reconv = compute_metrics(trace, scenario=s.name, harness="", dt=dt, events=s.events,
                             band=(s.gains.theta1, s.gains.theta2),
                             decel=s.curve.decel).reconvergence_s if complete else None
    m = np.asarray(s.params.masses)
    dist = float(tr.x[-1, 0] - tr.x[0, 0])
    v_end = float(tr.v[-1, 0])
    stop = dist + (v_end * v_end / (2 * s.curve.decel) if v_end > 1e-3 else 0.0)
    return {
        "error": error,
        "duration_s": float(t[-1] + dt),
        "settle_05_s": settle,
        "max_err_after_settle_kmh": float(err[after].max()) if after.any() else None,
        "rms_err_after_settle_kmh": (float(np.sqrt(np.mean(err[after] ** 2)))
                                     if after.any() else None),
        "reconverge_05_s": reconv,
        "max_abs_dl_cm": float(np.abs(tr.dl).max() * 100),
        "max_abs_dl_after_settle_cm": (float(np.abs(tr.dl[t >= settle]).max() * 100)
                                       if settle is not None else None),
        "peak_coupler_kn": float(np.abs(tr.coupler).max() / 1e3),
        "max_jerk_mps3": float(np.nanmax(np.array(max_jerk(tr.v, dt), dtype=float))),
        "stopping_distance_m": stop if complete else None,
        "wsp_s_total": float((tr.wsp > 0.5).sum() * dt),
        "max_slip": float(np.nanmax(np.abs(tr.slip))),
        "max_demand_over_service": float(np.max(tr.u / m / 1.2)),
        "min_demand_mps2": float(np.min(tr.u / m)),
    }


def side_run(job: tuple[str, str]) -> tuple[str, str, dict[str, Any], dict[str, list]]:
    """One case on one bus; also the series the figure draws."""
    case, bus = job
    s = load_scenario(case)
    opts = TimedBusOptions(bitrate=500_000) if bus == "timed" else TimedBusOptions()
    error = None
    try:
        run = run_timed(s, None, options=opts, diagnostics=False)
        trace = run.trace
        late = sum(run.plant.timing.deadline_misses.values())
    except RunFailed as exc:
        trace, error = exc.run.trace, str(exc.cause)
        late = sum(exc.run.plant.timing.deadline_misses.values())
    out = summarise(s, trace, error)
    out["late_commands"] = late
    tr = trace.view()
    every = max(round(0.05 / s.dt), 1)
    series = {"t": tr.t[::every].tolist(),
              "err": ((tr.v - tr.v_ref[:, None]) * KMH)[::every].tolist(),
              "dl": (tr.dl * 100)[::every].tolist()}
    return case, bus, out, series


# -- the frontier -------------------------------------------------------------------------

@dataclass(frozen=True)
class NominalModel(Scenario):
    """A scenario whose ECUs keep the preset's brake model whatever the plant's lag is
    (the robustness row: the law's prediction and observer are then mismatched)."""

    nominal: tuple = ()

    def build_controller(self, index: int) -> BrakeLaw:
        p = self.params
        view = TrainView(index=index, masses=p.masses, gaps=p.gaps, stiffness=p.stiffness,
                         hardening=p.hardening, dt=self.dt, curve=self.curve,
                         velocity_neighbours=(), displacement_offsets={},
                         actuator=self.nominal[index])
        return build(self.law, view, self.active_gains, self.switches)


FRONTIER_STUDIES = {"paper": "law-frontier-paper", "paper-retuned": "law-frontier-paper-retuned",
                    "predictive": "law-frontier-predictive"}
T_A_MINUS_T_D = 0.125  # s, 0.1 T_r of the preset's build-up (t_ab = 1 s, T_r = 1.25 s)


def _dead_time(t_a: float) -> float:
    return round(t_a - T_A_MINUS_T_D, 6)


def frontier_from_sweeps(workers: int) -> list[dict[str, Any]]:
    """The three laws' frontiers, each run by `hil sweep`'s runner, as the figure's records."""
    records = []
    for law, study in FRONTIER_STUDIES.items():
        sweep = load_sweep(study)
        with tempfile.TemporaryDirectory() as tmp:
            run_sweep(sweep, Path(tmp), workers=workers, figures=False)
            with open(Path(tmp) / "results.csv", newline="") as fh:
                table = list(csv.DictReader(fh))
        failed = [row for row in table if row["status"] == "failed"]
        if failed:  # a point that did not run is not a runaway: stop, naming it
            raise SystemExit(f"{study}: point {failed[0]['point']} failed: "
                             f"{failed[0]['reason']}")
        for row in table:
            rec: dict[str, Any] = {"law": law,
                                   "dead_time": _dead_time(float(row["actuator.friction.t_a"])),
                                   "dt": float(row["run.dt"]),
                                   "stable_bound": float(row["stability_ratio"]) < 1.0,
                                   "status": "ok" if row["status"] == "ok" else "runaway"}
            if row["status"] == "ok":
                rec["band_cm"] = float(row["max_abs_dl_m"]) * 100
                rec["track_kmh"] = float(row["max_error_after_recovery_kmh"])
            else:
                rec["reason"] = row["reason"]
            records.append(rec)
    return records


def nominal_point(dead_time: float) -> dict[str, Any]:
    """The mismatch row at dt = 10 ms: law-frontier-predictive's point, with ECUs that keep
    the preset's brake model (not a scenario key, so not a sweep)."""
    sweep = load_sweep(FRONTIER_STUDIES["predictive"])
    point = next(p for p in plan(sweep) if dict(p.params)["run.dt"] == 0.01
                 and _dead_time(dict(p.params)["actuator.friction.t_a"]) == dead_time)
    s = point_scenario(sweep, point)
    nominal = load_scenario("case2-metro-predictive").params.brakes
    assert nominal is not None and nominal.actuators is not None
    s = NominalModel(**{f: getattr(s, f) for f in Scenario.__dataclass_fields__},
                     nominal=nominal.actuators)
    rec: dict[str, Any] = {"law": "predictive-nominal", "dead_time": dead_time, "dt": 0.01,
                           "stable_bound": s.stability().stable}
    try:
        trace = run_reference(s)
    except RunawayError as exc:
        return {**rec, "status": "runaway", "reason": str(exc)}
    m = compute_metrics(trace, scenario=s.name, harness="reference", dt=s.dt,
                        events=s.events, band=(s.gains.theta1, s.gains.theta2),
                        decel=s.curve.decel)
    assert m.max_abs_dl_m is not None and m.max_error_after_recovery_kmh is not None
    return {**rec, "status": "ok", "band_cm": max(v for v in m.max_abs_dl_m if v is not None)
            * 100, "track_kmh": m.max_error_after_recovery_kmh}


# -- figures ------------------------------------------------------------------------------

def side_figure(series: dict[tuple[str, str], dict[str, list]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 3, figsize=(15, 7.5), sharex="col")
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for col, case in enumerate(CASES):
        for law in ("metro", "metro-predictive"):
            d = series.get((f"{case}-{law}", "timed"))
            if d is None:
                continue
            t, err, dl = np.array(d["t"]), np.array(d["err"]), np.array(d["dl"])
            paper = law == "metro"
            for ax, y in ((axes[0, col], err), (axes[1, col], dl)):
                for i in range(y.shape[1]):
                    ax.plot(t, y[:, i], lw=0.7 if paper else 0.9,
                            color="0.55" if paper else colours[i % len(colours)],
                            ls="--" if paper else "-")
            axes[0, col].plot([], [], color="0.55", ls="--", label="paper's law (forced)")
        for i in range(6):
            axes[0, col].plot([], [], color=colours[i], label=f"predictive, car {i + 1}"
                              if col == 0 else None)
        s = load_scenario(f"{case}-metro-predictive")
        for e in s.params.adhesion_events[:1]:
            for ax in axes[:, col]:
                ax.axvspan(e.start, e.start + e.duration, color="0.85", zorder=0)
        axes[0, col].set_title(f"{case}-metro: timed bus, 500 kbit/s, 10 ms")
        axes[0, col].axhspan(-0.5, 0.5, color="tab:green", alpha=0.15, zorder=0)
        axes[1, col].axhspan(-1, 1, color="tab:green", alpha=0.25, zorder=0)
        axes[0, col].set_ylim(-6, 12)
        axes[1, col].set_ylim(-80, 80)
        axes[1, col].set_xlabel("t (s)")
        axes[0, col].legend(loc="upper right", fontsize=8)
    axes[0, 0].set_ylabel("v_i - v* (km/h), ±0.5 shaded")
    axes[1, 0].set_ylabel("Δl_i (cm), ±1 cm band shaded")
    fig.suptitle("The paper's law (grey, dashed) runs away at 3.5 s (a coupler beyond 1 m); "
                 "the predictive law (colours) converges. Grey band: low adhesion.")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def frontier_figure(points: list[dict[str, Any]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    laws = ("paper", "paper-retuned", "predictive")
    titles = {"paper": "paper's law, Table 2 gains", "paper-retuned":
              "paper's law, α1 and k at half its bound", "predictive": "predictive law"}
    fig, axes = plt.subplots(2, 3, figsize=(15, 8.5))
    for col, law in enumerate(laws):
        for row, (key, unit, vmax) in enumerate((("band_cm", "max |Δl| (cm)", 60.0),
                                                 ("track_kmh", "max |v - v*| from "
                                                  "recovery + 1 s (km/h)", 5.0))):
            ax = axes[row, col]
            grid = np.full((len(LAG_AXIS), len(DT_AXIS)), np.nan)
            text = {}
            for p in points:
                if p["law"] != law:
                    continue
                i, j = LAG_AXIS.index(p["dead_time"]), DT_AXIS.index(p["dt"])
                if p["status"] == "ok":
                    grid[i, j] = p[key]
                    text[i, j] = f"{p[key]:.1f}" if p[key] < 100 else f"{p[key]:.0f}"
                else:
                    when = p["reason"].split(" s,")[0].split("= ")[-1]
                    text[i, j] = f"runaway\n{float(when):.1f} s" + ("" if p["stable_bound"]
                                                                    else "\n(bound ✗)")
            ax.set_facecolor("0.8")
            im = ax.imshow(grid, origin="lower", cmap="viridis", vmin=0, vmax=vmax,
                           aspect="auto")
            for (i, j), s in text.items():
                dark = np.isnan(grid[i, j]) or grid[i, j] > 0.6 * vmax
                ax.text(j, i, s, ha="center", va="center", fontsize=6.5,
                        color="k" if dark else "w")
            ax.set_xticks(range(len(DT_AXIS)), [f"{d * 1e3:g}" for d in DT_AXIS])
            ax.set_yticks(range(len(LAG_AXIS)), [f"{d * 1e3:g}" for d in LAG_AXIS])
            ax.set_xlabel("CAN cycle dt (ms)")
            ax.set_ylabel("friction dead time T_d (ms)")
            ax.set_title(f"{titles[law]}\n{unit}", fontsize=9)
            fig.colorbar(im, ax=ax, shrink=0.8)
    fig.suptitle("Frontier: case 2 on metro brakes from a steady start (the adhesion loss "
                 "alone); preset T_d = 175 ms; ±1 cm is 1 on the top row's scale")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--table", action="store_true", help="side by side only")
    parser.add_argument("--frontier", action="store_true", help="the frontier only")
    args = parser.parse_args()
    results_path = OUT / "law-results.json"
    results: dict[str, Any] = (json.loads(results_path.read_text())
                               if results_path.exists() else {})
    jobs = [(f"{c}-{law}", bus) for c in CASES for law in ("metro", "metro-predictive")
            for bus in ("ideal", "timed")]
    if not args.frontier:
        with ProcessPoolExecutor(args.workers) as pool:
            side = list(pool.map(side_run, jobs))
        results["side_by_side"] = {f"{case} {bus}": out for case, bus, out, _ in side}
        side_figure({(case, bus): ser for case, bus, _, ser in side},
                    OUT / "law-metro-cases.png")
    if not args.table:
        frontier = frontier_from_sweeps(args.workers)
        with ProcessPoolExecutor(args.workers) as pool:
            frontier += list(pool.map(nominal_point, LAG_AXIS))
        results["frontier"] = frontier
        frontier_figure(frontier, OUT / "law-frontier.png")
    results_path.write_text(json.dumps(results, indent=1, allow_nan=False) + "\n")
    for key, out in results.get("side_by_side", {}).items():
        print(key, {k: (round(v, 3) if isinstance(v, float) else v) for k, v in out.items()})


if __name__ == "__main__":
    main()
