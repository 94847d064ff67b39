"""The Python <-> C interface (hierlin.codegen.abi): the ctx layout and the status codes, read
back from the C that the extension compiles."""
import numpy as np
import pytest

import hierlin as hl
from hierlin.codegen.abi import MAX_LAYERS, MAX_STATE_CHECKS, KernelStatus, c_source, pack_ctx, unpack_ctx
from hierlin.references.c_form import ReferenceKind


def test_ctx_round_trip():
    checks = {"unit": [(0, 4), (13, 3)], "ortho": [(13, 16)], "tol": 1e-9}
    form = hl.Circle(5.0, 1.0, (1.0, 2.0), 3.0).c_form()
    P, F = np.arange(7.0), -np.arange(3.0)
    ctx = pack_ctx(form, checks, P, F, u_max=[10.0, np.inf, 2.0, 3.0])
    # [kind, n_rp, rp..., tol, n_unit, (start, len)*, n_ortho, (a, b)*, n_umax, umax...,
    #  offP, offF, P..., F...]
    n_rp = form[1].size
    assert ctx[0] == ReferenceKind.SINUSOIDS and ctx[1] == n_rp
    np.testing.assert_array_equal(ctx[2:2 + n_rp], form[1])
    # tol: not a bound: 1e-9 is the checks' tol value packed into ctx, compared for equality
    np.testing.assert_array_equal(ctx[2 + n_rp:2 + n_rp + 15],
                                  [1e-9, 2, 0, 4, 13, 3, 1, 13, 16, 4, 10.0, 1e300, 2.0, 3.0, 2 + n_rp + 16])
    back = unpack_ctx(ctx)
    np.testing.assert_array_equal(back["u_max"], [10.0, 1e300, 2.0, 3.0])
    assert back["kind"] == ReferenceKind.SINUSOIDS and back["unit"] == [(0, 4), (13, 3)]
    assert back["ortho"] == [(13, 16)] and back["tol"] == 1e-9  # tol: not a bound: the packed tol value, read back equal
    np.testing.assert_array_equal(back["rp"], form[1])
    np.testing.assert_array_equal(back["P"], P)
    np.testing.assert_array_equal(back["F"], F)
    none = unpack_ctx(pack_ctx(None, {"unit": [], "ortho": [], "tol": 0.0}, P, F))
    assert none["kind"] == ReferenceKind.JET_FROM_PYTHON and none["rp"].size == 0


def test_ctx_refusals():
    checks = {"unit": [(0, 2)] * (MAX_STATE_CHECKS + 1), "ortho": [], "tol": 0.1}
    with pytest.raises(hl.InvalidInputError, match="at most"):
        pack_ctx(None, checks, [], [1.0])
    with pytest.raises(hl.InvalidInputError, match="unknown reference kind"):
        pack_ctx((7, [1.0]), {}, [], [1.0])
    with pytest.raises(hl.InvalidInputError, match="finite"):
        pack_ctx((int(ReferenceKind.HOVER), [0.0, np.nan, 0.0, 0.0]), {}, [], [1.0])


CODES = [(0, KernelStatus.OK, None), (1, KernelStatus.SINGULAR_LAYER, 0), (2, KernelStatus.SINGULAR_LAYER, 1),
         (50, KernelStatus.DETERMINANT_MONITOR, 0), (51, KernelStatus.DETERMINANT_MONITOR, 1),
         (90, KernelStatus.STEP_COLLAPSED, None), (91, KernelStatus.BUFFER_FULL, None),
         (100, KernelStatus.NONFINITE_LAYER, 0), (102, KernelStatus.NONFINITE_LAYER, 2),
         (-1, KernelStatus.NONFINITE_STATE, None), (-2, KernelStatus.NO_REFERENCE, None),
         (-10, KernelStatus.UNIT_NORM, 0), (-11, KernelStatus.UNIT_NORM, 1),
         (-20, KernelStatus.ORTHOGONALITY, 0), (-21, KernelStatus.ORTHOGONALITY, 1)]


@pytest.mark.parametrize("code, member, index", CODES)
def test_status_decode_and_code(code, member, index):
    assert KernelStatus.decode(code) == (member, index)
    assert member.code(index) == code


def test_status_refusals():
    for bad in (94, 99, -3, -9, -30, 100 + MAX_LAYERS + 1):
        with pytest.raises(hl.InvalidInputError, match="not a status code"):
            KernelStatus.decode(bad)
    with pytest.raises(hl.InvalidInputError):
        KernelStatus.SINGULAR_LAYER.code()
    with pytest.raises(hl.InvalidInputError):
        KernelStatus.OK.code(1)


def test_c_side_has_every_code():
    src = c_source()
    for m in KernelStatus:
        assert f"#define HL_STATUS_{m.name} ({int(m)})" in src


def test_kernel_reports_the_documented_codes(model):
    """The compiled kernel's codes for the states check_state refuses (check = 1) and for a
    singular beta1, decoded."""
    c = hl.HierarchicalController(model, hl.Saddle(7.0), backend="compiled")
    x = hl.paper_initial_state()
    u, d = np.empty(4), np.empty(2)

    def status(state):
        return KernelStatus.decode(c.kernel_handle()[0].control(0.0, state, u, d, c.kernel_handle()[1], 1, None))

    assert status(x) == (KernelStatus.OK, None)
    bad = x.copy()
    bad[3] += 0.1
    assert status(bad) == (KernelStatus.UNIT_NORM, 0)
    bad = x.copy()
    bad[13:16] = [0.0, 0.6, 0.9]
    assert status(bad) == (KernelStatus.UNIT_NORM, 1)
    bad = x.copy()
    bad[16:19] = bad[13:16]
    assert status(bad) == (KernelStatus.ORTHOGONALITY, 0)
    bad = x.copy()
    bad[8] = np.inf
    assert status(bad) == (KernelStatus.NONFINITE_STATE, None)
    sing = x.copy()
    sing[13:16] = [1.0, 0.0, 0.0]
    sing[16:19] = 0.0
    assert status(sing) == (KernelStatus.SINGULAR_LAYER, 0)
    for short in (c.kernel_handle()[1][:5], c.kernel_handle()[1][:-1]):   # a header alone; one gain entry missing
        with pytest.raises(ValueError, match="valid context"):
            c.kernel_handle()[0].control(0.0, x, u, d, np.ascontiguousarray(short), 0, None)
