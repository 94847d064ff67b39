"""Command line: ``hierlin COMMAND``, one sub-command per job (:data:`COMMANDS`: simulate,
reproduce, codegen, certify, tune, compare, animate, montecarlo); ``hierlin --help`` lists them,
``hierlin --version`` prints the version, and every option's help shows its default.

Progress of long work (bars, stage lines, or the elapsed time of work without a count) goes to
stderr only when stderr is a terminal; every sub-command takes ``--quiet`` to turn it off. What a
command found and wrote is printed either way.

A user error (a bad option, a bad file, an output path that cannot be written) ends with one
line ``hierlin: error: ...`` on stderr naming the option and the fix, and exit status 2, never a
traceback; output paths are checked before any work is done. A closed pipe on stdout
(``hierlin certify saddle | head -1``) ends the command quietly with status 141, as the shell's
tools do.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
import time
import warnings
from pathlib import Path

import numpy as np

from hierlin._util import (check_output_dir, check_output_file, progress_ticker, remove_stale_temporaries,
                           write_json_atomic)
from hierlin._version import __version__
from hierlin.codegen.c_kernel import export_c99
from hierlin.codegen.robust_c import export_robust_c99
from hierlin.control.hierarchical import HierarchicalController
from hierlin.errors import HierlinError, InvalidInputError, PlausibilityWarning
from hierlin.quadload.model import QuadLoad
from hierlin.quadload.singularity import check_reference
from hierlin.plots import PLOT_FILES, as_run, load_run, write_plots
from hierlin.references.trajectories import load_waypoints
from hierlin.sim.api import simulate
from hierlin.sim.result import format_metrics, parquet_available, result_metrics, write_result_tables
from hierlin.studies.animate import animate_result_dir
from hierlin.quadload.actuation import ActuatorLimits
from hierlin.studies.certify import certify
from hierlin.studies.tune import SPEEDS, tune
from hierlin.studies.compare import compare
from hierlin.studies.factories import (CONTROLLER_KINDS, DEFAULT_START, REFERENCE_KINDS, controller_kind,
                                       initial_state, make_reference, reference_parameters)
from hierlin.studies.montecarlo import MonteCarloSpec, monte_carlo, rows_to_csv, rows_to_parquet
from hierlin.studies.reproduce import check_reproduce_out, reproduce
from hierlin.studies.scenario import is_scenario_file, load_scenario, scenario_run

__all__ = ["main"]

MC_CSV = "montecarlo.csv"
#: The files hierlin animate writes: a GIF image or an interactive HTML page (plotly).
ANIMATION_SUFFIXES = (".gif", ".html")
#: The same table as Parquet, written where pyarrow is installed.
MC_PARQUET = "montecarlo.parquet"
#: Where ``hierlin montecarlo`` streams finished samples until the CSV is written.
MC_STREAM = "montecarlo.partial.jsonl"


def _write_json(path: Path, data: dict, force: bool) -> None:
    if path.exists() and not force:
        raise HierlinError(f"{path} exists; pass --force to overwrite it")
    write_json_atomic(path, data)


def _print_files(files) -> None:
    """The last lines of a command: what it wrote, one file a line."""
    print("wrote:")
    for f in files:
        print(f"  {f}")


def _cmd_simulate(args) -> int:
    if args.scenario is not None:
        if args.out is None:
            raise HierlinError("a scenario run needs --out DIR")
        given = [o for o, v in (("--period", args.period), ("--t-end", args.t_end)) if v is not None]
        if given:
            raise HierlinError(f"{' and '.join(given)} do not apply to a scenario file: the file sets its "
                               f"reference and [run] t_end; edit {args.scenario}")
        check_output_dir(args.out, names=PLOT_FILES if args.plot else (), force=args.force)
        with progress_ticker(not args.quiet, f"hierlin simulate {args.scenario}"):
            run = scenario_run(args.scenario, args.out, csv=True if args.csv else None, force=args.force)
        print(f"hierlin simulate {args.scenario}: {run.result.settings.get('reference')}, "
              f"{run.result.settings.get('controller')}, from {run.start}")
        print("\n".join(format_metrics(run.metrics)))
        print(f"  before flying     hierlin certify {args.scenario} (regular along the reference, regular from "
              f"this start, flyable within limits)")
        files = list(run.files)
        if args.plot:
            files += _write_plots(load_run(args.out), args.out, force=True)
        _print_files(files)
        return 0 if run.result.ok else 1
    if args.csv and args.out is None:
        raise HierlinError("--csv writes result.csv into --out DIR; pass --out DIR")
    if args.plot and not args.out:
        raise HierlinError("--plot writes the plots into --out DIR; give --out")
    if args.out:
        tables = ("result.csv",) + (("result.parquet",) if parquet_available() else ())
        check_output_dir(args.out, names=("simulate.json",) + (tables if args.csv else ())
                         + (PLOT_FILES if args.plot else ()), force=args.force)
    period = 7.0 if args.period is None else args.period

    t0 = time.perf_counter()
    model = QuadLoad()
    try:
        ref = make_reference("saddle", period=period)
    except InvalidInputError as exc:
        raise HierlinError(f"--period {period:g}: {exc}") from None
    ctrl = HierarchicalController(model, ref)
    t_build = time.perf_counter() - t0
    t_end = args.t_end if args.t_end is not None else 3 * period
    x0 = initial_state(DEFAULT_START, ref)
    res = simulate(model, ctrl, x0, t_end=t_end, progress=not args.quiet)
    t_total = time.perf_counter() - t0
    x = res.x
    metrics = result_metrics(res, ref)
    summary = {
        "period": period, "t_end": t_end, "status": res.status.value, "message": res.message,
        "t_final": res.t_final, "metrics": metrics,
        "relative_degrees": [list(r) for r in ctrl.relative_degrees], "dimension": ctrl.dimension,
        "gains": [F.tolist() for F in ctrl.gains],
        "xi0": [a[0].tolist() for a in res.xi],
        "max_abs_h_minus_L": res.max_deviation.tolist(),
        "max_norm_drift_q": float(np.abs(np.linalg.norm(x[:, 0:4], axis=1) - 1).max()),
        "max_norm_drift_p": float(np.abs(np.linalg.norm(x[:, 13:16], axis=1) - 1).max()),
        "max_abs_p_dot_omega": float(np.abs(np.sum(x[:, 13:16] * x[:, 16:19], axis=1)).max()),
        "min_beta1": float(res.beta1.min()), "min_det_beta2": float(res.det_beta2.min()),
        "min_tension": float(res.tension.min()),
        "settings": res.settings,
    }
    along = check_reference(ref).regular
    print(f"hierlin simulate: saddle T = {period:g} s from eq. (18), t in [0, {t_end:g}] s")
    print("\n".join(format_metrics(metrics)))
    print(f"  regular along the reference  {'yes' if along else 'NO'}; regular from this start (eq. 18)  "
          f"{'yes' if res.ok else 'NO'}" + ("" if res.ok else f": stopped at t = {res.t_final:.4f} s")
          + f" (hierlin certify saddle --period {period:g} says so before flying)")
    print(f"  relative degrees  {ctrl.relative_degrees}, linearized dimension {ctrl.dimension}")
    for name, F in zip(("F1", "F2", "F3", "F4"), ctrl.gains):
        print(f"  {name:<17} {np.round(F, 3).tolist()}")
    for i, a in enumerate(res.xi):
        print(f"  xi{i + 1}(0)            {np.round(a[0], 3).tolist()}")
    print(f"  norm drift q, p   {summary['max_norm_drift_q']:.1e}, {summary['max_norm_drift_p']:.1e}; "
          f"max |(p, omega)| {summary['max_abs_p_dot_omega']:.1e}")
    print(f"  wall time         {t_total:.2f} s (controller build {t_build:.2f} s)")
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        _write_json(out / "simulate.json", summary, args.force)
        files = [out / "simulate.json"]
        if args.csv:
            files += write_result_tables(res, out, ref)
        if args.plot:
            files += _write_plots(as_run(res, reference=ref, title=f"saddle T = {period:g} s: {res.status.value}"),
                                  out, force=True)
        _print_files(files)
    return 0 if res.ok else 1


# `hierlin plot DIR` and `simulate --plot` (issue 16 item 4)
def _write_plots(run, out, *, force: bool) -> list:
    """Write the run's plots into out; their paths (the caller prints them)."""
    return list(write_plots(run, out, force=force))


