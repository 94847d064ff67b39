"""Speed of the compiled sample-and-hold flight with rotors and motors (and with drag and
Dryden wind) against the Python loop (with its Python hold, the reference, and with its C hold),
measured in the same run (medians).

    python benchmarks/rotors.py              # a Markdown table (about a minute)
    python benchmarks/rotors.py --repeat 5

Every row flies the paper's Saddle (T = 7 s) for 21 s at 100 Hz from its reference state with
the hierarchical law (compiled kernel) on a :class:`hierlin.RotorQuadLoad` (X layout, rotor
limits 1.5 x hover, tau = 20 ms), RK4 substeps of 1 ms; the wind rows add drag on the load and
a wind of 1 m/s with light Dryden turbulence (``Aerodynamics(drone_cda=0, rotor_drag=0,
wind=Wind(mean=(1, 0, 0), turbulence=Dryden("light")))``: with the default drag on the drone
too the hierarchical law loses its decoupling at 4 s on this saddle, a run too short to time). Both loops fly the
same run (the compiled flight agrees with the Python loop to 1e-12 here; the tests bound it at
1e-9: tests/test_rotors_compiled.py). Benchmarks are not tests: the tests check correctness
only.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
from pathlib import Path

import numpy as np

import hierlin as hl
from hierlin.quadload.flatness import reference_state
from hierlin.sim.conditions import SampleAndHold
from hierlin.sim.flight import run_held_compiled
from hierlin.sim.measured import measured_controller
from hierlin.sim.sampled import run_sampled

sys.path.insert(0, str(Path(__file__).parent))
from hold import median_time  # noqa: E402  (the benchmarks' one timer)

T_END = 21.0
KW = dict(norm_tol=1e-6, singular_margin=1e-6)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0].replace("\n", " "))
    ap.add_argument("--repeat", type=int, default=3, help="repeats of each timing (medians; default 3)")
    args = ap.parse_args()
    model = hl.QuadLoad()
    ref = hl.Saddle(7.0)
    law = hl.HierarchicalController(model, ref, backend="compiled")
    plant = hl.RotorQuadLoad()
    ctrl = measured_controller(plant, law)  # as simulate hands it to the loops
    x0 = plant.extend_state(reference_state(ref, 0.0))
    wind = hl.Aerodynamics(drone_cda=0.0, rotor_drag=0.0, wind=hl.Wind(mean=(1.0, 0.0, 0.0), turbulence=hl.Dryden(
        severity="light", seed=1, duration=T_END)))
    loops = (("Python loop, Python hold (run_sampled(python_hold=True))",
              lambda s: run_sampled(plant, ctrl, x0, T_END, s, python_hold=True, **KW)),
             ("Python loop, C hold (run_sampled; simulate(integrator='python'))",
              lambda s: run_sampled(plant, ctrl, x0, T_END, s, **KW)),
             ("compiled flight (run_held_compiled; simulate's default)",
              lambda s: run_held_compiled(plant, ctrl, x0, T_END, s, **KW)))
    rows = []
    for name, aero in (("rotors", None), ("rotors, load drag and Dryden wind", wind)):
        s = SampleAndHold(100.0, aero=aero)
        hl.simulate(plant, law, x0, 0.1, sampling=s)  # the extensions built and loaded
        runs = [(loop, *median_time(lambda: fly(s), args.repeat)) for loop, fly in loops]
        ref_t, ref_run = runs[0][1], runs[0][2]
        for loop, t, run in runs:
            assert run[3] is hl.Status.COMPLETED, run[4]
            rows.append((name, loop, t, ref_t / t, float(np.abs(run[1] - ref_run[1]).max())))
    print(f"# Rotors in the compiled flight, {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
          f"Python {platform.python_version()}, numpy {np.__version__} (medians of {args.repeat}; shared, busy "
          "machine)\n")
    print(f"T = 7 saddle, {T_END:g} s at 100 Hz, hierarchical law, RotorQuadLoad (limits 1.5 x hover, tau 20 ms)\n")
    print("| plant | loop | wall s | speed-up | max state difference to the Python hold |")
    print("|---|---|---:|---:|---:|")
    for name, loop, t, ratio, diff in rows:
        print(f"| {name} | {loop} | {t:.3f} | {ratio:,.0f}x | {diff:.1e} |")
    print(f"\nload average during the run: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")


if __name__ == "__main__":
    main()
