"""Monte Carlo scaling: the same sampled-data flights on every executor, with 1 and 2 workers.

    python benchmarks/scaling.py [--n 256] [--t-end 21] [--rate 100]

Prints a table: executor, workers (processes; Dask: LocalCluster processes of one thread), wall
time, flight-seconds per wall-second, and the speed-up over the same executor with one worker,
measured in the same run. Every executor returns the same rows (checked here too). Dask needs
the optional extra (pip install 'hierlin[dask]'); without it those rows are skipped.
"""

from __future__ import annotations

import argparse
import os
import platform
import time

from hierlin.studies.montecarlo import MonteCarloSpec, monte_carlo


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=256, help="flights (default 256)")
    ap.add_argument("--t-end", type=float, default=21.0, help="flight length in s (default 21)")
    ap.add_argument("--rate", type=float, default=100.0, help="control rate in Hz (default 100)")
    args = ap.parse_args()
    spec = MonteCarloSpec(controller="sampled-data", t_end=args.t_end, rate=args.rate, settle=args.t_end / 2,
                          noise_position=0.001, force=0.001, m_L=0.2)
    monte_carlo(spec, 2, seed=1, executor="serial")  # build / load the kernel once (not timed)
    flight_s = args.n * args.t_end
    rows, ref = [], None

    def timed(label, n_workers, **kw):
        nonlocal ref
        t0 = time.perf_counter()
        out = monte_carlo(spec, args.n, seed=1, **kw)
        wall = time.perf_counter() - t0
        if ref is None:
            ref = out
        assert out == ref, f"{label} gave other rows"
        rows.append((label, n_workers, wall))

    timed("serial (in-process batch, OpenMP threads)", os.cpu_count(), executor="serial")
    for w in (1, 2):
        timed("local (process pool, a chunk a task)", w, executor="local", workers=w)
    try:
        import distributed
    except ImportError:
        distributed = None
    if distributed is not None:
        for w in (1, 2):
            with distributed.LocalCluster(n_workers=w, threads_per_worker=1, processes=True,
                                          dashboard_address=None) as cluster, distributed.Client(cluster) as client:
                monte_carlo(spec, 2, seed=1, executor="dask", scheduler=client)  # the workers load the kernel
                timed("dask LocalCluster (a chunk a task)", w, executor="dask", scheduler=client)
    print(f"\n{args.n} sampled-data flights of {args.t_end:g} s at {args.rate:g} Hz, each with its own mismatch, "
          f"noise and forces; {platform.processor() or platform.machine()}, {os.cpu_count()} cores\n")
    print("| executor | workers | wall (s) | flight-s per wall-s | vs 1 worker |")
    print("|---|---|---|---|---|")
    one = {}
    for label, w, wall in rows:
        one.setdefault(label, wall if w == 1 else None)
        base = one.get(label)
        ratio = f"{base / wall:.2f}x" if base else "—"
        print(f"| {label} | {w} | {wall:.2f} | {flight_s / wall:.0f} | {ratio} |")


if __name__ == "__main__":
    main()
