"""Speed of hierlin's paths, measured in one run on this machine (medians).

    python benchmarks/run.py            # prints a table

Not a test: tests check correctness only.
"""

from __future__ import annotations

import platform
import subprocess
import sys
import tempfile
import time
import timeit

import numpy as np

import hierlin as hl


def median_time(fn, number, repeat=7):
    return float(np.median(timeit.repeat(fn, number=number, repeat=repeat)) / number)


def main():
    rows = []
    t0 = time.perf_counter()
    model = hl.QuadLoad()
    ctrl = hl.HierarchicalController(model, hl.Saddle(7.0))
    build = time.perf_counter() - t0
    x = hl.paper_initial_state()
    single = median_time(lambda: ctrl(0.3, x), 200)
    unchecked = median_time(lambda: ctrl.evaluate_unchecked(0.3, x), 200)
    X = np.tile(x, (10000, 1))
    batch = median_time(lambda: ctrl(0.3, X), 1, repeat=5)
    t0 = time.perf_counter()
    res = hl.simulate(model, ctrl, x, t_end=21.0)
    sim = time.perf_counter() - t0
    rows.append(("SymEngine + CSE, generated Python (math / NumPy)", build, single, unchecked,
                 1e4 / batch, 21.0 / sim, float(res.max_deviation.max())))
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-m", "hierlin.cli", "reproduce", "--out", d], check=True,
                       capture_output=True)
        repro = time.perf_counter() - t0
    print(f"machine: {platform.processor() or platform.machine()}, {platform.python_implementation()} "
          f"{platform.python_version()}, numpy {np.__version__}")
    print(f"flops of one evaluation (SymEngine count_ops after CSE): {ctrl.n_operations}")
    print()
    print("| method | build [s] | ctrl(t, x) [µs] | unchecked [µs] | batch (N=1e4) [states/s] | closed loop [sim s / wall s] | max abs(h - L) |")
    print("|---|---|---|---|---|---|---|")
    for name, b, s, u, thr, cl, dev in rows:
        print(f"| {name} | {b:.2f} | {s * 1e6:.0f} | {u * 1e6:.0f} | {thr:.3g} | {cl:.2f} | {dev:.1e} |")
    print()
    print(f"`hierlin reproduce --out DIR` (whole command, new process): {repro:.1f} s wall")


if __name__ == "__main__":
    main()
