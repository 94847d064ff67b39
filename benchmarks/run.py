"""Speed of hierlin's paths against the naive SymPy path, measured in one run (medians).

    python benchmarks/run.py           # prints a Markdown table (about 2 minutes)

Benchmarks are not tests: the tests check correctness only.
"""

from __future__ import annotations

import os
import platform
import subprocess
import sys
import tempfile
import textwrap
import time
import timeit
from pathlib import Path

import numpy as np
import scipy.integrate

import hierlin as hl

sys.path.insert(0, str(Path(__file__).parent))
import naive_sympy  # noqa: E402


# Batches run on all cores (OpenMP). OpenBLAS worker threads keep spinning for a fraction of a
# second after a BLAS call (here: the LQR design of a new controller); on a 2-core machine they
# halve the batch throughput measured in that window, so the batch numbers are taken after a
# one-second pause. The README says so.


def med(fn, number, repeat=7):
    return float(np.median(timeit.repeat(fn, number=number, repeat=repeat)) / number)


def child(code, env):
    out = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], env=env, capture_output=True,
                         text=True, check=True)
    return out.stdout.strip()


def closed_loop_scipy(model, u_of, x0, t_end=21.0):
    t0 = time.perf_counter()
    sol = scipy.integrate.solve_ivp(lambda t, x: model.dynamics_unchecked(x, u_of(t, x)), (0, t_end), x0,
                                    method="DOP853", rtol=1e-10, atol=1e-12)
    return t_end / (time.perf_counter() - t0), sol


