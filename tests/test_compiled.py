"""The compiled backend: same numbers as the generated Python, the on-disk cache, the C99
export and the compiled closed loop."""
import ctypes
import json
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

import hierlin as hl
from hierlin.quadload.analytic import analytic_solution
from hierlin.codegen.build import cache_dir, compiler
from conftest import random_states


@pytest.fixture(scope="module")
def pair(model):
    ref = hl.Saddle(7.0)
    return (hl.HierarchicalController(model, ref, backend="compiled"),
            hl.HierarchicalController(model, ref, backend="python"))


def states_near_trajectory(ctrl, n, seed):
    """Analytic closed-loop states from eq. (18), perturbed and put back on the manifold."""
    rng = np.random.default_rng(seed)
    t = rng.uniform(0, 14, n)
    x = analytic_solution(ctrl, hl.paper_initial_state(), np.sort(t)).x
    x = x + 0.05 * rng.normal(size=x.shape)
    x[:, 0:4] /= np.linalg.norm(x[:, 0:4], axis=1, keepdims=True)
    x[:, 13:16] /= np.linalg.norm(x[:, 13:16], axis=1, keepdims=True)
    p, w = x[:, 13:16], x[:, 16:19]
    x[:, 16:19] = w - np.sum(w * p, axis=1, keepdims=True) * p
    return np.sort(t), x


def test_backend_is_compiled(pair):
    assert pair[0].backend == "compiled" and pair[1].backend == "python"


def test_compiled_equals_symbolic_path(pair):
    """1e-12 relative (in the norm of u) at 1000 states near the trajectory."""
    c, p = pair
    t, X = states_near_trajectory(p, 1000, 21)
    Up = np.array([p(ti, xi) for ti, xi in zip(t, X)])
    Uc = np.array([c(ti, xi) for ti, xi in zip(t, X)])
    Ub = c(t, X)
    scale = np.linalg.norm(Up, axis=1)
    assert np.max(np.linalg.norm(Uc - Up, axis=1) / scale) <= 1e-12
    assert np.max(np.linalg.norm(Ub - Up, axis=1) / scale) <= 1e-12
    np.testing.assert_array_equal(Ub, Uc)  # batched equals looped, bit for bit
    u_fast = np.array([c.control_unchecked(float(ti), xi) for ti, xi in zip(t, X)])
    np.testing.assert_array_equal(u_fast, Uc)


def test_compiled_validation_and_singularity(pair):
    c, _ = pair
    x = hl.paper_initial_state()
    bad = x.copy()
    bad[0] = 1.01
    with pytest.raises(hl.InvalidInputError, match="unit norm"):
        c(0.0, bad)
    with pytest.raises(hl.InvalidInputError, match="unit norm"):
        c(0.0, np.stack([x, bad]))
    nan = x.copy()
    nan[8] = np.nan
    with pytest.raises(hl.InvalidInputError, match="NaN"):
        c(0.0, nan)
    sing = x.copy()
    sing[13:16] = [1.0, 0.0, 0.0]
    with pytest.raises(hl.SingularStateError):
        c(0.0, sing)
    with pytest.raises(hl.SingularStateError):
        c.control_unchecked(0.0, sing)


@pytest.mark.parametrize("n", [1, 7, 8, 9, 37])
def test_batch_lanes_padding_and_failures(pair, n):
    """The batch kernel runs 8 states per call (hierlin.codegen.c_kernel.LANES): any N, rows that fail
    (a singular state, an off-manifold one) do not disturb the other lanes of their block, and
    the first failing row is the one reported."""
    from hierlin.codegen.c_kernel import LANES

    assert LANES == 8
    c, _ = pair
    t, X = states_near_trajectory(c, n, 5 + n)
    X = np.ascontiguousarray(X)
    U1 = np.array([c(ti, xi) for ti, xi in zip(t, X)])
    np.testing.assert_array_equal(c(t, X), U1)
    if n < 8:
        return
    Xs = X.copy()
    Xs[3, 13:16] = [1.0, 0.0, 0.0]      # cable horizontal: beta1 = 0
    Xs[3, 16:19] = [0.0, 0.3, 0.0]
    Xs[n - 1, 0] += 0.5                  # not a unit quaternion
    U = np.full((n, 4), np.nan)
    D = np.empty((n, 2))
    rc, row = c.kernel_handle()[0].control_batch(np.ascontiguousarray(t), Xs, U, D, c.kernel_handle()[1], 1, 2, None)
    assert (rc, row) == (1, 3)
    ok = [i for i in range(n) if i not in (3, n - 1)]
    np.testing.assert_array_equal(U[ok], U1[ok])
    with pytest.raises(hl.SingularStateError, match="beta1"):
        c(t[: n - 1], Xs[: n - 1])


def test_user_reference_through_compiled_path(model):
    class Shifted(hl.Reference):
        def derivatives(self, t, order):
            D = hl.Saddle(7.0).derivatives(t, order)
            D[..., 0, 0] += 0.5
            return D

    c = hl.HierarchicalController(model, Shifted(), backend="compiled")
    p = hl.HierarchicalController(model, Shifted(), backend="python")
    t, X = states_near_trajectory(p, 50, 3)
    np.testing.assert_allclose(c(t, X), p(t, X), rtol=1e-11, atol=1e-12)
    np.testing.assert_allclose(c(1.0, X[0]), p(1.0, X[0]), rtol=1e-11, atol=1e-12)