def _cmd_plot(args) -> int:
    run = load_run(args.result)
    _print_files(_write_plots(run, args.result, force=args.force))
    return 0


def _cmd_reproduce(args) -> int:
    check_reproduce_out(args.out, force=args.force)
    summary = reproduce(Path(args.out), force=args.force, progress=not args.quiet, report=True)
    return 0 if summary["run"]["status"] == "completed" else 1


def _cmd_codegen(args) -> int:
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise HierlinError(f"--out {out} is a file; pass a folder (it is created if missing)")
    for name in ("hierlin.c", "hierlin.h"):
        if os.path.lexists(out / name) and not args.force:  # a link, even a dangling one, counts
            raise HierlinError(f"{out / name} exists; pass --force to overwrite it")
    if args.scenario is not None:
        given = [o for o, v in (("--period", args.period), ("--hover", args.hover)) if v is not None]
        if given:
            raise HierlinError(f"{' and '.join(given)} do not apply to a scenario file: it sets the reference; "
                               f"edit {args.scenario}")
    elif args.period is not None and args.hover is not None:
        raise HierlinError("--period is the saddle's and --hover a hover reference: pass one of them")
    with progress_ticker(not args.quiet, "hierlin codegen: building the controller and writing C99"):
        scenario = None if args.scenario is None else load_scenario(args.scenario)
        if scenario is not None and scenario.controller_kind == "robust":
            # the law `hierlin simulate FILE` flies: the file's vehicle, reference, rate and options
            # (the file is refused without [plant] control_rate when it is loaded)
            # (the Python step: the export needs the law's kernel, not its compiled step)
            law = scenario.controller(QuadLoad(scenario.params()), scenario.reference(), backend="python")
            c_path, h_path = export_robust_c99(law, out)
            what = (f"struct hierlin_robust_state, hierlin_robust_reset(state) and int hierlin_robust_step(state, "
                    f"double t, const double x[19], double u[4]) for the robust law at {law.rate:g} Hz on "
                    f"{law.reference!r}")
        else:
            if scenario is not None:
                ctrl = scenario.hierarchical_controller(
                    backend="python", purpose="codegen writes the hierarchical law or the robust law")
            else:
                ref = (make_reference("saddle", period=7.0 if args.period is None else args.period)
                       if args.hover is None else make_reference("hover", position=args.hover))
                ctrl = HierarchicalController(QuadLoad(), ref, backend="python")
            c_path, h_path = export_c99(ctrl, out)
            what = (f"int hierlin_control(double t, const double x[19], double u[4], double diag[2]) and "
                    f"hierlin_control_checked (the same after the state checks) for {ctrl.reference!r}")
    print(f"{what}; return codes in {h_path.name}")
    _print_files([c_path, h_path])
    return 0


