"""The stateful laws behave as they did when ``tests/data/laws_fixture.npz`` was recorded
(``tests/data/record_laws.py``, from main before the sampled-data refactor of issue 25): each
law stepped by itself on a recorded measurement history gives the recorded inputs, and each
whole closed-loop flight (the sample-and-hold loop with noise, delay and limits) the recorded
states, inputs and status.

Bounds. The recording machine's and this machine's arithmetic differ by rounding only (the same
operations; NumPy's SIMD paths and the kernels' -march differ). One step of a law rounds its
input like one evaluation of the law (``law_roundoff``); its own state (integrals, estimates,
filters, the delay's ring) carries the roundings of earlier steps, which a stable filter adds
like independent ones: sqrt(k) after k steps (tests/tolerances.py, module docstring), times
LAW_CONDITION for the state's rounding amplified by the law into the input. A whole flight is
two closed-loop runs that differ by rounding (``run_roundoff``), the inputs the law's
sensitivity times the states' bound plus the law's own rounding.
"""
from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest

import hierlin as hl
from tolerances import LAW_CONDITION, law_roundoff, run_roundoff

DATA = Path(__file__).with_name("data")
sys.path.insert(0, str(DATA))
import record_laws  # noqa: E402  (the recorder's own configurations, so the replay cannot drift from it)

FIXTURE = np.load(DATA / "laws_fixture.npz")


class _Laws(dict):
    """One law per configuration, built the first time a test of the module asks for it (each use
    resets it): a worker of the parallel suite builds only the laws its tests read."""

    def __missing__(self, name):
        self[name] = record_laws.build(name)
        return self[name]


@pytest.fixture(scope="module")
def laws():
    return _Laws()


@pytest.mark.parametrize("name", sorted(record_laws.CONFIGS))
def test_each_step_gives_the_recorded_input(name, laws):
    t, Y, U0 = (FIXTURE[f"{name}/step_{k}"] for k in ("t", "y", "u"))
    law = laws[name]
    law.reset()
    for k, (tk, yk, u0) in enumerate(zip(t, Y, U0)):
        u = np.asarray(law.control_unchecked(tk, yk), dtype=float)
        bound = LAW_CONDITION * math.sqrt(k + 1) * law_roundoff(u0)
        assert np.abs(u - u0).max() <= bound, (name, k, tk, u, u0)


@pytest.mark.parametrize("name", sorted(record_laws.CONFIGS))
def test_the_whole_flight_is_the_recorded_one(name, laws):
    res = record_laws.flight(name, laws[name])
    T0, X0, U0 = (FIXTURE[f"{name}/flight_{k}"] for k in ("T", "X", "U"))
    assert res.status.name == str(FIXTURE[f"{name}/flight_status"])
    np.testing.assert_array_equal(res.t, T0)
    bound_x = run_roundoff(res)
    assert np.abs(res.x - X0).max() <= bound_x
    assert np.abs(res.u - U0).max() <= LAW_CONDITION * bound_x + law_roundoff(U0)


def test_the_fixture_covers_the_estimate_the_delay_and_the_limits():
    """The configurations recorded are the ones the refactor must keep: both stateful laws, with
    the estimate, with a measurement delay and with actuator limits."""
    kinds = {c[0] for c in record_laws.CONFIGS.values()}
    assert kinds == {"robust", "supervised"}
    assert any(c[1].get("observer_bandwidth") for c in record_laws.CONFIGS.values())
    assert any(c[2] > 0 for c in record_laws.CONFIGS.values())
    assert any(c[3] is not None for c in record_laws.CONFIGS.values())
    for name in record_laws.CONFIGS:
        assert len(FIXTURE[f"{name}/step_t"]) >= 90
