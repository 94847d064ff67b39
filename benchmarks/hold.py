"""Speed of the Python sample-and-hold loop (hierlin.sim.sampled.run_sampled) with the quad-load
plant's hold in C (hierlin.sim.plant_hold, the default for a QuadLoad plant) against the same
loop with the Python RK4 hold (``python_hold=True``), measured in the same run (medians).

    python benchmarks/hold.py              # a Markdown table (about a minute)
    python benchmarks/hold.py --repeat 7

Every row is one 14 s run at 200 Hz of a compiled baseline (the runs of ``hierlin compare``'s
robustness grids): the paper's Saddle (T = 7 s) started on the reference, the plant's load 20 %
heavier than the controller's model. Both holds give the same samples (asserted here, tested in
tests/test_hold_c.py). Benchmarks are not tests: the tests check correctness only.
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import numpy as np

import hierlin as hl
from hierlin.control.baselines import GeometricController, HoverLQR
from hierlin.quadload.flatness import reference_state
from hierlin.quadload.params import QuadLoadParams
from hierlin.sim.conditions import SampleAndHold
from hierlin.sim.sampled import run_sampled

KW = dict(norm_tol=1e-6, singular_margin=1e-6)
T_END = 14.0


def median_time(fn, repeat):
    """Median wall seconds of ``fn`` over ``repeat`` calls (and its last result)."""
    times, out = [], None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times)), out


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5, help="repeats of each timing (medians)")
    args = ap.parse_args()
    model = hl.QuadLoad()
    plant = hl.QuadLoad(QuadLoadParams(m_L=0.12))
    ref = hl.Saddle(7.0)
    x0 = reference_state(ref)
    sampling = SampleAndHold(200.0)
    laws = (("GeometricController", GeometricController(model, ref)),
            ("HoverLQR (feed-forward)", HoverLQR(model, ref, feedforward=True)),
            ("HoverLQR", HoverLQR(model, ref)))
    rows = []
    for name, ctrl in laws:
        run = lambda python_hold: run_sampled(plant, ctrl, x0, T_END, sampling, python_hold=python_hold, **KW)
        run(False)  # builds / loads the hold extension and the law's kernel
        py, a = median_time(lambda: run(True), args.repeat)
        cc, b = median_time(lambda: run(False), args.repeat)
        assert a[3] is b[3] and np.array_equal(a[1], b[1]) and np.array_equal(a[2], b[2]), (a[4], b[4])
        rows.append((name, a[3].value, py, cc))
    print(f"# Python sample-and-hold loop, {T_END:g} s at 200 Hz, {platform.processor() or platform.machine()}, "
          f"{os.cpu_count()} cores, Python {platform.python_version()}, numpy {np.__version__} "
          f"(medians of {args.repeat}; shared, busy machine)\n")
    print("| baseline (status) | Python hold, s | C hold, s | speed-up |")
    print("|---|---:|---:|---:|")
    for name, status, py, cc in rows:
        print(f"| {name} ({status}) | {py:.3f} | {cc:.3f} | {py / cc:.1f}x |")
    print(f"\nload average during the run: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")


if __name__ == "__main__":
    main()
