"""``hierlin compare``: controllers side by side on the same scenarios, under sample-and-hold.

Controllers: the paper's hierarchical law (held), its sampled-data variant
(:class:`~hierlin.control.baselines.SampledDataController`), the geometric controller of Sreenath,
Lee and Kumar (:class:`~hierlin.control.baselines.GeometricController`), and the hover LQR with and
without the flatness feed-forward (:class:`~hierlin.control.baselines.HoverLQR`). Scenarios: the paper's saddle at
T = 7 from eq. (18); a 2 m step in position from hover; a faster saddle (T = 6.2 s, above the
critical 5.947 s) started on its reference with a 0.2 m offset. Metrics after a settling time:
RMS and max load tracking error, max swing angle, peak thrust, control effort
(integral of ‖u - u_hover‖², with moments in N m and thrust in N), the time after which the
error stays below 5 cm, and the outcome. A second table: the load error of the held law and
of the sampled-data law at 50-1000 Hz, against the reference and against the ideal
(continuous) closed loop. Per scenario a figure, ``trajectories_<slug>.png``: every
controller's load path against the reference, from the runs of the first table
(:func:`hierlin.plots.plot_comparison`).
"""

from __future__ import annotations

import os
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hierlin._util import (check_output_dir, progress_bar, save_figure_atomic, write_csv_atomic, write_json_atomic,
                           write_text_atomic)
from hierlin._version import __version__
from hierlin.control.baselines import SampledDataController
from hierlin.errors import HierlinError
from hierlin.plots import plot_comparison
from hierlin.quadload.analytic import analytic_solution
from hierlin.quadload.flatness import reference_state
from hierlin.quadload.model import QuadLoad
from hierlin.quadload.params import QuadLoadParams
from hierlin.quadload.state import paper_initial_state
from hierlin.references.base import Saddle
from hierlin.references.trajectories import Step
from hierlin.sim.api import fly, simulate
from hierlin.studies.factories import CONTROLLER_KINDS, make_controller

__all__ = ["compare", "robustness_row", "SCENARIOS", "FILES"]

#: How the comparison's tables name each controller kind (:mod:`hierlin.studies.factories`).
LABELS = {"hierarchical": "hierarchical (held)", "sampled-data": "hierarchical sampled-data",
          "robust": "hierarchical robust (integral action)",
          "supervised": "robust, supervised (hover LQR + ff recovers)",
          "geometric": "geometric (Sreenath-Lee-Kumar)",
          "hover-lqr-ff": "hover LQR + flatness feed-forward", "hover-lqr": "hover LQR"}


@dataclass(frozen=True)
class Scenario:
    """One scenario of the comparison: its name in the tables, its reference, the start
    state, the end time and the settling time in s, and ``slug``, which names its figure
    (``trajectories_<slug>.png``)."""

    name: str
    reference: object
    x0: np.ndarray
    t_end: float
    settle: float
    slug: str

    @property
    def figure(self) -> str:
        """The name of the scenario's trajectory figure."""
        return f"trajectories_{self.slug}.png"


def _on_reference(ref, offset):
    return reference_state(ref, 0.0, offset=offset)


def SCENARIOS(quick: bool = False):
    k = 0.5 if quick else 1.0
    return (
        Scenario("saddle T=7 from eq. (18)", Saddle(7.0), paper_initial_state(), 21.0 * k, 14.0 * k,
                 "saddle_T7"),
        Scenario("step 2 m", Step(start=(0, 0, 0), end=(2.0, 0, 0), t0=0.5, duration=2.0),
                 paper_initial_state(), 10.0 * k, 6.0 * k, "step_2m"),
        Scenario("saddle T=6.2 on reference + 0.2 m", Saddle(6.2),
                 _on_reference(Saddle(6.2), np.array([0.2, 0.0, 0.0])), 12.4 * k, 6.2 * k, "saddle_T6.2_offset"),
    )


#: The files :func:`compare` writes besides the trajectory figures (one per scenario,
#: ``Scenario.figure``).
FILES = ("compare.md", "compare.csv", "rates.csv", "rates.png", "compare.json")