def main():
    model = hl.QuadLoad()
    ref = hl.Saddle(7.0)
    x = hl.paper_initial_state()
    N = 10000
    X = np.ascontiguousarray(np.tile(x, (N, 1)) + 0.0)
    T = np.linspace(0, 7, N)
    rows = []

    # --- naive: SymPy Lie derivatives + cse + lambdify
    t0 = time.perf_counter()
    naive = naive_sympy.NaiveController(ref)
    b_naive = time.perf_counter() - t0
    one_naive = med(lambda: naive(0.3, x), 50)
    batch_naive = N / med(lambda: naive(T, X), 1, repeat=3)
    cl_naive, _ = closed_loop_scipy(model, naive, x)
    rows.append(["naive: SymPy Lie derivatives + cse + lambdify (NumPy)", b_naive, one_naive, None,
                 batch_naive, cl_naive, None])

    # --- hierlin, generated Python
    t0 = time.perf_counter()
    py = hl.HierarchicalController(model, ref, backend="python")
    b_py = time.perf_counter() - t0
    res_py = hl.simulate(model, py, x, t_end=21.0)
    t0 = time.perf_counter()
    hl.simulate(model, py, x, t_end=21.0)
    cl_py = 21.0 / (time.perf_counter() - t0)
    rows.append(["hierlin, SymEngine + CSE, generated Python (backend='python'), simulate()", b_py,
                 med(lambda: py(0.3, x), 200), med(lambda: py.evaluate_unchecked(0.3, x), 200),
                 N / med(lambda: py(T, X), 1, repeat=3), cl_py, float(res_py.max_deviation.max())])

    # --- hierlin, compiled: build in new processes (empty cache, then cached)
    with tempfile.TemporaryDirectory() as cache:
        env = dict(os.environ, HIERLIN_CACHE_DIR=cache)
        code = """
            import time
            t0 = time.perf_counter(); import hierlin as hl; t1 = time.perf_counter()
            c = hl.HierarchicalController(hl.QuadLoad(), hl.Saddle(7.0), backend="compiled")
            print(t1 - t0, time.perf_counter() - t1)
        """
        imp1, b_first = map(float, child(code, env).split())
        imp2, b_cached = map(float, child(code, env).split())
        # the same compiled kernel with the engine's symbolic chains instead of Taylor mode
        code_sym = """
            import time, timeit, numpy as np
            import hierlin as hl
            t0 = time.perf_counter()
            c = hl.HierarchicalController(hl.QuadLoad(), hl.Saddle(7.0), backend="compiled")
            b = time.perf_counter() - t0
            x = hl.paper_initial_state(); N = 10000
            X = np.ascontiguousarray(np.tile(x, (N, 1))); T = np.linspace(0, 7, N)
            med = lambda f, n: float(np.median(timeit.repeat(f, number=n, repeat=7)) / n)
            one, fast = med(lambda: c(0.3, x), 20000), med(lambda: c.control_unchecked(0.3, x), 20000)
            time.sleep(1.0)
            print(b, one, fast, N / med(lambda: c(T, X), 5), c.kernel_operations)
        """
        b_sym, one_sym, fast_sym, batch_sym, ops_sym = map(float, child(code_sym, dict(env, HIERLIN_TAYLOR="0")).split())
    c = hl.HierarchicalController(model, ref, backend="compiled")
    one_c = med(lambda: c(0.3, x), 20000)
    fast_c = med(lambda: c.control_unchecked(0.3, x), 20000)
    # the same on 1000 different states and times (arrays made beforehand, as a loop holds its
    # state), without and with out= (no allocation of u)
    rng = np.random.default_rng(14)
    Xv = X[:1000] + 0.0
    Xv[:, 7:13] += 0.3 * rng.normal(size=(1000, 6))
    tv, xv, o = [float(a) for a in rng.uniform(0, 14, 1000)], [np.array(r) for r in Xv], np.empty(4)
    c(np.array(tv), Xv)  # every state regular (a singular one would raise here, not time a refusal)
    cu = c.control_unchecked

    def varied():
        for ti, xi in zip(tv, xv):
            cu(ti, xi)

    def varied_out():
        for ti, xi in zip(tv, xv):
            cu(ti, xi, out=o)

    def varied_checked():
        for ti, xi in zip(tv, xv):
            c(ti, xi)

    one_varied = med(varied_checked, 10) / 1000
    fast_varied = med(varied, 20) / 1000
    fast_out = med(varied_out, 20) / 1000
    time.sleep(1.0)  # let the BLAS threads of the LQR design go to sleep (see the note above med)
    batch_c = N / med(lambda: c(T, X), 5)
    batch_shared = N / med(lambda: c(0.3, X), 5)
    threads = c.nthreads
    c.nthreads = 1
    batch_1 = N / med(lambda: c(T, X), 5)
    batch_shared_1 = N / med(lambda: c(0.3, X), 5)
    c.nthreads = threads
    kernel = c.kernel_handle()[0]
    Tb, Xb = np.empty(200000), np.empty((200000, 19))
    cl_kernel = 21.0 / med(lambda: kernel.simulate(x, 21.0, 1e-10, 1e-12, 1e300, 1e-3, c.kernel_handle()[1], Tb, Xb,
                                                   200000, 1e-6, 21e-6, np.empty(0), np.empty((0, 19))), 1, repeat=7)
    res_c = hl.simulate(model, c, x, t_end=21.0)
    assert res_c.settings["integrator"] == "compiled"
    cl_full = 21.0 / med(lambda: hl.simulate(model, c, x, t_end=21.0), 1, repeat=5)
    t0 = time.perf_counter()
    res_pc = hl.simulate(model, c, x, t_end=21.0, integrator="python")
    cl_pyloop = 21.0 / (time.perf_counter() - t0)
    rows.append(["hierlin compiled (backend='compiled'): ctrl(t, x) / control_unchecked, "
                 f"closed loop = compiled DOP853 kernel; {c.kernel_operations} ops", b_first, one_c, fast_c, batch_c, cl_kernel,
                 float(res_c.max_deviation.max())])
    rows.append(["  same, 1000 varied states and times; batch: one shared time ctrl(0.3, X)", None, one_varied,
                 fast_varied, batch_shared, None, None])
    rows.append(["  same, varied states, control_unchecked(t, x, out=u) (no allocation of u)", None, None, fast_out,
                 None, None, None])
    rows.append([f"  same kernel with the engine's symbolic chains (HIERLIN_TAYLOR=0), {int(ops_sym)} ops",
                 b_sym, one_sym, fast_sym, batch_sym, None, None])
    rows.append(["  same, simulate() default = the compiled loop, incl. samples, u, xi, L_i", None, None, None, None,
                 cl_full, float(res_c.max_deviation.max())])
    rows.append(["  same, simulate(integrator='python'): SciPy stepping, the reference", None, None, None, None,
                 cl_pyloop, float(res_pc.max_deviation.max())])

    base = rows[0]
    fmt = lambda v, f: "—" if v is None else f.format(v)
    ratio = lambda v, b, inverse: "" if v is None or b is None else f" ({(b / v) if inverse else (v / b):.3g}x)"
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, {platform.processor() or 'cpu'}, "
          f"CPython {platform.python_version()}, numpy {np.__version__}")
    print(f"one evaluation: compiled kernel {c.kernel_operations} operations (Taylor-mode chains + CSE), "
          f"engine's expressions {c.n_operations} after CSE (SymEngine count_ops)")
    print(f"compiled build: first {b_first:.2f} s (empty cache, new process), cached {b_cached:.3f} s "
          f"(new process; import hierlin {imp2:.2f} s not included)")
    print()
    print("| method | build [s] | one call [µs] | unchecked call [µs] | batch N=1e4 [states/s] "
          "| closed loop T=7, 21 s [sim s / wall s] | max abs(h - L) |")
    print("|---|---|---|---|---|---|---|")
    for name, b, one, fast, thr, cl, dev in rows:
        print(f"| {name} | {fmt(b, '{:.2f}')}{ratio(b, base[1], True)} "
              f"| {fmt(None if one is None else one * 1e6, '{:.3g}')}{ratio(one, base[2], True)} "
              f"| {fmt(None if fast is None else fast * 1e6, '{:.3g}')}{ratio(fast, base[2], True)} "
              f"| {fmt(thr, '{:.3g}')}{ratio(thr, base[4], False)} "
              f"| {fmt(cl, '{:.3g}')}{ratio(cl, base[5], False)} | {fmt(dev, '{:.1e}')} |")
    print()
    print("ratios are speed-ups against the naive row, measured in this run")
    print(f"compiled batch on one core: {batch_1:.3g} states/s with a time per state, {batch_shared_1:.3g} with one "
          f"shared time (the table: {threads} threads, {batch_c:.3g} and {batch_shared:.3g})")
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-m", "hierlin.cli", "reproduce", "--out", d], check=True,
                       capture_output=True)
        print(f"`hierlin reproduce --out DIR` (new process, warm kernel cache): "
              f"{time.perf_counter() - t0:.1f} s wall")


if __name__ == "__main__":
    main()
