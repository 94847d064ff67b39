"""States at a singular condition that floating point does not make exactly singular are refused
on every path (Python, compiled one-state and batch, the simulation loops, the C99 export), each
under its own name: pitch 90 deg (R(3,3) = -2e-16: the law asked f = -9.95e15 N), zero thrust
(det beta2 = 5e-21: moments of 1e13-1e14 N m), and the two conditions the paper's list misses are
monitored and certified."""

import numpy as np
import pytest

import hierlin as hl
from hierlin.codegen.c_kernel import export_c99
from hierlin.quadload import singularity as S
from test_compiled import _call, _load_export
from tolerances import law_roundoff

MODEL = hl.QuadLoad()
P = MODEL.params


def pitch90():
    x = hl.hover_state([0, 0, 0])
    x[0:4] = [np.sqrt(0.5), 0, np.sqrt(0.5), 0]
    return x


def zero_thrust():
    """f = (m N1 / p3 + m_B l |p'|^2) / (p, R e3) = 0 with layer 1 regular: the cable swings
    (|p'| = 1 rad/s) and the load sits where v1 + g = m_B l |p'|^2 / m (hover reference at 0)."""
    x = hl.hover_state([0, 0, P.g - P.m_B * P.l / P.m_total])
    x[16:19] = [1.0, 0, 0]
    return x


CASES = {"pitch 90 deg": (pitch90, "yaw"), "zero thrust": (zero_thrust, "thrust")}


@pytest.fixture(scope="module", params=["python", "compiled"])
def ctrl(request):
    return hl.HierarchicalController(MODEL, hl.Hover(), backend=request.param)


@pytest.mark.parametrize("case", sorted(CASES))
def test_refused_by_name_on_every_call_path(ctrl, case):
    make, which = CASES[case]
    x = make()
    raw = ctrl.evaluate_unchecked(0.0, x)  # what the law computes there: no vehicle applies it
    # f = 0 at the zero-thrust state up to the law's rounding of terms of the hover thrust's size
    assert np.max(np.abs(raw.u)) > 1e12 or abs(raw.u[0]) < law_roundoff(P.m_total * P.g)
    for call in (lambda: ctrl(0.0, x), lambda: ctrl.control_unchecked(0.0, x),
                 lambda: ctrl.diagnostics(0.0, x), lambda: ctrl(0.0, np.stack([x, hl.hover_state([0, 0, 0])]))):
        with pytest.raises(hl.SingularStateError) as info:
            call()
        assert info.value.which == which, str(info.value)
    # a regular neighbour is accepted
    ctrl(0.0, hl.hover_state([0, 0, 0.1]))


@pytest.mark.parametrize("case", sorted(CASES))
def test_simulations_from_there_end_singular_at_once(ctrl, case):
    x = CASES[case][0]()
    loops = [{}, {"integrator": "compiled"} if ctrl.backend == "compiled" else {}, {"control_rate": 100.0}]
    try:
        import mujoco  # noqa: F401
        loops.append({"control_rate": 100.0, "plant": "mujoco"})
    except ImportError:
        pass
    for kw in loops:
        res = hl.fly(MODEL, ctrl, x, 1.0, **kw)
        # (at pitch 90 deg with the load hanging, (p, R e3) = -R(3,3) ~ 0 too: beta1 may name it)
        assert res.status in (hl.Status.SINGULAR_DECOUPLING, hl.Status.SINGULAR_BETA1), (kw, res.message)
        assert res.t_final == 0.0, (kw, res.message)
        assert np.all(np.isfinite(res.u))


def test_the_compiled_kernel_refuses_with_input_bound():
    """The kernel itself (no Python after it) refuses the inputs beyond the bound."""
    from hierlin.codegen.abi import KernelStatus

    c = hl.HierarchicalController(MODEL, hl.Hover(), backend="compiled")
    module, ctx = c.kernel_handle()
    for make, _ in CASES.values():
        u, d = np.full(4, 7.25), np.empty(2)
        rc = module.control(0.0, make(), u, d, ctx, 1, None)
        assert KernelStatus.decode(rc)[0] is KernelStatus.INPUT_BOUND
    # tol: the same 3-4 factors multiplied in another order: at most 4 roundings, 4 (eps/2) = 4.4e-16 relative
    np.testing.assert_allclose(c.input_bound, [1e4 * P.m_total * P.g] + [1e4 * P.m_total * P.g * P.l] * 3, rtol=1e-15)


def test_the_c99_export_refuses_them(tmp_path):
    c = hl.HierarchicalController(MODEL, hl.Hover(), backend="compiled")
    export_c99(c, tmp_path)
    control, checked = _load_export(tmp_path)
    for make, _ in CASES.values():
        for f in (control, checked):
            rc, u, _ = _call(f, 0.0, make())
            assert rc == 93 and np.all(u == 7.25), rc  # INPUT_BOUND, u untouched
    rc, u, _ = _call(control, 0.0, hl.hover_state([0, 0, 0.1]))
    want = c(0.0, hl.hover_state([0, 0, 0.1]))
    assert rc == 0 and np.allclose(u, want, rtol=0, atol=law_roundoff(want))  # the law's C built two ways
    assert "INPUT_BOUND 93" in (tmp_path / "hierlin.h").read_text()


def test_six_conditions_named_and_certified():
    assert S.CONDITIONS == ("N1", "p3", "R33", "pRe3", "thrust", "yaw")
    c = S.physical_conditions(np.stack([hl.hover_state([0, 0, 0]), pitch90(), zero_thrust()]),
                              [P.g, P.g, P.m_B * P.l / P.m_total], P)
    # tol: hover: (m g / p3) / (p, R e3) with p3 = (p, R e3) = -1 exactly, over the same product m g: exact
    np.testing.assert_allclose(c["thrust"][0], 1.0, rtol=1e-15)  # hover: f = m g
    # tol: pitch 90: R11 = 1 - 2 (q2^2 + q3^2), q2 = sqrt(0.5) rounded: within 3 ulp of 1, 3 eps = 6.7e-16
    np.testing.assert_allclose(c["yaw"], [1.0, 0.0, 1.0], atol=1e-15)
    # tol: m (m_B l / m) - m_B l |p'|^2 (|p'| = 1 exactly): 2 roundings of 0.2, over m g = 2.94: 1.5e-17
    assert abs(c["thrust"][2]) < 1e-15  # the swinging load at zero thrust
    # the certificate reports the new margins
    cert = hl.certify(hl.Saddle(7.0), x0=None)
    for key in ("min_thrust", "min_yaw"):
        assert key in cert.reference and cert.reference[key] > 0
    # the thrust condition from the state equals the law's thrust on the closed loop
    ctrl = hl.HierarchicalController(MODEL, hl.Saddle(7.0))
    res = hl.simulate(MODEL, ctrl, hl.paper_initial_state(), 3.0)
    N1 = res.xi[0] @ ctrl.gains[0] + P.g + hl.Saddle(7.0).derivatives(res.t, 2)[:, 2, 2]
    f_state = S.physical_conditions(res.x, N1, P)["thrust"] * P.m_total * P.g
    # the same real expressions as the law's (NumPy here, the law's kernel there): the law's rounding
    np.testing.assert_allclose(f_state, res.u[:, 0], rtol=0, atol=law_roundoff(res.u[:, 0]))
