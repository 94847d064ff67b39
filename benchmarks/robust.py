"""The robust law's targets (docs/robust.md), measured: each line one flight or one study, with
the geometric controller and the paper's sampled-data law beside it where the target compares.

    python benchmarks/robust.py                 # targets and the robustness grid (a few minutes)
    python benchmarks/robust.py --mc 1000       # and the Monte Carlo study, 1000 flights each
    python benchmarks/robust.py --only targets  # one part: targets | grid | mc
    python benchmarks/robust.py --backend python  # the robust law stepped in Python (default: its C)

Flights at 100 Hz sample-and-hold unless a line says otherwise; "last period" = the last 7 s of
a 21 s run of the T = 7 saddle. Every number is measured in this run; nothing is asserted (the
tests check correctness: tests/test_robust.py).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import platform
import time
import warnings
from concurrent.futures import ProcessPoolExecutor

import numpy as np

import hierlin as hl
from hierlin.sim.conditions import Disturbance
from hierlin.studies.compare import ROBUST_TOL, ROBUSTNESS_GRIDS, _robust_run, robustness_row
from hierlin.studies.factories import make_controller
from hierlin.studies.montecarlo import MonteCarloSpec, monte_carlo

MODEL = hl.QuadLoad()
SADDLE = hl.Saddle(7.0)

#: The robust law with and without the estimate (the default has none): the estimate for wind
#: and mismatch (its corrections at the default 20 rad/s) and the one that survives a stepping
#: force too (corrections at 7 rad/s); docs/robust.md.
VARIANTS = {"robust (integral)": {}, "robust + estimate": {"observer_bandwidth": 120.0},
            "robust + estimate, steps": {"observer_bandwidth": 120.0, "correction_bandwidth": 7.0}}
#: Where the robust law's step runs (--backend): robust_controller(..., backend=)
BACKEND = {"backend": "auto"}


def _controller(name, ref, rate, delay=0.0):
    if name in VARIANTS:
        return hl.robust_controller(MODEL, ref, rate, delay=delay, **VARIANTS[name], **BACKEND)
    return make_controller(name, MODEL, ref, rate=rate)


def _err(res, t_from):
    return f"{res.tracking_error(t_from).max():.3g} m" if res.ok else res.status.value


def targets(names):
    p0 = MODEL.params
    J = np.asarray(p0.J_B)
    J = np.diag(J) if J.ndim == 2 else J
    mismatched = hl.QuadLoad(dataclasses.replace(p0, m_L=1.3 * p0.m_L, l=1.1 * p0.l, J_B=tuple(1.2 * J)))
    forces = Disturbance(load=(0.03, 0.0, -0.04), drone=(0.06, 0.08, 0.0))
    rows = []
    for name in names:
        law = _controller(name, SADDLE, 100.0)   # built (and its C compiled, on a cache miss) before the clock
        t0 = time.perf_counter()
        nominal = hl.fly(MODEL, law, hl.paper_initial_state(), 21.0, control_rate=100)
        wall = time.perf_counter() - t0
        mis = hl.fly(mismatched, _controller(name, SADDLE, 100.0), hl.paper_initial_state(), 21.0,
                          control_rate=100, disturbance=forces)
        hover = hl.fly(MODEL, _controller(name, hl.Hover(), 100.0), hl.hover_state([0.0, 0.0, 0.0]), 30.0,
                            control_rate=100, disturbance=Disturbance(load=(0.05, 0.0, 0.0)))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the robust law is built for the delay; the others cannot be
            late = hl.fly(MODEL, _controller(name, SADDLE, 100.0, delay=0.02), hl.paper_initial_state(), 21.0,
                               control_rate=100, delay=0.02)
        rows.append((name, _err(nominal, 14.0), _err(mis, 14.0), _err(hover, 25.0), _err(late, 14.0),
                     f"{wall:.2f} s"))
    print("| controller | saddle from eq. 18: last period | + mismatch (m_L x1.3, l x1.1, J x1.2, "
          "0.1 N drone, 0.05 N load) | hover, 0.05 N push: offset after 25 s | saddle, 20 ms measurement delay "
          "| wall time of the 21 s flight |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print("| " + " | ".join(r) + " |")


def _grid_job(name, what, value):
    """The job of compare's robustness study (studies.compare._robust_run) for a row here."""
    kind, options = ("robust", dict(VARIANTS[name], **BACKEND)) if name in VARIANTS else (name, {})
    return (kind, what, value, 14.0, 7.0, options)


