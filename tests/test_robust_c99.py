"""The C99 export of the robust law (hierlin.codegen.robust_c.export_robust_c99) against
RobustController.control_unchecked of the law built with backend="python" (the default flies
this very C: tests/test_robust_compiled.py).

The C is compiled with the system compiler into a shared library (the export plus a
two-line harness that reports the struct's size) and stepped, through ctypes, with the very
measurements the Python law got in a sample-and-hold flight: the T = 7 saddle from eq. (18) at
100 Hz, a plant with a 30 % heavier load than the model (the integral and the estimate work),
seeded measurement noise (the filter works) and two periods of measurement delay (the
prediction through it works).

Tolerance. The C performs the Python law's operations in its order where the law writes them
out (the filter, the estimate's recursions, the integrals, the RK4 hold: the plant is the
quad-load's traced C, bit for bit the Python model) and differs by rounding where NumPy and
LAPACK choose their own order (the dot products of the shifts, the Simpson sum, the triangular
solve of the defects) and in the reference jet (the C form's sinusoids, <= 1e-13 of the column's
scale: tests/test_reference_c.py). These differences are fed back through the law's state (the
estimate divides the chain differences by up to T^5, the corrections' rates by H per level), so
the assertion leaves them room to grow over the flight: 1e-9 of |u| at every instant (measured:
at most 3e-14 over the 700 instants of every option set below).
"""
import ctypes
import math
import os
import shutil
import subprocess

import numpy as np
import pytest

import hierlin as hl
from tolerances import robust_step_roundoff
from hierlin.codegen.build import compiler
from hierlin.codegen.c_kernel import export_c99
from hierlin.codegen.robust_c import NOT_INCREASING, export_robust_c99
from hierlin.errors import InvalidInputError
from hierlin.sim.conditions import ActuatorLimits, MeasurementNoise
from conftest import run_cli, tilted

pytestmark = pytest.mark.skipif(compiler() is None, reason="needs a C compiler (the robust law's kernel too)")

STRICT = ["-std=c99", "-pedantic", "-Wall", "-Wextra", "-Werror"]
_DP = ctypes.POINTER(ctypes.c_double)
MODEL = hl.QuadLoad()
SADDLE = hl.Saddle(period=7.0)
HEAVY = hl.QuadLoad(hl.QuadLoadParams(m_L=0.13))
NOISE = MeasurementNoise(position=5e-4, attitude=2e-4, seed=3)
#: The exported C99 law against the Python law, relative to the input's size: the longest run here
#: (15 s at 200 Hz) in tolerances.robust_step_roundoff (the export performs the compiled step's
#: operations; it evaluates the kernel's C, the Python law the kernel's extension).
RTOL = robust_step_roundoff(3000)

HARNESS = """#include <stddef.h>
#include "{name}.h"
size_t {name}_state_size(void) {{ return sizeof(struct {name}_robust_state); }}
"""

#: option sets that take every branch of the C (each flag on and off)
OPTIONS = {
    "estimate+delay": dict(observer_bandwidth=20.0, delay=0.02),
    "default": dict(),
    "raw, no average": dict(average=False, measurement_filter=None, delay=0.01),
    "limits, ESO, no integral": dict(observer_bandwidth=20.0, correct=False, integral=False,
                                     limits=ActuatorLimits(f_max=4.0, M_max=(0.05, 0.05, 0.02))),
    "window 3, raw rates": dict(observer_bandwidth=20.0, observer_window=3, correction_bandwidth=math.inf,
                                gains="paper", substeps=6),
}


#: The compiled exports of this module, by (compiler, name, the export's .c and .h text): a test
#: whose law exports the very text an earlier one compiled steps that library (with a state of
#: its own: the law's state is the caller's struct, so nothing is shared but the code).
_LIBS: dict = {}