def _metrics(res, scen, model):
    P = model.params
    e = res.tracking_error(0.0)
    sel = res.t >= scen.settle
    ok = res.status.value == "completed"
    du = res.u - np.array([P.m_total * P.g, 0, 0, 0])
    dt = np.diff(res.t)
    effort = float(np.sum(np.sum(du[:-1] ** 2, axis=1) * dt))
    above = np.nonzero(e > 0.05)[0]
    t_conv = 0.0 if above.size == 0 else (float(res.t[above[-1] + 1]) if above[-1] + 1 < len(res.t) else None)
    swing = np.degrees(np.arccos(np.clip(-res.x[:, 15], -1, 1)))
    return {
        "outcome": res.status.value, "t_final": float(res.t_final),
        "rms_error_m": float(np.sqrt(np.mean(e[sel] ** 2))) if ok and sel.any() else None,
        "max_error_m": float(e[sel].max()) if ok and sel.any() else None,
        "max_swing_deg": float(swing.max()), "peak_thrust_N": float(res.u[:, 0].max()),
        "effort": effort, "time_to_5cm_s": t_conv if ok else None,
    }


def _fmt(v, f="{:.4g}"):
    return "—" if v is None else f.format(v)


def compare(out: Path, *, rate: float = 500.0, quick: bool = False, force: bool = False,
            progress: bool = False, report: bool | None = None) -> dict:
    """Run the comparison and write ``compare.md``, ``compare.csv``, ``rates.csv``,
    ``rates.png``, ``compare.json`` and, per scenario, ``trajectories_<scenario>.png`` (every
    controller's load path against the reference, from above and in altitude, and its error;
    :func:`hierlin.plots.plot_comparison`) into ``out``. The controllers are every kind of
    :data:`hierlin.studies.factories.CONTROLLER_KINDS`, built by
    :func:`~hierlin.studies.factories.make_controller`. ``progress``: bars on stderr when it
    is a terminal; ``report`` (default: as ``progress``): print the table on stdout. The
    summary returned (and written to compare.json) lists the files written under ``files``."""
    scenarios = SCENARIOS(quick)
    names = FILES + tuple(s.figure for s in scenarios)
    out = check_output_dir(out, names=names, force=force)  # before any work
    out.mkdir(parents=True, exist_ok=True)
    model = QuadLoad()
    rates = (50, 100, 200, 500, 1000) if not quick else (100, 500)
    bar = progress_bar(progress, len(scenarios) * len(CONTROLLER_KINDS) + 2 * len(rates), unit="run")
    rows = []
    runs = {}  # scenario name -> {controller label: SimulationResult}, for the trajectory figures
    for scen in scenarios:
        for kind in CONTROLLER_KINDS:
            ctrl = make_controller(kind, model, scen.reference, rate=rate)
            res = fly(model, ctrl, scen.x0, t_end=scen.t_end, control_rate=rate)
            rows.append({"scenario": scen.name, "controller": LABELS.get(kind, kind),
                         **_metrics(res, scen, model)})
            runs.setdefault(scen.name, {})[LABELS.get(kind, kind)] = res
            if bar is not None:
                bar.update(1)
    rate_rows = []
    base = make_controller("hierarchical", model, Saddle(7.0))
    x0 = paper_initial_state()
    t_end, settle = (21.0, 14.0) if not quick else (10.5, 7.0)
    for r_hz in rates:
        row = {"rate_hz": r_hz}
        # the sampled-data law wraps the one base law (the same as make_controller("sampled-data",
        # ..., rate=r_hz), without building the hierarchical law once per rate)
        ideal = None
        for label, ctrl in (("held", base), ("sampled_data", SampledDataController(base, r_hz))):
            res = fly(model, ctrl, x0, t_end=t_end, control_rate=r_hz)
            if ideal is None or not np.array_equal(ideal.t, res.t):  # both runs' instants, as a rule: once
                ideal = analytic_solution(base, x0, res.t)
            sel = res.t >= settle
            row[f"{label}_max_error_m"] = float(res.tracking_error(settle).max())
            row[f"{label}_max_dev_from_ideal_m"] = float(
                np.linalg.norm(res.x[sel, 7:10] - ideal.x[sel, 7:10], axis=1).max())
            if bar is not None:
                bar.update(1)
        rate_rows.append(row)
    ideal_run = simulate(model, base, x0, t_end=t_end)
    ideal_err = float(ideal_run.tracking_error(settle).max())
    if bar is not None:
        bar.close()

    write_csv_atomic(out / "compare.csv", rows)
    write_csv_atomic(out / "rates.csv", rate_rows)
    md = [f"# Controllers compared (generated by `hierlin compare --out DIR`; control rate {rate:g} Hz)", "",
          "| scenario | controller | outcome | RMS error [m] | max error [m] | max swing [deg] | "
          "peak thrust [N] | effort | error < 5 cm after [s] |", "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        md.append(f"| {r['scenario']} | {r['controller']} | {r['outcome']} (t = {r['t_final']:.3g} s) | "
                  f"{_fmt(r['rms_error_m'])} | {_fmt(r['max_error_m'])} | {r['max_swing_deg']:.1f} | "
                  f"{r['peak_thrust_N']:.3g} | {r['effort']:.3g} | {_fmt(r['time_to_5cm_s'], '{:.2f}')} |")
    md += ["", "Errors after the settling time (the last period of a saddle, t >= 6 s for the step).", "",
           "## Trajectories per scenario", "",
           "Every controller's load path against the reference (from above, and the altitude against "
           "time) and its load tracking error (log axis); a run that stopped early is drawn up to where "
           "it stopped and marked there with a cross.", ""]
    md += [f"- {s.name}: [`{s.figure}`]({s.figure})" for s in scenarios]
    md += ["",
           f"## Sample-and-hold: the paper's saddle, T = 7, from eq. (18), last period (t >= {settle:g} s)", "",
           f"The ideal continuous law itself has a max load error of {ideal_err:.4f} m over that period "
           "(the transient from eq. (18) has not died out: slowest pole -0.434). "
           "'dev' is the distance to that ideal closed loop.", "",
           "| rate [Hz] | held: max error [m] | held: dev [m] | sampled-data: max error [m] | sampled-data: dev [m] |",
           "|---|---|---|---|---|"]
    for r in rate_rows:
        md.append(f"| {r['rate_hz']} | {r['held_max_error_m']:.4f} | {r['held_max_dev_from_ideal_m']:.2e} | "
                  f"{r['sampled_data_max_error_m']:.4f} | {r['sampled_data_max_dev_from_ideal_m']:.2e} |")
    write_text_atomic(out / "compare.md", "\n".join(md) + "\n")

    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(12, 4.2))
    R = np.array([r["rate_hz"] for r in rate_rows])
    for label, style in (("held", "o-"), ("sampled_data", "s-")):
        axes[0].loglog(R, [r[f"{label}_max_error_m"] for r in rate_rows], style, label=label.replace("_", "-"))
        axes[1].loglog(R, [r[f"{label}_max_dev_from_ideal_m"] for r in rate_rows], style, label=label.replace("_", "-"))
    axes[0].axhline(ideal_err, color="gray", ls=":", label="ideal continuous law")
    axes[0].set_ylabel("max load tracking error, last period [m]")
    axes[1].set_ylabel("max distance to the ideal closed loop [m]")
    for ax in axes:
        ax.set_xlabel("control rate [Hz]")
        ax.grid(alpha=0.3, which="both")
        ax.legend()
    fig.suptitle("Sample-and-hold on the paper's saddle (T = 7, from eq. 18)")
    fig.tight_layout()
    save_figure_atomic(out / "rates.png", fig, dpi=110)
    for scen in scenarios:
        save_figure_atomic(out / scen.figure, plot_comparison(runs[scen.name], reference=scen.reference,
                                                               title=f"{scen.name}: load paths, {rate:g} Hz"),
                           dpi=100)
    del runs
    rob = robustness(CONTROLLER_KINDS, quick=quick, progress=progress)
    md += ["", "## Robustness (T = 7 saddle started on the reference, 200 Hz unless varied)", "",
           f"Largest value on the grid up to which every run still tracks (completes with a max error "
           f"after {rob['settle_s']:g} s below {rob['tolerance_m']} m; runs of {rob['t_end_s']:g} s"
           + (": --quick, a law that settles more slowly than that is marked as not tracking" if quick else "")
           + "); for the rate, the smallest. Grids: "
           + "; ".join(f"{k} {v}" for k, v in rob["grids"].items()) + ".", "",
           "| controller | min rate [Hz] | m_L × | l × | swing [rad] | offset [m] | velocity [m/s] |",
           "|---|---|---|---|---|---|---|"]
    for c, r in rob["table"].items():
        md.append(f"| {c} | {_fmt(r['rate_hz'], '{:g}')} | {_fmt(r['m_L_factor'], '{:g}')} | "
                  f"{_fmt(r['l_factor'], '{:g}')} | {_fmt(r['swing_rad'], '{:g}')} | "
                  f"{_fmt(r['offset_m'], '{:g}')} | {_fmt(r['velocity_mps'], '{:g}')} |")
    write_text_atomic(out / "compare.md", "\n".join(md) + "\n")
    summary = {"rate_hz": rate, "rows": rows, "rates": rate_rows, "ideal_continuous_max_error_m": ideal_err,
               "robustness": rob, "quick": quick, "hierlin_version": __version__, "files": list(names)}
    write_json_atomic(out / "compare.json", summary, allow_nan=False)
    if (progress if report is None else report):
        print("\n".join(md))
    return summary


