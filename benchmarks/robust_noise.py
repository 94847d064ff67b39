"""How much measurement noise reaches the robust law's disturbance estimate (docs/robust.md, the
table under "A disturbance estimate"): the standard deviation of d^ (the estimate of each chain's
input, m/s^6 for x and y) over 3 s of the T = 7 saddle from eq. (18) at 100 Hz, with 2 mm of
position noise or 1e-3 of quaternion noise (seed 3), for the estimate's configurations (the
estimate at 20 rad/s).

    python benchmarks/robust_noise.py      # a Markdown table (about 10 s)
"""

from __future__ import annotations

import math
import platform

import numpy as np

import hierlin as hl
from hierlin.sim.conditions import MeasurementNoise

CONFIGS = {
    "raw differences, raw measurement": {"measurement_filter": None, "correction_bandwidth": math.inf},
    "+ the corrections' rates filtered (50 rad/s)": {"measurement_filter": None, "correction_bandwidth": 50.0},
    "+ the measurement filtered (5 rad/s)": {"correction_bandwidth": 50.0},
    "the corrections' rates at 20 rad/s, raw measurement": {"measurement_filter": None},
    "+ the measurement filtered (5 rad/s): the default": {},
}


class _Recorder:
    """The law, recording its d^ after each control instant."""

    def __init__(self, law):
        self.law, self.d = law, []

    def reset(self):
        self.law.reset()
        self.d.clear()

    def control_unchecked(self, t, x):
        u = self.law.control_unchecked(t, x)
        self.d.append(self.law.state["d_hat"])
        return u

    def __getattr__(self, name):
        return getattr(self.law, name)


def d_hat_std(options, noise):
    model, ref = hl.QuadLoad(), hl.Saddle(7.0)
    rec = _Recorder(hl.robust_controller(model, ref, 100.0, observer_bandwidth=20.0, **options))
    res = hl.fly(model, rec, hl.paper_initial_state(), 3.0, control_rate=100, noise=noise)
    assert res.ok, res.message
    return np.std(np.array(rec.d), axis=0)


def main():
    print(f"machine: {platform.machine()}, Python {platform.python_version()}, hierlin {hl.__version__}\n")
    print("| configuration | 2 mm position noise: d^ (x, y) | 1e-3 quaternion noise: d^ (x, y) |")
    print("|---|---|---|")
    for name, opts in CONFIGS.items():
        a = d_hat_std(opts, MeasurementNoise(position=0.002, seed=3))
        b = d_hat_std(opts, MeasurementNoise(attitude=0.001, seed=3))
        print(f"| {name} | {a[1]:.3g}, {a[2]:.3g} | {b[1]:.3g}, {b[2]:.3g} |")


if __name__ == "__main__":
    main()