class CLaw:
    """The exported law, compiled and loaded: ``reset()``, ``step(t, x) -> (rc, u)``; each
    instance has its own state struct."""

    def __init__(self, folder, name="hierlin", cc=None):
        cc = cc or compiler()
        (folder / "harness.c").write_text(HARNESS.format(name=name))
        key = (cc, name, (folder / f"{name}.c").read_text(), (folder / f"{name}.h").read_text())
        if key not in _LIBS:
            so = folder / f"lib{name}_{os.path.basename(cc)}.so"
            out = subprocess.run([cc, *STRICT, "-O2", "-fPIC", "-shared", str(folder / f"{name}.c"),
                                  str(folder / "harness.c"), f"-I{folder}", "-o", str(so), "-lm"],
                                 capture_output=True, text=True)
            assert out.returncode == 0 and out.stderr == "", out.stderr
            _LIBS[key] = ctypes.CDLL(str(so))
        self.lib = _LIBS[key]
        size = getattr(self.lib, f"{name}_state_size")
        size.restype = ctypes.c_size_t
        self.state = ctypes.create_string_buffer(size())
        self._reset = getattr(self.lib, f"{name}_robust_reset")
        self._reset.argtypes = [ctypes.c_void_p]
        self._step = getattr(self.lib, f"{name}_robust_step")
        self._step.restype = ctypes.c_int
        self._step.argtypes = [ctypes.c_void_p, ctypes.c_double, _DP, _DP]
        self.reset()

    def reset(self):
        self._reset(self.state)

    def step(self, t, x):
        x = np.ascontiguousarray(x, dtype=float)
        u = np.full(4, 7.25)
        rc = self._step(self.state, float(t), x.ctypes.data_as(_DP), u.ctypes.data_as(_DP))
        return rc, u


def _recorded_flight(law, t_end=7.0, **kw):
    """The Python law's flight on the heavy plant with noise: (the (t, measured x, u) of each
    control instant, the result); the law is left as it is after the flight."""
    rec = []
    plain = law.control_unchecked

    def recording(t, x):
        u = plain(t, x)
        rec.append((t, np.array(x, dtype=float), np.array(u, dtype=float)))
        return u

    law.control_unchecked = recording
    try:
        res = hl.fly(HEAVY, law, hl.paper_initial_state(), t_end, control_rate=law.rate,
                          delay=law.design.delay_periods / law.rate, noise=NOISE, limits=law.limits, **kw)
    finally:
        del law.control_unchecked
    return rec, res


class _Flights(dict):
    """(law, record, result) per option set, flown the first time a test asks for it: a worker
    of the parallel suite flies only the sets its tests read."""

    def __missing__(self, key):
        law = hl.robust_controller(MODEL, SADDLE, 100.0, backend="python", **OPTIONS[key])
        rec, res = _recorded_flight(law)
        self[key] = (law, rec, res)
        return self[key]


@pytest.fixture(scope="module")
def flights():
    return _Flights()


@pytest.mark.parametrize("key", list(OPTIONS))
def test_c_law_is_the_python_law_along_a_flight(flights, tmp_path, key):
    """The same u at every one of the 700 instants (1e-9 of |u|, module docstring), the same
    state at the end (integrals, modes, estimates, corrections), on a flight that exercises
    the option set (it completes; the integral and, where on, the estimate are not zero)."""
    law, rec, res = flights[key]
    assert res.ok, res.status
    assert len(rec) == 700
    export_robust_c99(law, tmp_path)
    c = CLaw(tmp_path)
    worst = 0.0
    for t, x, u in rec:
        rc, uc = c.step(t, x)
        assert rc == 0, (t, rc)
        worst = max(worst, np.linalg.norm(uc - u) / np.linalg.norm(u))
    assert worst <= RTOL, worst
    st = law.state
    if law.design.integral:
        assert np.any(np.abs(st["z"]) > 1e-4)
    if law.design.observer_bandwidth is not None:
        assert np.any(np.abs(st["d_hat"]) > 1e-2)
    # the struct's fields at its start (header order): z, integrating, d_hat, c_hat
    buf = bytes(c.state)
    z = np.frombuffer(buf, dtype=np.float64, count=4)
    on = np.frombuffer(buf, dtype=np.intc, count=4, offset=32)
    off = 32 + 4 * np.dtype(np.intc).itemsize
    off += (-off) % 8
    d_hat = np.frombuffer(buf, dtype=np.float64, count=4, offset=off)
    c_hat = np.frombuffer(buf, dtype=np.float64, count=16, offset=off + 32)
    np.testing.assert_array_equal(on.astype(bool), st["integrating"])
    for got, want in ((z, st["z"]), (d_hat, st["d_hat"]), (c_hat, st["c_hat"])):
        np.testing.assert_allclose(got, want, rtol=0, atol=RTOL * max(1.0, np.abs(want).max()))