def _scenario_or_none(args):
    """The scenario of a positional reference that is a scenario file (a TOML file with a
    [reference] table), or None; options the file sets are refused."""
    if not is_scenario_file(args.reference):
        return None
    given = [o for o, v in (("--period", args.period), ("--radius", args.radius), ("--total-time", args.total_time),
                            ("--offset", args.offset), ("--x0", args.x0)) if v is not None]
    if given:
        raise HierlinError(f"{' and '.join(given)} {'does' if len(given) == 1 else 'do'} not apply to the scenario "
                           f"file {args.reference}: it sets the reference and [initial]; edit the file")
    sc = load_scenario(args.reference)
    if sc.limits() is not None and _limits_of(args) is not None:
        raise HierlinError(f"{args.reference} sets [limits]; drop --f-max/--m-max or edit the file")
    return sc


def _from_scenario(sc):
    """(reference, params, x0, limits, gains, note) of a scenario for certify and tune."""
    ref, params = sc.reference(), sc.params()
    note = (None if sc.controller_kind in ("hierarchical", "sampled-data") else
            f"note: the transient is the hierarchical law's (the closed form); {sc.path} flies "
            f"controller.kind = {sc.controller_kind!r}")
    return ref, params, sc.initial_state(ref, params), sc.limits(), sc.hierarchical_gains, note


def _certify_reference(args):
    """A named reference (the factories' table; --period and --radius, which is the size of a
    figure-eight) or waypoints from a file (--total-time). An option that does not apply to the
    chosen reference is refused, never ignored."""
    kind = "figure8" if args.reference == "figure-eight" else args.reference
    if kind not in REFERENCE_KINDS or kind == "waypoints":
        given = [o for o, v in (("--period", args.period), ("--radius", args.radius)) if v is not None]
        if given:
            raise HierlinError(f"{' and '.join(given)} {'does' if len(given) == 1 else 'do'} not apply to the "
                               f"waypoint file {args.reference} (a waypoint file takes --total-time only)")
        path = Path(args.reference)
        if not path.is_file():
            raise HierlinError(f"reference {args.reference!r} is neither a reference name "
                               f"({', '.join(k for k in REFERENCE_KINDS if k != 'waypoints')}, figure-eight) nor "
                               f"a waypoint file (.csv or .toml)")
        try:
            return load_waypoints(path, total_time=args.total_time)
        except HierlinError:
            raise
        except (ValueError, TypeError, IndexError, KeyError, OSError) as exc:
            raise HierlinError(f"cannot read the waypoint file {path}: {type(exc).__name__}: {exc}") from None
    takes = reference_parameters(kind)
    params, refused = {}, []
    for option, value, name in (("--period", args.period, "period"),
                                ("--radius", args.radius, "size" if kind == "figure8" else "radius"),
                                ("--total-time", args.total_time, "total_time")):
        if value is None:
            continue
        if name in takes and name != "total_time":
            params[name] = value
        else:
            refused.append(option)
    if refused:
        usable = [o for o, n in (("--period", "period"), ("--radius", "size" if kind == "figure8" else "radius"))
                  if n in takes]
        raise HierlinError(f"{' and '.join(refused)} {'does' if len(refused) == 1 else 'do'} not apply to the "
                           f"{kind} reference (it takes {', '.join(usable) or 'none of --period, --radius'}; "
                           f"--total-time is for waypoint files)")
    try:
        return make_reference(kind, **params)
    except InvalidInputError as exc:
        given = " ".join(f"--{'radius' if k == 'size' else k} {v:g}" for k, v in params.items())
        raise HierlinError(f"{given}: {exc}" if given else str(exc)) from None


