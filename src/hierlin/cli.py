"""Command line: ``hierlin reproduce`` (the whole of the paper's §4, figures included),
``hierlin simulate`` (the paper's closed loop) and ``hierlin codegen`` (C99 of the controller)."""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

from hierlin._util import write_csv_atomic, write_json_atomic
from hierlin.codegen.c_kernel import export_c99
from hierlin.control.hierarchical import HierarchicalController
from hierlin.errors import HierlinError
from hierlin.quadload.flatness import reference_state
from hierlin.quadload.model import QuadLoad
from hierlin.quadload.state import paper_initial_state
from hierlin.references.trajectories import load_waypoints
from hierlin.sim.api import simulate
from hierlin.studies.animate import animate_result_dir
from hierlin.studies.certify import certify
from hierlin.studies.compare import compare
from hierlin.studies.factories import CONTROLLER_KINDS, REFERENCE_KINDS, make_reference
from hierlin.studies.montecarlo import MonteCarloSpec, monte_carlo
from hierlin.studies.reproduce import reproduce
from hierlin.studies.scenario import run_scenario

__all__ = ["main"]


def _write_json(path: Path, data: dict, force: bool) -> None:
    if path.exists() and not force:
        raise HierlinError(f"{path} exists; pass --force to overwrite it")
    write_json_atomic(path, data)