def test_reset_repeats_the_run(flights, tmp_path):
    """reset() forgets the run: the second pass gives the first's u bit for bit."""
    law, rec, _ = flights["estimate+delay"]
    export_robust_c99(law, tmp_path)
    c = CLaw(tmp_path)
    first = [c.step(t, x)[1] for t, x, _ in rec[:120]]
    c.reset()
    second = [c.step(t, x)[1] for t, x, _ in rec[:120]]
    np.testing.assert_array_equal(np.array(first), np.array(second))


@pytest.mark.parametrize("cc_name", ["gcc", "clang"])
@pytest.mark.parametrize("key", ["estimate+delay", "raw, no average", "limits, ESO, no integral"])
def test_c99_clean_with_gcc_and_clang(tmp_path, cc_name, key):
    """Strict C99 (-pedantic -Wall -Wextra -Werror, nothing on stderr) for option sets that
    switch every conditional part of the step on and off."""
    cc = shutil.which(cc_name)
    if cc is None:
        if cc_name == "clang" and os.environ.get("HIERLIN_REQUIRE_CLANG") != "1":
            pytest.skip("clang is not installed (set HIERLIN_REQUIRE_CLANG=1 to make this a failure)")
        pytest.fail(f"{cc_name} is not installed")
    # backend="python": the export is the design's, the same text on every backend (the compiled step
    # of these designs is built and tested in tests/test_robust_compiled.py)
    law = hl.robust_controller(MODEL, SADDLE, 100.0, backend="python", **OPTIONS[key])
    export_robust_c99(law, tmp_path, name="robust_law")
    out = subprocess.run([cc, *STRICT, "-c", str(tmp_path / "robust_law.c"), "-o", str(tmp_path / "robust_law.o")],
                         capture_output=True, text=True)
    assert out.returncode == 0 and out.stderr == "", out.stderr
    header = (tmp_path / "robust_law.h").read_text()
    for text in ("struct robust_law_robust_state {", "void robust_law_robust_reset(struct robust_law_robust_state *s);",
                 "int robust_law_robust_step(struct robust_law_robust_state *s, double t, const double x[19], double u[4]);",
                 "#define ROBUST_LAW_NOT_INCREASING (-3)", "#define ROBUST_LAW_BAD_INPUT (-1)"):
        assert text in header, text
    source = (tmp_path / "robust_law.c").read_text()
    assert "#include <math.h>" in source and "malloc" not in source
    assert [ln for ln in source.splitlines() if ln.startswith("#include")] == ["#include <math.h>",
                                                                               '#include "robust_law.h"']


@pytest.mark.parametrize("what, x, code", [
    ("beta1 = 0 (cable in the rotor plane)", tilted([1.0, 0, 0, 0], [1.0, 0, 0]), 1),
    ("R33 = 0 (drone on its side)", tilted([0.5, 0.5, 0.5, 0.5], [0.3, 0.0, -1.0]), 101),
])
def test_singular_start_same_status(tmp_path, what, x, code):
    """At a singular start the Python law refuses (SingularStateError) and the C returns the
    kernel's code for it, the static export's (layer 1 singular: 1; a layer-2 denominator: 101),
    u untouched."""
    law = hl.robust_controller(MODEL, SADDLE, 100.0, observer_bandwidth=20.0, backend="python")
    law.reset()
    with pytest.raises(hl.SingularStateError):
        law.control_unchecked(0.0, x)
    export_robust_c99(law, tmp_path)
    rc, u = CLaw(tmp_path).step(0.0, x)
    assert rc == code, (what, rc)
    assert np.all(u == 7.25)