def _run(code, env):
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], env=env,
                          capture_output=True, text=True, timeout=300)


def test_cache_hit_in_a_new_process_needs_no_compiler(pair, tmp_path):
    env = dict(os.environ, CC=str(tmp_path / "no-such-compiler"))
    out = _run("""
        import hierlin as hl
        c = hl.HierarchicalController(hl.QuadLoad(), hl.Saddle(7.0))
        print(c.backend, c(0.0, hl.paper_initial_state()).tolist())
    """, env)
    assert out.returncode == 0, out.stderr
    backend, u = out.stdout.split(" ", 1)
    assert backend == "compiled"
    np.testing.assert_allclose(json.loads(u), pair[1](0.0, hl.paper_initial_state()), rtol=1e-13)


def test_corrupt_cache_entry_is_rebuilt(tmp_path):
    env = dict(os.environ, HIERLIN_CACHE_DIR=str(tmp_path / "cache"))
    code = """
        import warnings, hierlin as hl
        with warnings.catch_warnings(record=True) as w:
            warnings.simplefilter("always")
            c = hl.HierarchicalController(hl.QuadLoad(), hl.Saddle(7.0))
        print(c.backend, any("corrupt" in str(x.message) for x in w), c(0.0, hl.paper_initial_state())[0])
    """
    first = _run(code, env)
    assert first.returncode == 0, first.stderr
    assert first.stdout.split()[:2] == ["compiled", "False"]
    sos = list((tmp_path / "cache").rglob("*.so"))
    assert len(sos) == 1
    sos[0].write_bytes(b"not an ELF file")
    second = _run(code, env)
    assert second.returncode == 0, second.stderr
    assert second.stdout.split()[:2] == ["compiled", "True"]
    assert float(second.stdout.split()[2]) == pytest.approx(float(first.stdout.split()[2]), rel=1e-15)