def _limits_of(args):
    """The ActuatorLimits of --f-max / --m-max, or None."""
    if args.f_max is None and args.m_max is None:
        return None
    return ActuatorLimits(f_max=args.f_max if args.f_max is not None else np.inf,
                          M_max=tuple(args.m_max) if args.m_max is not None else (np.inf,) * 3)


def _cmd_tune(args) -> int:
    if args.json:
        check_output_file(args.json, force=args.force, option="--json")
    sc = _scenario_or_none(args)
    if sc is not None:
        ref, params, x0, limits, _, _ = _from_scenario(sc)
    else:
        ref, params, limits = _certify_reference(args), None, _limits_of(args)
        x0 = _start_of(args, ref)
    r = tune(QuadLoad(params), ref, x0, limits=limits, max_tilt=args.max_tilt, min_tension=args.min_tension,
             speeds=tuple(args.speeds) if args.speeds else SPEEDS, confirm=not args.no_confirm,
             progress=not args.quiet)
    print(r.describe())
    print("| horizontal x | vertical x | RMS load error [m] | rejected because |")
    print("|---|---|---|---|")
    for c in r.candidates:
        err = f"{c['rms_error']:.4g}" if c["rms_error"] is not None else "—"
        print(f"| {c['speeds'][0]:g} | {c['speeds'][1]:g} | {err} | {c['rejected'] or ''} |")
    if args.json:
        out = Path(args.json)
        out.parent.mkdir(parents=True, exist_ok=True)
        doc = {"gains_poles": None if r.gains is None else [[[complex(p).real, complex(p).imag] for p in g.poles]
                                                          for g in r.gains],
               "speeds": r.speeds, "rms_error_m": r.rms_error, "candidates": list(r.candidates),
               "certificate": None if r.certificate is None else r.certificate.as_dict(),
               "confirmed": r.confirmed, "settings": r.settings}
        _write_json(out, doc, args.force)
        _print_files([out])
    return 0


def _reference_options(p, starts) -> None:
    """The reference and the transient's start, for certify and tune."""
    p.add_argument("reference", help="saddle, circle, figure8, a waypoint file (.csv or .toml) or a scenario "
                                     "file (.toml with [reference]: its reference, vehicle, [initial], [limits])")
    p.add_argument("--period", type=float, default=None, metavar="T",
                   help="period in s of a periodic reference (default: the reference's, saddle 7, circle 8, "
                        "figure8 10)")
    p.add_argument("--radius", type=float, default=None, metavar="R",
                   help="radius in m (saddle, circle) or size (figure8) (default: saddle 3, circle 2, figure8 2)")
    p.add_argument("--total-time", type=float, default=None, metavar="S",
                   help="duration in s of a waypoint file's path (default: the file's, else 2 s per m of path)")
    p.add_argument("--x0", choices=starts, default=None,
                   help="the start: eq. (18) (paper, the default of every command), on the reference "
                        "(start, + --offset)" + (", or none (along the reference only)" if "none" in starts else ""))
    p.add_argument("--offset", type=float, nargs=3, default=None, metavar=("DX", "DY", "DZ"),
                   help="initial load offset from the start in m (default: 0 0 0)")


def _limit_options(p) -> None:
    """The vehicle's limits, for certify and tune."""
    p.add_argument("--f-max", type=_POSITIVE, default=None, metavar="N",
                   help="largest thrust in N: FLYABLE only within it (default: no limit)")
    p.add_argument("--m-max", type=_POSITIVE, nargs=3, default=None, metavar=("M1", "M2", "M3"),
                   help="largest |moment| per body axis in N m (default: no limit)")
    p.add_argument("--max-tilt", type=_POSITIVE, default=None, metavar="DEG",
                   help="largest tilt of the drone from vertical in degrees (default: no limit)")
    p.add_argument("--min-tension", type=_POSITIVE, default=None, metavar="N",
                   help="smallest cable tension in N (default: no limit)")


def _start_of(args, ref):
    """The start of --x0 (+ --offset): eq. (18) by default, as every command (factories.DEFAULT_START)."""
    if args.x0 is None:
        args.x0 = DEFAULT_START
    if args.x0 == "none":
        if args.offset is not None:
            raise HierlinError("--offset moves the start; got --x0 none (no start): pass --x0 paper or start")
        return None
    try:
        return initial_state("reference" if args.x0 == "start" else args.x0, ref, offset=args.offset)
    except InvalidInputError as exc:
        raise HierlinError(f"--x0 {args.x0}: {exc}") from None


def _cmd_certify(args) -> int:
    if args.json:
        check_output_file(args.json, force=args.force, option="--json")
    sc = _scenario_or_none(args)
    if sc is not None:
        ref, params, x0, limits, gains, note = _from_scenario(sc)
    else:
        ref, params, limits, gains, note = _certify_reference(args), None, _limits_of(args), None, None
        x0 = _start_of(args, ref)
    with progress_ticker(not args.quiet, "hierlin certify: checking the reference"
                         + (", the transient" if x0 is not None else "")
                         + (" and the fastest regular time scale" if not args.no_search else "")):
        cert = certify(ref, params=params, x0=x0, gains=gains, search=not args.no_search, limits=limits,
                       max_tilt=args.max_tilt, min_tension=args.min_tension)
    print(cert.describe())
    if note:
        print(f"  {note}")
    if args.json:
        out = Path(args.json)
        out.parent.mkdir(parents=True, exist_ok=True)
        _write_json(out, cert.as_dict(), args.force)
        _print_files([out])
    return 0 if cert.regular else 1


