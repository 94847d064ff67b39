"""Time per control instant of the robust law: the exported C99 (hierlin.codegen.robust_c)
against the Python law (RobustController.control_unchecked with backend="python"), on the same
measurements, and the law as it flies by default (backend="auto": the same C built into an
extension, hierlin.codegen.robust_kernel, called from RobustController.control_unchecked).

    python benchmarks/robust_c99.py            # prints a Markdown table (docs/robust.md)
    python benchmarks/robust_c99.py --repeat 5

The measurements are those of a 7 s flight of the T = 7 saddle at 100 Hz from eq. (18) on a
plant with a 30 % heavier load, with measurement noise (tests/test_robust_c99.py's flight):
700 instants, replayed after reset() through each law; the best of --repeat passes. The C is
compiled with the system compiler at -O2 and timed two ways: a loop in C over the 700 instants
(one ctypes call; the law alone) and one ctypes call per instant (as Python would call it). The
two agree to rounding (the test asserts 1e-9 of |u|); nothing is asserted here. The C-backed
law's column is the whole Python call (its wrapper, the extension's argument checks, the C step).
"""

from __future__ import annotations

import argparse
import ctypes
import platform
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np

import hierlin as hl
from hierlin.codegen.build import compiler
from hierlin.codegen.robust_c import export_robust_c99
from hierlin.sim.conditions import MeasurementNoise

VARIANTS = {"robust (integral, the default)": {},
            "robust + estimate, 2-period delay": {"observer_bandwidth": 20.0, "delay": 0.02}}

LOOP = """#include <stddef.h>
#include "hierlin.h"
int bench_run(int n, const double *t, const double *x, double *u)
{
    struct hierlin_robust_state s;
    int k, rc;
    hierlin_robust_reset(&s);
    for (k = 0; k < n; k++) if ((rc = hierlin_robust_step(&s, t[k], x + 19 * k, u + 4 * k)) != 0) return rc;
    return 0;
}
size_t bench_size(void) { return sizeof(struct hierlin_robust_state); }
"""


def _flight(law):
    rec = []
    plain = law.control_unchecked

    def recording(t, x):
        u = plain(t, x)
        rec.append((t, np.array(x, dtype=float)))
        return u

    law.control_unchecked = recording
    try:
        hl.fly(hl.QuadLoad(hl.QuadLoadParams(m_L=0.13)), law, hl.paper_initial_state(), 7.0, control_rate=100,
                    delay=law.design.delay_periods / law.rate,
                    noise=MeasurementNoise(position=5e-4, attitude=2e-4, seed=3))
    finally:
        del law.control_unchecked
    return np.array([r[0] for r in rec]), np.array([r[1] for r in rec])


def _best_step(law, T, X, repeat):
    """The best over ``repeat`` runs of the law's mean time per step along the recorded instants."""
    best = np.inf
    for _ in range(repeat):
        law.reset()
        t0 = time.perf_counter()
        for t, x in zip(T, X):
            law.control_unchecked(t, x)
        best = min(best, (time.perf_counter() - t0) / len(T))
    return best


def _measure(name, opts, repeat, folder):
    law = hl.robust_controller(hl.QuadLoad(), hl.Saddle(7.0), 100.0, backend="python", **opts)
    T, X = _flight(law)
    n = len(T)
    best_py = _best_step(law, T, X, repeat)
    flying = hl.robust_controller(hl.QuadLoad(), hl.Saddle(7.0), 100.0, **opts)
    best_backed = _best_step(flying, T, X, repeat)
    export_robust_c99(law, folder)
    (folder / "bench.c").write_text(LOOP)
    so = folder / "libbench.so"
    subprocess.run([compiler(), "-std=c99", "-O2", "-fPIC", "-shared", str(folder / "hierlin.c"), str(folder / "bench.c"),
                    f"-I{folder}", "-o", str(so), "-lm"], check=True)
    lib = ctypes.CDLL(str(so))
    dp = ctypes.POINTER(ctypes.c_double)
    lib.bench_run.argtypes = [ctypes.c_int, dp, dp, dp]
    Tc, Xc, U = np.ascontiguousarray(T), np.ascontiguousarray(X), np.empty((n, 4))
    best_loop = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        rc = lib.bench_run(n, Tc.ctypes.data_as(dp), Xc.ctypes.data_as(dp), U.ctypes.data_as(dp))
        best_loop = min(best_loop, (time.perf_counter() - t0) / n)
        assert rc == 0, rc
    lib.bench_size.restype = ctypes.c_size_t
    state = ctypes.create_string_buffer(lib.bench_size())
    lib.hierlin_robust_step.argtypes = [ctypes.c_void_p, ctypes.c_double, dp, dp]
    u = np.empty(4)
    best_call = np.inf
    rows = [np.ascontiguousarray(x) for x in X]
    for _ in range(repeat):
        lib.hierlin_robust_reset(state)
        t0 = time.perf_counter()
        for t, x in zip(T, rows):
            lib.hierlin_robust_step(state, float(t), x.ctypes.data_as(dp), u.ctypes.data_as(dp))
        best_call = min(best_call, (time.perf_counter() - t0) / n)
    return name, n, best_py, best_loop, best_call, best_backed, flying.backend, lib.bench_size()


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    print(f"{platform.machine()}, {platform.python_implementation()} {platform.python_version()}, "
          f"{Path(compiler()).name} -O2; {args.repeat} passes, the best")
    print("| law | instants | Python per step | C per step (loop in C) | C per step (ctypes call each) | "
          "Python / C | the law as it flies (backend='auto') per step | struct size |")
    print("|---|---|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        for k, (name, opts) in enumerate(VARIANTS.items()):
            folder = Path(tmp) / str(k)
            name, n, py, loop, call, backed, backend, size = _measure(name, opts, args.repeat, folder)
            print(f"| {name} | {n} | {py * 1e6:.0f} µs | {loop * 1e6:.1f} µs | {call * 1e6:.1f} µs | "
                  f"{py / loop:.0f} | {backed * 1e6:.1f} µs ({backend}) | {size} B |")


if __name__ == "__main__":
    main()