def test_concurrent_builds(tmp_path):
    env = dict(os.environ, HIERLIN_CACHE_DIR=str(tmp_path / "cache"))
    code = """
        import hierlin as hl
        c = hl.HierarchicalController(hl.QuadLoad(), hl.Saddle(7.0))
        print(c.backend, repr(float(c(0.3, hl.paper_initial_state())[1])))
    """
    procs = [subprocess.Popen([sys.executable, "-c", textwrap.dedent(code)], env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for _ in range(2)]
    outs = [p.communicate(timeout=300) for p in procs]
    assert all(p.returncode == 0 for p in procs), [o[1] for o in outs]
    assert outs[0][0] == outs[1][0] and outs[0][0].startswith("compiled")
    entries = [p for p in (tmp_path / "cache").iterdir() if not p.name.startswith(".")]
    assert len(entries) == 1


def test_c99_export_matches_python(pair, tmp_path):
    """hierlin codegen: compile the exported C with the system compiler (strict C99, warnings as
    errors) and compare with Python at 1000 random states near the trajectory, 1e-12."""
    from hierlin.cli import main

    assert main(["codegen", "--out", str(tmp_path)]) == 0
    so = tmp_path / "libhierlin.so"
    cmd = [compiler(), "-std=c99", "-pedantic", "-Wall", "-Wextra", "-Werror", "-O2", "-fPIC",
           "-shared", str(tmp_path / "hierlin.c"), "-o", str(so), "-lm"]
    subprocess.run(cmd, check=True, capture_output=True)
    lib = ctypes.CDLL(str(so))
    f = lib.hierlin_control
    f.restype = ctypes.c_int
    dp = ctypes.POINTER(ctypes.c_double)
    f.argtypes = [ctypes.c_double, dp, dp, dp]
    _, p = pair
    t, X = states_near_trajectory(p, 1000, 5)
    u = np.zeros(4)
    diag = np.zeros(2)
    for ti, xi in zip(t, X):
        xi = np.ascontiguousarray(xi)
        rc = f(ti, xi.ctypes.data_as(dp), u.ctypes.data_as(dp), diag.ctypes.data_as(dp))
        assert rc == 0
        d = p.diagnostics(ti, xi)
        assert np.linalg.norm(u - d.u) <= 1e-12 * np.linalg.norm(d.u)
        assert diag[0] == pytest.approx(d.beta1, rel=1e-12)
        assert diag[1] == pytest.approx(d.det_beta2, rel=1e-10)
    sing = hl.paper_initial_state()
    sing[13:16] = [1.0, 0.0, 0.0]
    assert f(0.0, sing.ctypes.data_as(dp), u.ctypes.data_as(dp), diag.ctypes.data_as(dp)) != 0
    src = (tmp_path / "hierlin.c").read_text()
    assert "malloc" not in src and "#include <math.h>" in src


def test_compiled_closed_loop(model, pair, paper_run):
    c, _ = pair
    res = hl.simulate(model, c, hl.paper_initial_state(), t_end=21.0, integrator="compiled")
    assert res.status is hl.Status.COMPLETED and res.settings["integrator"] == "compiled"
    assert np.all(res.max_deviation <= 1e-9)
    # the same DOP853 as SciPy's: the same number of accepted steps
    assert res.n_steps == paper_run.n_steps
    a = analytic_solution(c, hl.paper_initial_state(), res.t)
    assert np.abs(a.x - res.x).max() <= 1e-7


def test_compiled_closed_loop_names_R33(model):
    c = hl.HierarchicalController(model, hl.Saddle(6.0), backend="compiled")
    res = hl.simulate(model, c, hl.paper_initial_state(), t_end=18.0, integrator="compiled")
    assert res.status is hl.Status.SINGULAR_DECOUPLING and "R(3,3)" in res.message
    with pytest.raises(hl.InvalidInputError, match="model mismatch"):
        hl.simulate(hl.QuadLoad(hl.QuadLoadParams(m_L=0.12)), c, hl.paper_initial_state(),
                    t_end=1.0, integrator="compiled")


def test_taylor_kernel_equals_symbolic_kernel(pair, monkeypatch):
    """Two compiled kernels, one from Taylor-mode chains (the default) and one from the engine's
    symbolic chains (HIERLIN_TAYLOR=0, a different cache entry): 1e-12 relative in u, and the
    Taylor kernel has a fraction of the operations."""
    c = pair[0]
    monkeypatch.setenv("HIERLIN_TAYLOR", "0")
    s = hl.HierarchicalController(hl.QuadLoad(), hl.Saddle(7.0), backend="compiled")
    assert s.backend == "compiled"
    assert c.kernel_operations < 0.25 * s.kernel_operations
    t, X = states_near_trajectory(c, 300, 77)
    Uc, Us = c(t, X), s(t, X)
    assert np.max(np.linalg.norm(Uc - Us, axis=1) / np.linalg.norm(Us, axis=1)) <= 1e-12


def test_trajectory_values_from_the_batch_kernel(pair):
    """u, xi and the determinants along a trajectory (what simulate() stores) from the compiled
    batch kernel equal the generated Python's to 1e-12 relative."""
    c, p = pair
    t, X = states_near_trajectory(c, 200, 9)
    uc, xic, dc = c.trajectory_values(t, X)
    up, xip, dp = p.trajectory_values(t, X)
    assert [a.shape for a in xic] == [(200, 2), (200, 6), (200, 6), (200, 2)]
    for a, b in zip((uc, *xic, *dc), (up, *xip, *dp)):
        assert np.max(np.abs(a - b)) <= 1e-12 * max(1.0, np.abs(b).max())


def test_batches_in_a_forked_child(tmp_path):
    """libgomp is not fork-safe: a child forked after the parent ran a parallel batch (a process
    pool does this) must still compute its batches (serially) instead of hanging."""
    script = textwrap.dedent("""
        import os
        import numpy as np
        import hierlin as hl
        c = hl.HierarchicalController(hl.QuadLoad(), hl.Saddle(7.0), backend="compiled")
        x = hl.paper_initial_state()
        X = np.ascontiguousarray(np.tile(x, (1000, 1)))
        T = np.linspace(0, 7, 1000)
        U = c(T, X)
        pid = os.fork()
        if pid == 0:
            print("child", np.array_equal(c(T, X), U), flush=True)
            os._exit(0)
        os.waitpid(pid, 0)
    """)
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120,
                         env=dict(os.environ))
    assert out.returncode == 0, out.stderr
    assert "child True" in out.stdout


def test_batch_kernel_checks_u_for_a_one_input_last_layer():
    """The batch kernel refuses a non-finite u like the one-state kernel does, also when the last
    layer has a single input (a one-layer, one-input system: x'' = u). Its state is called x, a
    name the generated C uses itself: user symbols are prefixed there."""
    import symengine as se
    from hierlin.codegen.c_kernel import batch_kernel_source, kernel_spec
    from hierlin.engine.symbolic import ControlAffineSystem, signal

    system = ControlAffineSystem.from_fields("dbl", ["x", "xd"], ["u"], lambda xs: ([xs[1], 0], [[0, 1]]))
    lin = hl.linearize(system, [hl.Layer((system.states[0] - signal("x_d"),), ("u",))])
    c = hl.LinearizingController(lin, hl.Saddle(7.0), backend="python")
    spec = kernel_spec(lin, c._law, c._periodic, tuple(int(v.shape[0]) - 1 for v in c._vjet), c._ref_order)
    src = batch_kernel_source(spec)
    assert "if (!isfinite(u[i])) { rc[l] = 101; goto lane_end_0; }" in src
    cc = hl.LinearizingController(lin, hl.Saddle(7.0), backend="compiled")
    X = np.array([[0.3, -0.2], [1.0, 2.0], [-1.0, 0.5]])
    assert cc.backend == "compiled"
    np.testing.assert_allclose(cc(np.zeros(3), X), np.array([c(0.0, x) for x in X]), rtol=1e-12)
    np.testing.assert_array_equal(cc(np.zeros(3), X), np.array([cc(0.0, x) for x in X]))
