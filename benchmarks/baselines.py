"""Speed of the baselines: the Python formulas against the compiled laws, measured in one run
(medians of 7 repeats; the machine is shared, so single numbers vary by tens of percent).

    python benchmarks/baselines.py     # prints a Markdown table (about a minute)

Rows: one call ``ctrl(t, x)`` (checked), one ``ctrl.control_unchecked(t, x)``, a batch
``ctrl(T, X)`` of N states (per state), on the T = 7 saddle at states near it, and one closed
loop (``simulate``, 7 s sampled at 500 Hz from 10 cm off the reference; timed once, in s). The hierarchical
controller's compiled call is measured in the same run for scale. Benchmarks are not tests: the
tests (tests/test_baselines_compiled.py) check that both backends agree.
"""

from __future__ import annotations

import platform
import timeit

import numpy as np

import hierlin as hl
from hierlin.quadload.flatness import reference_state


def med(fn, number, repeat=7):
    """Median seconds per call of ``fn`` over ``repeat`` runs of ``number`` calls."""
    return float(np.median(timeit.repeat(fn, number=number, repeat=repeat)) / number)


def cpu_name() -> str:
    """The CPU's model name (Linux), else what platform knows."""
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def states(model, ref, n, seed=0):
    """n states near the reference (load 10 cm off) at times spread over one period."""
    rng = np.random.default_rng(seed)
    T = np.linspace(0.0, 7.0, n)
    X = np.array([reference_state(ref, t, model.params, offset=0.1 * rng.normal(size=3)) for t in T])
    return T, np.ascontiguousarray(X)


def main():
    model = hl.QuadLoad()
    ref = hl.Saddle(7.0)
    T, X = states(model, ref, 200)
    t, x = 1.3, X[37].copy()
    x0 = reference_state(ref, 0.0, model.params, offset=(0.1, 0.0, 0.0))
    rows, loops = [], []
    laws = [("geometric", hl.GeometricController, {}), ("hover LQR", hl.HoverLQR, {}),
            ("hover LQR + feed-forward", hl.HoverLQR, {"feedforward": True})]
    for name, cls, opts in laws:
        py = cls(model, ref, backend="python", **opts)
        cc = cls(model, ref, backend="compiled", **opts)
        n_py = 30 if name != "hover LQR" else 300
        call_py, call_cc = med(lambda: py(t, x), n_py), med(lambda: cc(t, x), 20000)
        unc_py = med(lambda: py.control_unchecked(t, x), n_py)
        unc_cc = med(lambda: cc.control_unchecked(t, x), 20000)
        Tb, Xb = T[:20], X[:20]
        batch_py = med(lambda: py(Tb, Xb), 2, repeat=5) / len(Tb)
        batch_cc = med(lambda: cc(T, X), 500) / len(T)
        rows += [(name, "ctrl(t, x)", call_py, call_cc), (name, "control_unchecked(t, x)", unc_py, unc_cc),
                 (name, f"ctrl(T, X), per state (N = {len(T)} compiled, {len(Tb)} Python)", batch_py, batch_cc)]
        # a closed loop paced by the controller: 7 s at 500 Hz (sample-and-hold), once each
        loop = [timeit.timeit(lambda: hl.fly(model, c, x0, t_end=7.0, control_rate=500.0), number=1)
                for c in (py, cc)]
        loops.append((name, *loop))
    hier = hl.HierarchicalController(model, ref, backend="compiled")
    hier_call = med(lambda: hier(t, x), 20000)
    print(f"Baselines on {cpu_name()} ({platform.machine()}), Python {platform.python_version()}, "
          f"numpy {np.__version__}; medians of 7 repeats on a shared machine\n")
    print("| controller | call | Python [µs] | compiled [µs] | Python / compiled |")
    print("|---|---|---|---|---|")
    for name, what, a, b in rows:
        print(f"| {name} | {what} | {a * 1e6:,.1f} | {b * 1e6:.2f} | {a / b:,.0f} |")
    print(f"| hierarchical (compiled, for scale) | ctrl(t, x) | — | {hier_call * 1e6:.2f} | — |")
    print("\n| controller | simulate(t_end=7, control_rate=500): Python [s] | compiled [s] | Python / compiled |")
    print("|---|---|---|---|")
    for name, a, b in loops:
        print(f"| {name} | {a:.2f} | {b:.2f} | {a / b:.1f} |")


if __name__ == "__main__":
    main()