def _cmd_compare(args) -> int:
    check_output_dir(args.out)  # compare() checks its files too, before its runs
    summary = compare(Path(args.out), rate=args.rate, quick=args.quick, force=args.force, progress=not args.quiet,
                      report=True)
    _print_files([Path(args.out) / name for name in summary["files"]])
    return 0


def _cmd_animate(args) -> int:
    out = check_output_file(args.out, force=args.force, suffixes=ANIMATION_SUFFIXES)
    with progress_ticker(not args.quiet and out.suffix.lower() == ".html", f"hierlin animate: writing {out}"):
        animate_result_dir(args.result, out, frames=args.frames, progress=not args.quiet)
    print(f"wrote {out}")
    return 0


#: What hierlin montecarlo takes from a scenario file; the rest it draws itself.
_MC_FROM_SCENARIO = {"reference": None, "controller": None, "plant": ("control_rate", "kind"), "run": ("t_end",),
                     "output": None}


def _montecarlo_spec(args) -> MonteCarloSpec:
    """The study's spec from the options, or from a scenario file (its reference, controller kind,
    rate and duration; options the file sets and tables the study cannot take are refused)."""
    if args.scenario is None:
        t_end = 14.0 if args.t_end is None else args.t_end
        return MonteCarloSpec(controller=args.controller or "sampled-data", period=7.0 if args.period is None
                              else args.period, t_end=t_end, rate=200.0 if args.rate is None else args.rate,
                              settle=t_end / 2, turbulence=args.turbulence)
    given = [o for o, v in (("--controller", args.controller), ("--period", args.period), ("--t-end", args.t_end),
                            ("--rate", args.rate)) if v is not None]
    if given:
        raise HierlinError(f"{' and '.join(given)} {'does' if len(given) == 1 else 'do'} not apply with a scenario "
                           f"file: it sets the reference, "
                           f"the controller, [plant] control_rate and [run] t_end; edit {args.scenario}")
    data = load_scenario(args.scenario).data
    extra = [f"[{t}]" for t in data if t not in _MC_FROM_SCENARIO]
    extra += [f"[{t}] {k}" for t, keys in _MC_FROM_SCENARIO.items() if keys for k in data.get(t, {})
              if k not in keys]
    if extra:
        raise HierlinError(f"{args.scenario}: hierlin montecarlo draws the vehicle, the start, the noise and the "
                           f"forces of each sample itself and takes from a scenario only [reference], [controller] "
                           f"(kind and options), [plant] control_rate and [run] t_end; the file also sets "
                           f"{', '.join(extra)} "
                           f"(run it with hierlin simulate, or drop them)")
    if data.get("plant", {}).get("kind", "ode") != "ode":
        raise HierlinError(f"{args.scenario}: hierlin montecarlo flies the ODE plant; the file sets [plant] kind = "
                           f"{data['plant']['kind']!r}")
    rate = data.get("plant", {}).get("control_rate")
    if rate is None:
        raise HierlinError(f"{args.scenario}: hierlin montecarlo flies sample-and-hold: the file needs "
                           f"[plant] control_rate (Hz)")
    t_end = float(data["run"]["t_end"])
    try:
        scenario = load_scenario(args.scenario)
        options = scenario.controller_options()
        return MonteCarloSpec(controller=scenario.controller_kind, t_end=t_end, rate=float(rate), settle=t_end / 2,
                              reference=dict(data["reference"]), turbulence=args.turbulence,
                              controller_options=options or None)
    except InvalidInputError as exc:
        raise HierlinError(f"{args.scenario}: {exc}") from None