def test_bad_input_and_time_order_leave_the_state_alone(flights, tmp_path):
    """NaN in t or x: -1; an instant not after the last: -3 (the Python law raises
    InvalidInputError); neither changes the state (the run goes on as if they had not been
    called) and neither writes u."""
    law, rec, _ = flights["estimate+delay"]
    export_robust_c99(law, tmp_path)
    c = CLaw(tmp_path)
    for t, x, _ in rec[:50]:
        c.step(t, x)
    t50, x50, u50 = rec[50]
    bad = x50.copy()
    bad[8] = np.nan
    for t, x, want in ((t50, bad, -1), (np.nan, x50, -1), (rec[49][0], x50, NOT_INCREASING),
                       (rec[10][0], x50, NOT_INCREASING)):
        before = bytes(c.state)
        rc, u = c.step(t, x)
        assert rc == want and np.all(u == 7.25)
        assert bytes(c.state) == before
    rc, u = c.step(t50, x50)
    assert rc == 0 and np.linalg.norm(u - u50) <= RTOL * np.linalg.norm(u50)
    fresh = hl.robust_controller(MODEL, SADDLE, 100.0, observer_bandwidth=20.0, delay=0.02, backend="python")
    fresh.reset()
    fresh.control_unchecked(0.0, rec[0][1])
    with pytest.raises(InvalidInputError, match="increasing"):
        fresh.control_unchecked(0.0, rec[0][1])


def test_gap_restarts_the_history_as_python_does(tmp_path):
    """An instant two periods after the last (a loop that skipped one) restarts the filter,
    the estimate's window and the delay's history in both."""
    law = hl.robust_controller(MODEL, SADDLE, 100.0, observer_bandwidth=20.0, delay=0.02, backend="python")
    rec, _ = _recorded_flight(law, t_end=1.0)
    export_robust_c99(law, tmp_path)
    c = CLaw(tmp_path)
    law.reset()
    for k, (t, x, _) in enumerate(rec):
        if k == 40:
            continue
        u = law.control_unchecked(t, x)
        rc, uc = c.step(t, x)
        assert rc == 0
        assert np.linalg.norm(uc - u) <= RTOL * np.linalg.norm(u), t
    assert law._gaps == 1


def test_export_refuses_what_it_cannot_write(tmp_path):
    law = hl.robust_controller(MODEL, SADDLE, 100.0)
    with pytest.raises(InvalidInputError, match="RobustController"):
        export_robust_c99(hl.HierarchicalController(MODEL, SADDLE), tmp_path)
    with pytest.raises(InvalidInputError, match="C identifier"):
        export_robust_c99(law, tmp_path, name="../evil")
    assert not list(tmp_path.iterdir())
    with pytest.raises(InvalidInputError, match="export_robust_c99"):
        export_c99(law, tmp_path)  # the static export names the one that writes the robust law


def test_cli_codegen_writes_the_robust_law_of_a_scenario(tmp_path):
    """`hierlin codegen FILE.toml` with [controller] kind = "robust" writes the law the file
    flies (its rate and options), which compiles strictly and steps as the Python law."""
    scenario = tmp_path / "robust.toml"
    scenario.write_text('[reference]\nkind = "saddle"\nperiod = 7.0\n\n[controller]\nkind = "robust"\n'
                        'observer_bandwidth = 20.0\n\n[plant]\ncontrol_rate = 50.0\n\n[run]\nt_end = 7.0\n')
    out = tmp_path / "c"
    proc = run_cli("codegen", scenario, "--out", out, "--quiet")
    assert proc.returncode == 0, proc.stderr
    assert "hierlin_robust_step" in proc.stdout and "at 50 Hz" in proc.stdout
    assert "observer_bandwidth 20.0" in (out / "hierlin.h").read_text()
    c = CLaw(out)
    law = hl.robust_controller(MODEL, SADDLE, 50.0, observer_bandwidth=20.0, backend="python")
    law.reset()
    x = hl.paper_initial_state()
    for k in range(5):
        t = k / 50.0
        u = law.control_unchecked(t, x)
        rc, uc = c.step(t, x)
        assert rc == 0 and np.linalg.norm(uc - u) <= RTOL * np.linalg.norm(u)