def grid(names, workers):
    """The robustness grid of hierlin compare (the same runs as studies.compare.robustness)."""
    jobs = [(n, w, v) for n in names for w, vals in ROBUSTNESS_GRIDS.items() for v in vals]
    with ProcessPoolExecutor(workers) as ex:
        runs = list(ex.map(_robust_run, [_grid_job(*j) for j in jobs]))
    results = [(n, w, v, ok) for (n, w, v), (_, _, _, ok, _) in zip(jobs, runs)]
    print(f"| controller | {' | '.join(ROBUSTNESS_GRIDS)} |")
    print("|---" * (len(ROBUSTNESS_GRIDS) + 1) + "|")
    for n in names:
        row = robustness_row([(w, v, o) for nn, w, v, o in results if nn == n])
        print(f"| {n} | " + " | ".join("—" if c is None else f"{c}" for c in row.values()) + " |")
    print(f"(largest value, smallest rate, that still tracks: completes, max error after 7 s < {ROBUST_TOL} m)")


#: The issue's Monte Carlo: 2 sigma = 30 % load mass, 10 % cable length, 20 % inertia; noise and gusts.
MC_SPEC = dict(period=7.0, t_end=21.0, rate=100.0, settle=14.0, position=0.1, swing=0.05, velocity=0.05,
               m_L=0.15, l=0.05, inertia=0.1, noise_position=0.002, noise_attitude=0.001, force=0.02)


def mc(n, kinds, workers, turbulence=None, force=None):
    spec = dict(MC_SPEC, **({"force": 0.0, "turbulence": turbulence} if turbulence else {}))
    if force is not None and not turbulence:
        spec["force"] = force
    print("| controller | flights | completed | median last-period max error | 90th percentile | wall time |")
    print("|---|---|---|---|---|---|")
    for name in kinds:
        kind, options = ("robust", VARIANTS[name]) if name in VARIANTS else (name, {})
        if kind == "robust":
            options = dict(options, **BACKEND)
        t0 = time.perf_counter()
        rows = monte_carlo(MonteCarloSpec(controller=kind, controller_options=options, **spec), n, seed=1,
                           workers=workers)
        wall = time.perf_counter() - t0
        errs = np.array([r["max_error_m"] for r in rows if r["status"] == "completed"])
        med = f"{np.median(errs):.3g} m" if errs.size else "—"
        p90 = f"{np.percentile(errs, 90):.3g} m" if errs.size else "—"
        print(f"| {name} | {n} | {errs.size / n:.1%} | {med} | {p90} | {wall:.0f} s |")
    print(f"(spec: {json.dumps(spec)}; Gaussian draws, seed 1)")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--only", choices=("targets", "grid", "mc"), default=None)
    ap.add_argument("--mc", type=int, default=0, metavar="N",
                    help="Monte Carlo flights per controller (0: none; with --only mc: 100)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--turbulence", choices=("light", "moderate", "severe"), default=None,
                    help="Monte Carlo: Dryden gusts (with drag) in place of the stepping random force")
    ap.add_argument("--estimate", action="store_true",
                    help="Monte Carlo: also the robust law with the estimate (both settings of VARIANTS)")
    ap.add_argument("--force", type=float, default=None, metavar="SIGMA",
                    help="Monte Carlo: sigma in N of the stepping random force on the load (default 0.02; 0: none, "
                         "the vehicle's mismatch and the noise alone); not with --turbulence")
    ap.add_argument("--backend", choices=("auto", "python"), default="auto",
                    help="where the robust law's step runs: its exported C where it can be built (auto, the "
                         "default) or Python")
    args = ap.parse_args(argv)
    if (args.turbulence or args.estimate or args.force is not None) and not (args.mc or args.only == "mc"):
        ap.error("--turbulence, --force and --estimate set the Monte Carlo study: add --mc N (or --only mc)")
    if args.force is not None and args.turbulence:
        ap.error("--force sets the stepping random force, which --turbulence replaces (Dryden gusts, no random "
                 "force): give one of them")
    if args.force is not None and not (math.isfinite(args.force) and args.force >= 0):
        ap.error(f"--force must be a finite sigma >= 0 in N (0: no random force); got --force {args.force}")
    BACKEND["backend"] = args.backend
    print(f"machine: {platform.machine()}, {platform.processor() or 'cpu'}, Python {platform.python_version()}, "
          f"hierlin {hl.__version__}; the robust law's step: backend={args.backend!r}\n")
    names = list(VARIANTS) + ["sampled-data", "geometric", "hover-lqr-ff"]
    if args.only in (None, "targets"):
        targets(names)
        print()
    if args.only in (None, "grid"):
        grid(names, args.workers)
        print()
    if args.only == "mc" or args.mc:
        mc(args.mc or 100, ["robust"] + (["robust + estimate", "robust + estimate, steps"] if args.estimate else [])
           + ["geometric"], args.workers, args.turbulence, args.force)


if __name__ == "__main__":
    main()