def _cmd_montecarlo(args) -> int:
    if args.resume and args.force:
        raise HierlinError("--resume continues an interrupted run and --force starts over: pass one of them")
    names = (MC_CSV,) + ((MC_PARQUET,) if parquet_available() else ())
    out = check_output_dir(args.out, names=() if args.resume else names, force=args.force)
    stream = out / MC_STREAM
    if os.path.lexists(stream) and not (args.resume or args.force):
        raise HierlinError(f"{stream} holds the finished samples of an interrupted run; pass --resume to "
                           f"finish it or --force to start over")
    if args.resume and not os.path.lexists(stream) and os.path.lexists(out / MC_CSV):
        print(f"hierlin montecarlo: nothing to resume: {out / MC_CSV} is complete and no interrupted run is "
              f"left in {out} (pass --force to run again)", file=sys.stderr)
        return 0
    spec = _montecarlo_spec(args)
    out.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(out, (MC_CSV, MC_PARQUET, MC_STREAM))
    if args.scheduler is not None and args.executor != "dask":
        raise HierlinError(f"--scheduler {args.scheduler} is for --executor dask; got --executor {args.executor}")
    if args.executor == "dask" and args.scheduler is None and not args.quiet:
        print("hierlin montecarlo: no --scheduler: starting a Dask LocalCluster on this machine "
              "(docs/scaling.md: running on a real cluster)", file=sys.stderr)
    t0 = time.perf_counter()
    rows = monte_carlo(spec, args.n, seed=args.seed, executor=args.executor, scheduler=args.scheduler,
                       progress=not args.quiet, stream=stream, resume=args.resume, connect_timeout=args.connect_timeout)
    wall = time.perf_counter() - t0
    files = [rows_to_csv(out / MC_CSV, rows)]
    if parquet_available():
        files.append(rows_to_parquet(out / MC_PARQUET, rows))
    stream.unlink()
    ok = [r for r in rows if r["status"] == "completed"]
    errs = np.array([r["max_error_m"] for r in ok]) if ok else np.array([np.nan])
    flown = sum(r["t_final"] for r in rows)
    speed = (f"{flown:.6g} flight-s in {wall:.3g} s ({flown / max(wall, 1e-9):.4g} flight-s per wall-s)"
             if not args.resume else f"{wall:.3g} s (resumed: the samples read back are not timed apart)")
    stats = (f"median {np.median(errs):.4g} m, 90th percentile {np.percentile(errs, 90):.4g} m" if ok
             else "no flight completed, so no error statistics (see the status column)")
    print(f"{len(ok)}/{len(rows)} completed; max load error for t >= {spec.settle:g} s (the second half): "
          f"{stats}; {speed}")
    _print_files(files)
    return 0


def _number(kind, *, low, low_ok: bool, what: str):
    """An argparse type: a number of ``kind`` above ``low`` (or equal when ``low_ok``)."""

    def parse(text):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be {what}; got {text!r}") from None
        if not np.isfinite(value) or value < low or (value == low and not low_ok):
            raise argparse.ArgumentTypeError(f"must be {what}; got {text!r}")
        return value

    return parse


_POSITIVE_INT = _number(int, low=0, low_ok=False, what="a positive integer")
_POSITIVE = _number(float, low=0.0, low_ok=False, what="a positive number")


def _controller_name(text):
    """An argparse type: a controller kind, or a user's factory 'package.module:callable'."""
    try:
        controller_kind(text)
    except InvalidInputError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def _preflight(args) -> None:
    """Checks of the output of commands whose functions do not check it first themselves."""
    if args.command == "codegen":
        check_output_dir(args.out)