# ---------------------------------------------------------------------------- robustness study
ROBUSTNESS_GRIDS = {
    "rate_hz": (25, 50, 100, 200, 500, 1000),
    "m_L_factor": (1.1, 1.25, 1.5, 2.0, 3.0),
    "l_factor": (1.05, 1.1, 1.25, 1.5),
    "swing_rad": (0.2, 0.5, 0.8, 1.2),
    "offset_m": (0.5, 1.0, 2.0, 4.0),
    "velocity_mps": (0.5, 1.0, 2.0, 4.0),
}
ROBUST_TOL = 0.1  # m: "still tracks" = completes with max error after settling below this


def robustness_row(outcomes, grids=ROBUSTNESS_GRIDS) -> dict:
    """One controller's row of the robustness grid from its runs ``outcomes`` ((what, value,
    tracks?) each): per column the largest value (the smallest rate) up to which every run
    tracks, or None where the first already fails."""
    row = {}
    for w, vals in grids.items():
        oks = {v: ok for ww, v, ok in outcomes if ww == w}
        if w == "rate_hz":
            good = [v for v in vals if all(oks[u] for u in vals if u >= v)]
            row[w] = min(good) if good else None
        else:
            good = [v for v in vals if all(oks[u] for u in vals if u <= v)]
            row[w] = max(good) if good else None
    return row


