"""Speed of the compiled sample-and-hold flight (hierlin.sim.flight, hierlin.sim.batch) against
the Python loop (hierlin.sim.sampled.run_sampled), measured in the same run (medians).

    python benchmarks/flight.py            # a Markdown table (about a minute)
    python benchmarks/flight.py --flights 2000

Every row flies the paper's Saddle (T = 7 s) at 100 Hz from eq. (18) with measurement noise,
actuator limits and a 20 % heavier load than the controller's model; the batch adds per-flight
load masses (+-20 %), noise seeds and forces (constant, gust, seeded random; of about 1 mN:
from eq. (18) forces of 3 mN, 0.3 % of the load's weight, end 9 of 40 flights). The batch is
measured on a smaller N and its rate extrapolated to 10,000 flights of 21 s (said in the
table). Benchmarks are not tests: the tests check correctness only.
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import numpy as np

import hierlin as hl
from hierlin.control.baselines import SampledDataController
from hierlin.quadload.params import QuadLoadParams
from hierlin.sim import batch
from hierlin.sim.batch import simulate_batch
from hierlin.sim.conditions import ActuatorLimits, Disturbance, MeasurementNoise, SampleAndHold
from hierlin.sim.flight import run_held_compiled
from hierlin.sim.sampled import run_sampled

KW = dict(norm_tol=1e-6, singular_margin=1e-6)
NOISE = MeasurementNoise(position=1e-3, velocity=1e-3, attitude=1e-4, rate=1e-3, cable=1e-4, cable_rate=1e-3, seed=3)
LIMITS = ActuatorLimits(f_max=6.0, M_max=(0.05, 0.05, 0.05))
SAMPLING = SampleAndHold(100.0, limits=LIMITS, noise=NOISE)


def rate(fn, sim_s, repeat):
    """Median simulated seconds per wall second of ``fn`` over ``repeat`` calls (and its last result)."""
    times, out = [], None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return sim_s / float(np.median(times)), out


def batch_inputs(n, seed=0):
    rng = np.random.default_rng(seed)
    params = [QuadLoadParams(m_L=0.1 * (1 + 0.2 * rng.uniform(-1, 1))) for _ in range(n)]
    conds = [SampleAndHold(100.0, limits=LIMITS, noise=NOISE,
                           disturbance=Disturbance(load=tuple(1e-3 * rng.normal(size=3)),
                                                   gust_load=tuple(2e-3 * rng.normal(size=3)), gust_start=5.0,
                                                   gust_duration=2.0, random_load=1e-3, random_hold=0.5))
             for _ in range(n)]
    return params, conds


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--flights", type=int, default=400, help="flights of the measured batch (default 400)")
    ap.add_argument("--repeat", type=int, default=5, help="repeats of each timing (medians)")
    args = ap.parse_args()
    model = hl.QuadLoad()
    ctrl = hl.HierarchicalController(model, hl.Saddle(7.0), backend="compiled")
    sd = SampledDataController(ctrl, 100.0)
    plant = hl.QuadLoad(QuadLoadParams(m_L=0.12))
    x0 = hl.paper_initial_state()
    rows = []
    for name, c, t_py, t_c in (("hierarchical law", ctrl, 3.0, 210.0), ("SampledDataController", sd, 3.0, 63.0)):
        py, a = rate(lambda: run_sampled(plant, c, x0, t_py, SAMPLING, **KW), t_py, 3)
        cc, b = rate(lambda: run_held_compiled(plant, c, x0, t_c, SAMPLING, **KW), t_c, args.repeat)
        assert a[3] is b[3] is hl.Status.COMPLETED, (a[4], b[4])
        rows.append((f"{name}, Python loop (run_sampled), {t_py:g} s", py, 1.0, ""))
        rows.append((f"{name}, compiled flight (run_held_compiled), {t_c:g} s", cc, cc / py, ""))
    n = args.flights
    params, conds = batch_inputs(n)
    X0 = np.tile(x0, (n, 1))
    seeds = np.arange(n)
    time.sleep(1.0)  # OpenBLAS threads spinning after the LQR designs would halve the batch (benchmarks/run.py)
    for name, c in (("hierarchical law", ctrl), ("SampledDataController", sd)):
        br, res = rate(lambda: simulate_batch(c, X0, 21.0, conds, params=params, noise_seeds=seeds,
                                              disturbance_seeds=seeds + 10_000), n * 21.0, args.repeat)
        py = rows[0][1] if c is ctrl else rows[2][1]
        done = int(np.sum(res.completed))
        rows.append((f"{name}, simulate_batch, {n} flights of 21 s ({done} completed); 10,000 flights: "
                     f"{10_000 * 21.0 / br:.0f} s", br, br / py, ""))
    print(f"# Compiled flight, {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
          f"Python {platform.python_version()}, numpy {np.__version__} (medians; shared, busy machine)\n")
    print("| path | sim-s per wall-s | vs Python loop |")
    print("|---|---:|---:|")
    for name, r, ratio, _ in rows:
        print(f"| {name} | {r:,.0f} | {ratio:,.0f}x |")
    # where a batch's time goes: the C loop (fly_batch, in the batch's worker thread, timed by
    # wrapping the module's call of it) against the wall time of the whole batch
    for name, c in (("hierarchical law", ctrl), ("SampledDataController", sd)):
        spent = []
        inner = batch._run_chunk

        def timed(chunk, threads):
            t0 = time.perf_counter()
            inner(chunk, threads)
            spent.append(time.perf_counter() - t0)

        batch._run_chunk = timed
        try:
            t0 = time.perf_counter()
            simulate_batch(c, X0, 21.0, conds, params=params, noise_seeds=seeds, disturbance_seeds=seeds + 10_000)
            total = time.perf_counter() - t0
        finally:
            batch._run_chunk = inner
        print(f"\n{name} batch of {n}: {total:.2f} s wall, the C loop (fly_batch) {sum(spent):.2f} s of it "
              f"({100 * sum(spent) / total:.0f} %; Python packs and finishes the chunks beside it)")
    print(f"\nload average during the run: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")


if __name__ == "__main__":
    main()