def _silence_stdout() -> None:
    """After a closed pipe: send what is still buffered for stdout nowhere, so that the
    interpreter's final flush does not raise again."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
    except (OSError, ValueError, AttributeError):
        pass


class _Help(argparse.ArgumentDefaultsHelpFormatter):
    """Help that shows each option's default: appended as "(default: X)" unless the help text
    already says what happens by default (a default of None, which means "not given", or a
    flag's False is then explained in words)."""

    def add_argument(self, action):
        super().add_argument(action)
        if isinstance(action, argparse._SubParsersAction) and action.choices:
            # argparse measures the sub-commands at the group's indent, not at their own (2 more):
            # without this, a name longer than the shortest column starts its help on a new line
            longest = max(len(name) for name in action.choices)
            self._action_max_length = max(self._action_max_length, longest + self._current_indent + 2)

    def _get_help_string(self, action):
        text = action.help or ""
        if ("default" in text or action.required
                or any(action.default is v for v in (None, False, argparse.SUPPRESS))):
            return text
        return super()._get_help_string(action)


#: One line per sub-command: the top-level --help lists them, each sub-command's --help starts
#: with its own.
COMMANDS = {
    "simulate": "the paper's closed loop, or a scenario file; key numbers",
    "reproduce": "the paper's §4: Figs. 2-7, their data and summary.json",
    "codegen": "dependency-free C99 of the controller (hierlin.c, hierlin.h)",
    "certify": "pre-flight certificate: singular conditions, tension, limits",
    "tune": "closed-form gains within the limits, confirmed by simulation",
    "compare": "controllers side by side under sample-and-hold",
    "animate": "3-D animation (.gif or .html) of a scenario run's folder",
    "plot": "PNGs of a run: tracking, errors, inputs, monitors, tension",
    "montecarlo": "Monte Carlo over initial states, mismatch, noise, forces",
}


def _parser() -> argparse.ArgumentParser:
    """The command line's parser (every sub-command, its options, their help and defaults)."""
    parser = argparse.ArgumentParser(
        prog="hierlin", formatter_class=_Help,
        description="Exact feedback linearization of a quadrotor with a cable-suspended load by "
                    "hierarchical linearization: the paper's §4, certificates, gains, comparisons, "
                    "Monte Carlo, C99 and animations.",
        epilog="'hierlin COMMAND --help' shows a command's options. Progress goes to stderr when it is a "
               "terminal; --quiet turns it off. Documentation: README.md and docs/.")
    parser.add_argument("--version", action="version", version=f"hierlin {__version__}")
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("-q", "--quiet", action="store_true",
                        help="no progress on stderr (shown only on a terminal anyway); results are still printed")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND",
                                title="commands (hierlin COMMAND --help for each)")

    def command(name):
        return sub.add_parser(name, help=COMMANDS[name], description=COMMANDS[name][0].upper() + COMMANDS[name][1:],
                              parents=[common], formatter_class=_Help)

    p = command("simulate")
    p.add_argument("scenario", nargs="?", default=None,
                   help="a TOML scenario file (examples/, docs/scenarios.md); default: the paper's saddle run")
    p.add_argument("--csv", action="store_true",
                   help="also write result.csv, named columns (and result.parquet with pyarrow; docs/results.md)")
    p.add_argument("--period", type=_POSITIVE, default=None, metavar="T", help="saddle period T in s (default: 7)")
    p.add_argument("--t-end", type=_POSITIVE, default=None, metavar="S", help="final time in s (default: 3 T)")
    p.add_argument("--out", default=None, metavar="DIR",
                   help="folder for simulate.json, result.* of a scenario (default: write nothing; a scenario "
                        "run needs it)")
    p.add_argument("--plot", action="store_true", help="also draw the run into --out DIR (as hierlin plot DIR)")
    p.add_argument("--force", action="store_true", help="overwrite existing files")
    p.set_defaults(func=_cmd_simulate)
    pl = command("plot")
    pl.add_argument("result", metavar="DIR",
                    help="folder written by hierlin simulate ... --out DIR (result.npz or result.csv, result.json)")
    pl.add_argument("--force", action="store_true", help="overwrite existing plots")
    pl.set_defaults(func=_cmd_plot)
    r = command("reproduce")
    r.add_argument("--out", required=True, metavar="DIR",
                   help="output folder (replaced whole when every file is written)")
    r.add_argument("--force", action="store_true", help="overwrite existing files")
    r.set_defaults(func=_cmd_reproduce)
    c = command("codegen")
    c.add_argument("scenario", nargs="?", default=None, metavar="FILE.toml",
                   help="a scenario file: its reference, vehicle and hierarchical gains; with [controller] kind = "
                        "\"robust\": the robust law at its [plant] control_rate, its state in a struct "
                        "(default: the saddle)")
    c.add_argument("--out", required=True, metavar="DIR", help="output folder")
    c.add_argument("--period", type=float, default=None, metavar="T", help="saddle period T in s (default: 7)")
    c.add_argument("--hover", type=float, nargs=3, default=None, metavar=("X", "Y", "Z"),
                   help="a hover reference at this load position in m instead of the saddle (default: the saddle)")
    c.add_argument("--force", action="store_true", help="overwrite existing files")
    c.set_defaults(func=_cmd_codegen)
    k = command("certify")
    _reference_options(k, ("start", "paper", "none"))
    k.add_argument("--no-search", action="store_true", help="skip the fastest-period search")
    _limit_options(k)
    k.add_argument("--json", default=None, metavar="FILE", help="write the certificate to this JSON file "
                                                                "(default: print only)")
    k.add_argument("--force", action="store_true", help="overwrite an existing JSON file")
    k.set_defaults(func=_cmd_certify)
    tu = command("tune")
    _reference_options(tu, ("start", "paper"))
    tu.add_argument("--speeds", type=_POSITIVE, nargs="+", default=None, metavar="S",
                    help=f"speed factors of the paper's poles to try (default: {' '.join(f'{v:g}' for v in SPEEDS)})")
    tu.add_argument("--no-confirm", action="store_true", help="skip the confirming simulation")
    _limit_options(tu)
    tu.add_argument("--json", default=None, metavar="FILE", help="write the result to this JSON file "
                                                                 "(default: print only)")
    tu.add_argument("--force", action="store_true", help="overwrite an existing JSON file")
    tu.set_defaults(func=_cmd_tune)
    m = command("compare")
    m.add_argument("--out", required=True, metavar="DIR", help="output folder")
    m.add_argument("--rate", type=_POSITIVE, default=500.0, metavar="HZ", help="control rate in Hz")
    m.add_argument("--quick", action="store_true", help="half-length runs and two rates (for tests)")
    m.add_argument("--force", action="store_true", help="overwrite existing files")
    m.set_defaults(func=_cmd_compare)
    a = command("animate")
    a.add_argument("result", help="folder with result.npz and result.json (hierlin simulate FILE.toml --out DIR)")
    a.add_argument("--out", required=True, metavar="FILE",
                   help=f"output file: {' or '.join(ANIMATION_SUFFIXES)} (.gif: an image, .html: an interactive page)")
    a.add_argument("--frames", type=_POSITIVE_INT, default=120, metavar="N", help="number of frames")
    a.add_argument("--force", action="store_true", help="overwrite an existing file")
    a.set_defaults(func=_cmd_animate)
    mc = command("montecarlo")
    mc.add_argument("scenario", nargs="?", default=None, metavar="FILE.toml",
                    help="a scenario file: its [reference], [controller] (kind and options), [plant] control_rate "
                         "and [run] t_end (default: the saddle and the options below)")
    mc.add_argument("--n", type=_POSITIVE_INT, default=32, metavar="N", help="number of samples")
    mc.add_argument("--controller", default=None, type=_controller_name, metavar="KIND",
                    help=f"the controller flown in every sample: one of {', '.join(CONTROLLER_KINDS)}, or a "
                         "user's law 'package.module:factory' (docs/contracts.md) (default: sampled-data)")
    mc.add_argument("--period", type=_POSITIVE, default=None, metavar="T", help="saddle period in s (default: 7)")
    mc.add_argument("--t-end", type=_POSITIVE, default=None, metavar="S",
                    help="duration of each run in s (errors are taken over its second half) (default: 14)")
    mc.add_argument("--rate", type=_POSITIVE, default=None, metavar="HZ", help="control rate in Hz (default: 200)")
    mc.add_argument("--turbulence", choices=("light", "moderate", "severe"), default=None,
                    help="Dryden turbulence (MIL-F-8785C, seeded per sample) on both bodies through the default "
                         "drag (default: none)")
    mc.add_argument("--seed", type=_number(int, low=0, low_ok=True, what="a nonnegative integer (the root "
                                           "of the seed sequence)"), default=0, metavar="SEED",
                    help="root of the seed sequence: sample i draws from its own child, so the same seed "
                         "gives the same table")
    mc.add_argument("--executor", choices=("local", "serial", "dask"), default="local",
                    help="local: a process pool on this machine; serial: one process; dask: a Dask "
                         "cluster (docs/scaling.md)")
    mc.add_argument("--scheduler", default=None, metavar="ADDR",
                    help="Dask scheduler address, with --executor dask (default: a LocalCluster on this machine)")
    mc.add_argument("--connect-timeout", type=_POSITIVE, default=5.0, metavar="S",
                    help="seconds to wait for the Dask scheduler")
    mc.add_argument("--out", required=True, metavar="DIR",
                    help=f"output folder ({MC_CSV}; {MC_STREAM} while running)")
    mc.add_argument("--force", action="store_true", help="overwrite montecarlo.csv, or drop an interrupted run")
    mc.add_argument("--resume", action="store_true",
                    help=f"finish an interrupted run from its {MC_STREAM} (same options)")
    mc.set_defaults(func=_cmd_montecarlo)
    return parser