def _cmd_simulate(args) -> int:
    if args.scenario is not None:
        if args.out is None:
            raise HierlinError("a scenario run needs --out DIR")
        res = run_scenario(args.scenario, args.out, csv=True if args.csv else None, force=args.force)
        print(f"hierlin simulate {args.scenario}: {res.status.value} ({res.message}); wrote {args.out}")
        return 0 if res.ok else 1

    t0 = time.perf_counter()
    model = QuadLoad()
    ref = make_reference("saddle", period=args.period)
    ctrl = HierarchicalController(model, ref)
    t_build = time.perf_counter() - t0
    t_end = args.t_end if args.t_end is not None else 3 * args.period
    res = simulate(model, ctrl, paper_initial_state(), t_end=t_end, progress=True)
    t_total = time.perf_counter() - t0
    x = res.x
    summary = {
        "period": args.period, "t_end": t_end, "status": res.status.value, "message": res.message,
        "t_final": res.t_final,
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
    print(f"hierlin simulate: saddle T = {args.period:g} s from eq. (18), t in [0, {t_end:g}] s")
    print(f"  status            {res.status.value} ({res.message})")
    print(f"  relative degrees  {ctrl.relative_degrees}, linearized dimension {ctrl.dimension}")
    for name, F in zip(("F1", "F2", "F3", "F4"), ctrl.gains):
        print(f"  {name:<17} {np.round(F, 3).tolist()}")
    for i, a in enumerate(res.xi):
        print(f"  xi{i + 1}(0)            {np.round(a[0], 3).tolist()}")
    print("  max |h_i - L_i|   " + ", ".join(f"{v:.2e}" for v in res.max_deviation))
    print(f"  norm drift q, p   {summary['max_norm_drift_q']:.1e}, {summary['max_norm_drift_p']:.1e}; "
          f"max |(p, omega)| {summary['max_abs_p_dot_omega']:.1e}")
    print(f"  min beta1 {summary['min_beta1']:.4g}, min det beta2 {summary['min_det_beta2']:.4g}, "
          f"min tension {summary['min_tension']:.4g} N")
    print(f"  wall time         {t_total:.2f} s (controller build {t_build:.2f} s)")
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        _write_json(out / "simulate.json", summary, args.force)
        print(f"  wrote             {out / 'simulate.json'}")
    return 0 if res.ok else 1


def _cmd_reproduce(args) -> int:
    summary = reproduce(Path(args.out), force=args.force, progress=True)
    return 0 if summary["run"]["status"] == "completed" else 1


def _cmd_codegen(args) -> int:
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise HierlinError(f"--out {out} is a file; pass a folder (it is created if missing)")
    for name in ("hierlin.c", "hierlin.h"):
        if os.path.lexists(out / name) and not args.force:  # a link, even a dangling one, counts
            raise HierlinError(f"{out / name} exists; pass --force to overwrite it")
    ref = (make_reference("saddle", period=args.period) if args.hover is None
           else make_reference("hover", position=args.hover))
    ctrl = HierarchicalController(QuadLoad(), ref, backend="python")
    c_path, h_path = export_c99(ctrl, out)
    print(f"wrote {c_path} and {h_path}: int hierlin_control(double t, const double x[19], "
          f"double u[4], double diag[2]) and hierlin_control_checked (the same after the state "
          f"checks) for {ref!r}; return codes in {h_path.name}")
    return 0


def _certify_reference(args):
    """A named reference (the factories' table; --period and --radius, which is the size of a
    figure-eight) or waypoints from a file."""
    kind = "figure8" if args.reference == "figure-eight" else args.reference
    if kind not in REFERENCE_KINDS or kind == "waypoints":
        return load_waypoints(args.reference, total_time=args.total_time)
    params = {}
    if args.period is not None:
        params["period"] = args.period
    if args.radius is not None:
        params["size" if kind == "figure8" else "radius"] = args.radius
    return make_reference(kind, **params)


def _cmd_certify(args) -> int:
    ref = _certify_reference(args)
    x0 = {"paper": paper_initial_state(), "none": None}.get(args.x0)
    if args.x0 == "start":
        x0 = reference_state(ref, 0.0, offset=args.offset)
    cert = certify(ref, x0=x0, search=not args.no_search)
    print(cert.describe())
    if args.json:
        out = Path(args.json)
        out.parent.mkdir(parents=True, exist_ok=True)
        _write_json(out, cert.as_dict(), args.force)
        print(f"wrote {out}")
    return 0 if cert.regular else 1


def _cmd_compare(args) -> int:
    compare(Path(args.out), rate=args.rate, quick=args.quick, force=args.force, progress=True)
    return 0


def _cmd_animate(args) -> int:
    out = Path(args.out)
    if out.exists() and not args.force:
        raise HierlinError(f"{out} exists; pass --force to overwrite it")
    animate_result_dir(args.result, out, frames=args.frames, progress=True)
    print(f"wrote {out}")
    return 0


def _cmd_montecarlo(args) -> int:
    spec = MonteCarloSpec(controller=args.controller, period=args.period, t_end=args.t_end,
                          rate=args.rate, settle=args.t_end / 2)
    rows = monte_carlo(spec, args.n, seed=args.seed, executor=args.executor,
                       scheduler=args.scheduler, progress=True)
    out = Path(args.out)
    if (out / "montecarlo.csv").exists() and not args.force:
        raise HierlinError(f"{out / 'montecarlo.csv'} exists; pass --force to overwrite it")
    out.mkdir(parents=True, exist_ok=True)
    write_csv_atomic(out / "montecarlo.csv", rows)
    ok = [r for r in rows if r["status"] == "completed"]
    errs = np.array([r["max_error_m"] for r in ok]) if ok else np.array([np.nan])
    print(f"{len(ok)}/{len(rows)} completed; max load error after settling: median {np.median(errs):.4g} m, "
          f"90th percentile {np.percentile(errs, 90):.4g} m; wrote {out / 'montecarlo.csv'}")
    return 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="hierlin", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("simulate", help="simulate the paper's closed loop (or a scenario file) and print its key numbers")
    p.add_argument("scenario", nargs="?", default=None, help="a TOML scenario file (see hierlin.studies.scenario)")
    p.add_argument("--csv", action="store_true", help="also write result.csv (scenario runs)")
    p.add_argument("--period", type=float, default=7.0, help="saddle period T in s (default 7)")
    p.add_argument("--t-end", type=float, default=None, help="final time in s (default 3 T)")
    p.add_argument("--out", default=None, help="folder for simulate.json")
    p.add_argument("--force", action="store_true", help="overwrite existing files")
    p.set_defaults(func=_cmd_simulate)
    r = sub.add_parser("reproduce", help="reproduce the paper's §4: figures 2-7 and summary.json")
    r.add_argument("--out", required=True, help="output folder")
    r.add_argument("--force", action="store_true", help="overwrite existing files")
    r.set_defaults(func=_cmd_reproduce)
    c = sub.add_parser("codegen", help="write dependency-free C99 of the controller (hierlin.c, hierlin.h)")
    c.add_argument("--out", required=True, help="output folder")
    c.add_argument("--period", type=float, default=7.0, help="saddle period T in s (default 7)")
    c.add_argument("--hover", type=float, nargs=3, default=None, metavar=("X", "Y", "Z"),
                   help="a hover reference at this load position instead of the saddle")
    c.add_argument("--force", action="store_true", help="overwrite existing files")
    c.set_defaults(func=_cmd_codegen)
    k = sub.add_parser("certify", help="pre-flight certificate of regularity for a reference")
    k.add_argument("reference", help="saddle, circle, figure8, or a waypoint file (.csv or .toml)")
    k.add_argument("--period", type=float, default=None, help="period in s (periodic references)")
    k.add_argument("--radius", type=float, default=None, help="radius in m (saddle, circle) or size (figure8)")
    k.add_argument("--total-time", type=float, default=None, help="duration in s (waypoints)")
    k.add_argument("--x0", choices=("start", "paper", "none"), default="start",
                   help="transient from the reference's start (+ --offset), eq. (18), or none")
    k.add_argument("--offset", type=float, nargs=3, default=(0.0, 0.0, 0.0), metavar=("DX", "DY", "DZ"),
                   help="initial load offset from the reference in m (with --x0 start)")
    k.add_argument("--no-search", action="store_true", help="skip the fastest-period search")
    k.add_argument("--json", default=None, help="write the certificate to this JSON file")
    k.add_argument("--force", action="store_true", help="overwrite an existing JSON file")
    k.set_defaults(func=_cmd_certify)
    m = sub.add_parser("compare", help="controllers side by side under sample-and-hold (table + figure)")
    m.add_argument("--out", required=True, help="output folder")
    m.add_argument("--rate", type=float, default=500.0, help="control rate in Hz (default 500)")
    m.add_argument("--quick", action="store_true", help="half-length runs and two rates (for tests)")
    m.add_argument("--force", action="store_true", help="overwrite existing files")
    m.set_defaults(func=_cmd_compare)
    a = sub.add_parser("animate", help="3-D animation (GIF) of a result folder from hierlin simulate SCENARIO")
    a.add_argument("result", help="folder with result.npz and result.json")
    a.add_argument("--out", required=True, help="output .gif, or .html for an interactive page")
    a.add_argument("--frames", type=int, default=120, help="number of frames (default 120)")
    a.add_argument("--force", action="store_true", help="overwrite an existing file")
    a.set_defaults(func=_cmd_animate)
    mc = sub.add_parser("montecarlo", help="Monte Carlo over initial states, mismatch, noise, disturbances")
    mc.add_argument("--n", type=int, default=32, help="number of samples")
    mc.add_argument("--controller", default="sampled-data",
                    choices=CONTROLLER_KINDS)
    mc.add_argument("--period", type=float, default=7.0)
    mc.add_argument("--t-end", type=float, default=14.0)
    mc.add_argument("--rate", type=float, default=200.0)
    mc.add_argument("--seed", type=int, default=0)
    mc.add_argument("--executor", choices=("local", "serial", "dask"), default="local")
    mc.add_argument("--scheduler", default=None, help="Dask scheduler address (with --executor dask)")
    mc.add_argument("--out", required=True)
    mc.add_argument("--force", action="store_true")
    mc.set_defaults(func=_cmd_montecarlo)
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except HierlinError as exc:
        print(f"hierlin: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