def _robust_run(args):
    """One run of the robustness study (plain data in, plain data out, for a process pool):
    ``(kind, what, value, t_end, settle[, options])``, ``options`` the controller's keyword
    options for :func:`~hierlin.studies.factories.make_controller` (default none)."""
    ctrl_kind, what, value, t_end, settle, *rest = args
    options = rest[0] if rest else {}
    P = QuadLoadParams()
    model = QuadLoad(P)
    ref = Saddle(7.0)
    rate = 200.0
    plant_params = P
    x0 = _on_reference(ref, np.zeros(3))
    if what == "rate_hz":
        rate = float(value)
    elif what == "m_L_factor":
        plant_params = QuadLoadParams(m_L=P.m_L * value)
    elif what == "l_factor":
        plant_params = QuadLoadParams(l=P.l * value)
    elif what == "swing_rad":
        p = np.array([np.sin(value), 0.0, -np.cos(value)])
        x0[13:16] = p
        x0[16:19] -= (x0[16:19] @ p) * p
    elif what == "offset_m":
        x0[7:10] += np.array([value, 0.0, 0.0])
    elif what == "velocity_mps":
        x0[10:13] += np.array([0.0, value, 0.0])
    try:
        ctrl = make_controller(ctrl_kind, model, ref, rate=rate, **options)
        res = fly(QuadLoad(plant_params), ctrl, x0, t_end=t_end, control_rate=rate)
    except HierlinError as exc:
        return ctrl_kind, what, value, False, str(exc)[:80]
    ok = res.ok and res.tracking_error(settle).max() < ROBUST_TOL
    return ctrl_kind, what, value, bool(ok), res.status.value


def robustness(controllers, *, quick: bool = False, workers: int | None = None, progress: bool = False) -> dict:
    """For each controller on the T = 7 saddle started on the reference (200 Hz): the minimum
    control rate, the largest load-mass and cable-length mismatch, and the largest initial swing,
    position offset and velocity (a region-of-attraction estimate along those directions) at
    which it still tracks (completes, max error after settling < 0.1 m), over coarse grids."""
    grids = ROBUSTNESS_GRIDS if not quick else {k: v[:2] for k, v in ROBUSTNESS_GRIDS.items()}
    t_end, settle = (14.0, 7.0) if not quick else (4.0, 2.0)
    jobs = [(c, w, v, t_end, settle) for c in controllers for w, vals in grids.items() for v in vals]
    bar = progress_bar(progress, len(jobs), unit="run")
    results = []
    with ProcessPoolExecutor(max_workers=workers or os.cpu_count()) as pool:
        for r in pool.map(_robust_run, jobs):
            results.append(r)
            if bar is not None:
                bar.update(1)
    if bar is not None:
        bar.close()
    table = {c: robustness_row([(w, v, ok) for cc, w, v, ok, _ in results if cc == c], grids) for c in controllers}
    return {"grids": {k: list(v) for k, v in grids.items()}, "table": table,
            "runs": [list(r) for r in results], "tolerance_m": ROBUST_TOL, "t_end_s": t_end, "settle_s": settle}
