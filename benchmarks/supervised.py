"""The supervised law (docs/robust.md, "Large swings"), measured: its row of the robustness grid,
the nominal saddle from eq. (18) beside the robust law alone, and the 1.2 rad swing flown by the
supervised law, the robust law and the hover LQR + feed-forward (a figure).

    python benchmarks/supervised.py --out DIR                 # everything (a few minutes, one core)
    python benchmarks/supervised.py --only grid --out DIR     # one part: grid | nominal | swing

Every number is measured in this run; nothing is asserted (the tests check correctness:
tests/test_supervised.py). The grid's runs are compare's (``studies.compare._robust_run``: the
T = 7 saddle from its reference state, 200 Hz, 14 s; "tracks" = completes with the max load
error after 7 s below 0.1 m), one at a time unless --workers says otherwise.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

import hierlin as hl
from hierlin.studies.compare import ROBUST_TOL, ROBUSTNESS_GRIDS, _on_reference, _robust_run, robustness_row
from hierlin.studies.factories import make_controller

MODEL = hl.QuadLoad()
SADDLE = hl.Saddle(7.0)


def grid(workers, options=None):
    """The supervised law's row: for each column the largest value (smallest rate) up to which
    every run tracks (``options``: the robust primary's, e.g. the estimate's)."""
    jobs = [("supervised", w, v, 14.0, 7.0, dict(options or {})) for w, vals in ROBUSTNESS_GRIDS.items() for v in vals]
    t0 = time.perf_counter()
    if workers > 1:
        with ProcessPoolExecutor(max_workers=workers) as ex:
            runs = list(ex.map(_robust_run, jobs))
    else:
        runs = [_robust_run(j) for j in jobs]
    row = robustness_row([(w, v, ok) for _, w, v, ok, _ in runs])
    for r in runs:
        print("  ", r)
    print(f"grid row (tolerance {ROBUST_TOL} m; the robust primary's options {options or {}}): {row}  "
          f"[{time.perf_counter() - t0:.0f} s]")
    return {"row": row, "primary_options": dict(options or {}), "runs": [list(r) for r in runs]}


def nominal():
    """The saddle from eq. (18) at 100 Hz, 21 s: the robust law alone and supervised."""
    out = {}
    U = None
    for name in ("robust", "supervised"):
        law = make_controller(name, MODEL, SADDLE, rate=100.0)
        t0 = time.perf_counter()
        res = hl.fly(MODEL, law, hl.paper_initial_state(), 21.0, control_rate=100)
        wall = time.perf_counter() - t0
        err = float(res.tracking_error(14.0).max()) if res.ok else None
        out[name] = {"status": res.status.value, "last_period_max_error_m": err, "wall_s": round(wall, 2)}
        if name == "supervised":
            out[name]["modes"] = [(m.t, m.mode) for m in law.modes]
            out[name]["inputs_identical_to_robust"] = bool(np.array_equal(U, res.u))
        U = res.u
        print(f"nominal {name}: {out[name]}")
    return out


def swing(out_dir: Path, angle=1.2):
    """The grid's swing start flown by three laws; the figure ``supervised_swing.png``."""
    x0 = _on_reference(SADDLE, np.zeros(3))
    p = np.array([math.sin(angle), 0.0, -math.cos(angle)])
    x0[13:16] = p
    x0[16:19] -= (x0[16:19] @ p) * p
    runs, laws = {}, {}
    for name in ("supervised", "robust", "hover-lqr-ff"):
        law = make_controller(name, MODEL, SADDLE, rate=200.0)
        res = hl.fly(MODEL, law, x0, 14.0, control_rate=200)
        runs[name], laws[name] = res, law
        err = float(res.tracking_error(7.0).max()) if res.ok else None
        print(f"swing {angle} rad, {name}: {res.status.value} at t = {res.t_final:.3g} s, max error after 7 s {err}")
    sup = laws["supervised"]
    print("  supervised modes:", [(m.t, m.mode, m.why) for m in sup.modes])
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    for name, res in runs.items():
        e = res.tracking_error(0.0)
        sw = np.degrees(np.arccos(np.clip(-res.x[:, 15], -1, 1)))
        label = f"{name} ({res.status.value})"
        axes[0].semilogy(res.t, np.maximum(e, 1e-6), label=label)
        axes[1].plot(res.t, sw, label=label)
    res = runs["supervised"]
    rec = sup.mode_at(res.t) == "recovery"
    for ax in axes:
        ax.fill_between(res.t, 0, 1, where=rec, transform=ax.get_xaxis_transform(), color="0.85",
                        label="supervised: recovery law flies")
        ax.grid(alpha=0.3)
    axes[0].axhline(ROBUST_TOL, color="k", ls=":", lw=1, label="grid tolerance 0.1 m")
    axes[0].set_ylabel("load tracking error [m]")
    axes[1].set_ylabel("swing angle of p from -e3 [deg]")
    axes[1].set_xlabel("t [s]")
    axes[0].legend(fontsize=8, loc="upper right")
    fig.suptitle(f"T = 7 saddle from its reference state with the cable swung by {angle} rad, 200 Hz")
    fig.tight_layout()
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / "supervised_swing.png"
    fig.savefig(path, dpi=100)
    print("figure:", path)
    return {name: {"status": r.status.value, "t_final": float(r.t_final)} for name, r in runs.items()} | {
        "modes": [(m.t, m.mode, m.why) for m in sup.modes]}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--only", choices=("grid", "nominal", "swing"), default=None)
    ap.add_argument("--out", type=Path, required=True, help="folder for the figure and supervised.json")
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--estimate", action="store_true",
                    help="grid: the robust primary with the estimate (observer_bandwidth=120, docs/robust.md)")
    args = ap.parse_args(argv)
    summary = {}
    if args.only in (None, "nominal"):
        summary["nominal"] = nominal()
    if args.only in (None, "swing"):
        summary["swing"] = swing(args.out)
    if args.only in (None, "grid"):
        summary["grid"] = grid(args.workers, {"observer_bandwidth": 120.0} if args.estimate else None)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "supervised.json").write_text(json.dumps(summary, indent=1, default=str))


if __name__ == "__main__":
    main()