#: Where hierlin's modules are: a warning issued from a file here is the package's own.
_PACKAGE_DIR = str(Path(__file__).resolve().parent)


@contextlib.contextmanager
def _warnings_as_lines(enabled: bool):
    """On the command line (``enabled``), a warning of hierlin's own (a
    :class:`~hierlin.errors.PlausibilityWarning`: a value that looks like a unit slip, or any
    warning issued from hierlin's modules, e.g. a robust law built for another delay than the
    loop's) is one line ``hierlin: warning: ...`` on stderr, once per message, without the source
    line that Python's default display adds; other warnings are shown as Python shows them.
    Called from Python (``main(argv)``), warnings are left to the caller."""
    if not enabled:
        yield
        return
    seen = set()
    with warnings.catch_warnings():
        default = warnings.showwarning

        def show(message, category, filename, lineno, file=None, line=None):
            ours = issubclass(category, PlausibilityWarning) or os.path.realpath(str(filename)).startswith(_PACKAGE_DIR)
            if not ours:
                return default(message, category, filename, lineno, file, line)
            text = str(message)
            if text not in seen:
                seen.add(text)
                print(f"hierlin: warning: {text}", file=sys.stderr, flush=True)

        warnings.showwarning = show
        warnings.simplefilter("always", PlausibilityWarning)  # every message once (``seen``), not once per line
        yield


def main(argv=None, *, command_line: bool | None = None) -> int:
    """Run the command line with ``argv`` (default: ``sys.argv[1:]``); returns the exit status.

    Parameters
    ----------
    argv : list of str, optional
    command_line : bool, optional
        Show hierlin's warnings as ``hierlin: warning: ...`` lines on stderr, as the
        ``hierlin`` program does (default: only when ``argv`` is None, i.e. when run as the
        program); called from Python with ``argv``, warnings are left to the caller.
    """
    parser = _parser()
    args = parser.parse_args(argv)
    try:
        _preflight(args)
        with _warnings_as_lines(argv is None if command_line is None else command_line):
            status = args.func(args)
        sys.stdout.flush()  # a closed pipe shows here, not in the interpreter's final flush
        return status
    except HierlinError as exc:
        print(f"hierlin: error: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:
        _silence_stdout()
        return 141  # 128 + SIGPIPE, what a tool killed by the signal reports
    except KeyboardInterrupt:
        print("hierlin: interrupted", file=sys.stderr)
        return 130
    except OSError as exc:
        where = f" ({exc.filename})" if getattr(exc, "filename", None) else ""
        print(f"hierlin: error: {exc.strerror or exc}{where}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
