"""The compiled backend: same numbers as the generated Python, the on-disk cache, the C99
export and the compiled closed loop."""
import ctypes
import json
import os
import shutil
import subprocess
import sys
import textwrap
import warnings
from pathlib import Path

import numpy as np
import pytest

import hierlin as hl
from hierlin.quadload.analytic import analytic_solution
from hierlin.codegen.build import cache_dir, compiler
from hierlin.codegen.c_kernel import export_c99
from conftest import random_states, tilted
from tolerances import LAW_ROUNDOFF, law_roundoff, run_ode_bound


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
    """The law two ways (the C kernel and the generated Python): LAW_ROUNDOFF relative to
    max(1, ‖u‖) at 1000 states near the trajectory (measured: 4e-15)."""
    c, p = pair
    t, X = states_near_trajectory(p, 1000, 21)
    Up = np.array([p(ti, xi) for ti, xi in zip(t, X)])
    Uc = np.array([c(ti, xi) for ti, xi in zip(t, X)])
    Ub = c(t, X)
    scale = np.maximum(1.0, np.linalg.norm(Up, axis=1))
    assert np.max(np.linalg.norm(Uc - Up, axis=1) / scale) <= LAW_ROUNDOFF
    assert np.max(np.linalg.norm(Ub - Up, axis=1) / scale) <= LAW_ROUNDOFF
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
    # the law two ways (C kernel, generated Python): LAW_ROUNDOFF of max(1, |u|), entry by entry
    np.testing.assert_allclose(c(t, X), p(t, X), rtol=LAW_ROUNDOFF, atol=LAW_ROUNDOFF)
    np.testing.assert_allclose(c(1.0, X[0]), p(1.0, X[0]), rtol=LAW_ROUNDOFF, atol=LAW_ROUNDOFF)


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
    # the cached C kernel against the generated Python: LAW_ROUNDOFF of max(1, |u|), entry by entry
    np.testing.assert_allclose(json.loads(u), pair[1](0.0, hl.paper_initial_state()), rtol=LAW_ROUNDOFF,
                               atol=LAW_ROUNDOFF)


#: The cache's mechanics (a corrupt entry rebuilt, concurrent builds) are the same code for every
#: controller (hierlin.codegen.build.build_extension, which LinearizingController calls for its
#: kernel, the paper's controller included): they are checked on a two-state system, x'' = u,
#: whose extension compiles in a fraction of the paper law's time.
TINY_X = np.array([[0.3, -0.2], [1.0, 2.0], [-1.0, 0.5]])


def _tiny():
    from hierlin.engine.symbolic import ControlAffineSystem, signal

    system = ControlAffineSystem.from_fields("dbl", ["x", "xd"], ["u"], lambda xs: ([xs[1], 0], [[0, 1]]))
    return hl.linearize(system, [hl.Layer((system.states[0] - signal("x_d"),), ("u",))])


def test_corrupt_cache_entry_is_rebuilt(tmp_path, monkeypatch):
    """An extension overwritten in the cache (its checksum no longer matches) is not loaded: a
    warning names it, and the controller rebuilds it and is compiled again, with the same
    numbers. Each construction starts as a new process does (no extension loaded:
    ``build._LOADED``); the corrupted entry is a copy of the first one in another folder (the
    first stays loaded, and a loaded extension must not be overwritten under this process)."""
    from hierlin.codegen import build

    lin = _tiny()

    def construct(cache):
        monkeypatch.setenv("HIERLIN_CACHE_DIR", str(cache))
        monkeypatch.setattr(build, "_LOADED", {})
        with warnings.catch_warnings(record=True) as w:
            warnings.simplefilter("always")
            c = hl.LinearizingController(lin, hl.Saddle(7.0))
        return c, any("corrupt" in str(x.message) for x in w)

    first, warned = construct(tmp_path / "first")
    assert (first.backend, warned) == ("compiled", False)
    (entry,) = [p for p in (tmp_path / "first").iterdir() if not p.name.startswith(".")]
    cache = tmp_path / "cache"
    cache.mkdir()
    shutil.copytree(entry, cache / entry.name)
    sos = list(cache.rglob("*.so"))
    assert len(sos) == 1
    sos[0].write_bytes(b"not an ELF file")
    second, warned = construct(cache)
    assert (second.backend, warned) == ("compiled", True)
    assert Path(second.kernel_handle()[0].__file__) == sos[0]  # the rebuilt extension answers
    # the rebuilt kernel is the same C compiled by the same compiler with the same flags on the same
    # machine: equal bit for bit
    np.testing.assert_array_equal(second(0.0, TINY_X), first(0.0, TINY_X))


def test_concurrent_builds(tmp_path, monkeypatch):
    """Two processes building the same kernel into an empty cache at once (forked children of
    this one, nothing loaded yet): both get the compiled backend and the same numbers, the
    cache holds one entry, and the compiler ran once (the second waited for the first's lock,
    build._build_lock, and loaded what it built)."""
    from hierlin.codegen import build

    monkeypatch.setenv("HIERLIN_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setattr(build, "_LOADED", {})
    log = tmp_path / "cc.log"
    cc = tmp_path / "logging-cc"
    cc.write_text(f'#!/bin/sh\necho "$@" >> "{log}"\nexec {build.compiler()} "$@"\n')
    cc.chmod(0o755)
    monkeypatch.setenv("CC", str(cc))
    lin = _tiny()
    children = []
    for _ in range(2):
        r, w = os.pipe()
        pid = os.fork()
        if pid == 0:  # the child: never returns into pytest
            code = 1
            try:
                os.close(r)
                c = hl.LinearizingController(lin, hl.Saddle(7.0))
                os.write(w, f"{c.backend} {c(0.3, TINY_X[0]).tolist()!r}".encode())
                code = 0
            finally:
                os._exit(code)
        os.close(w)
        children.append((pid, r))
    outs, codes = [], []
    for pid, r in children:
        with os.fdopen(r, "rb") as f:
            outs.append(f.read().decode())
        codes.append(os.waitpid(pid, 0)[1])
    assert codes == [0, 0], outs
    assert outs[0] == outs[1] and outs[0].startswith("compiled")
    entries = [p for p in (tmp_path / "cache").iterdir() if not p.name.startswith(".")]
    assert len(entries) == 1
    builds = [line for line in log.read_text().splitlines() if "probe.c" not in line]  # (the OpenMP probe's aside)
    assert len(builds) == 1, builds
    assert [p.name for p in (tmp_path / "cache").iterdir()] == [entries[0].name]  # no lock file left


def test_a_compiler_without_openmp_builds_the_kernels_for_one_thread(tmp_path, monkeypatch):
    """A compiler that rejects -fopenmp (Apple's clang without libomp, say) still builds the
    kernels: without it, with one warning naming the compiler; a batch then runs on one
    thread, with the numbers of the kernel built with OpenMP, bit for bit."""
    from hierlin.codegen import build

    monkeypatch.setenv("HIERLIN_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setattr(build, "_LOADED", {})
    monkeypatch.setattr(build, "_WARNED_NO_OPENMP", set())
    log = tmp_path / "cc.log"
    cc = tmp_path / "cc-without-openmp"
    cc.write_text('#!/bin/sh\nfor a in "$@"; do [ "$a" = "-fopenmp" ] && { echo "unsupported: -fopenmp" >&2; exit 1; }; '
                  f'done\necho "$@" >> "{log}"\nexec {build.compiler()} "$@"\n')
    cc.chmod(0o755)
    monkeypatch.setenv("CC", str(cc))
    with pytest.warns(RuntimeWarning, match="cc-without-openmp does not build OpenMP"):
        c = hl.LinearizingController(_tiny(), hl.Saddle(7.0))
    assert c.backend == "compiled"
    assert "-fopenmp" not in log.read_text() and len(log.read_text().splitlines()) == 2  # the plain probe, the build
    X = np.random.default_rng(4).normal(size=(5000, 2))   # past the size from which a batch spreads over threads
    U = c.control_unchecked(0.3, X)
    monkeypatch.delenv("CC")   # the same kernel from the compiler with OpenMP, in the same cache: another entry
    monkeypatch.setattr(build, "_LOADED", {})
    threaded = hl.LinearizingController(_tiny(), hl.Saddle(7.0))
    np.testing.assert_array_equal(U, threaded.control_unchecked(0.3, X))
    entries = [p.name for p in (tmp_path / "cache").iterdir() if not p.name.startswith(".")]
    assert len(entries) == 2, entries   # a serial build never stands for a threaded one


def test_c99_export_matches_python(pair, tmp_path):
    """hierlin codegen: compile the exported C with the system compiler (strict C99, warnings as
    errors) and compare with Python at 1000 random states near the trajectory: the law two ways,
    LAW_ROUNDOFF relative (u to max(1, ‖u‖); beta1 and det(beta2), products and quotients of the
    state's terms, each to its own size)."""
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
        assert np.linalg.norm(u - d.u) <= LAW_ROUNDOFF * max(1.0, np.linalg.norm(d.u))
        assert diag[0] == pytest.approx(d.beta1, rel=LAW_ROUNDOFF)
        assert diag[1] == pytest.approx(d.det_beta2, rel=LAW_ROUNDOFF)
    sing = hl.paper_initial_state()
    sing[13:16] = [1.0, 0.0, 0.0]
    assert f(0.0, sing.ctypes.data_as(dp), u.ctypes.data_as(dp), diag.ctypes.data_as(dp)) != 0
    src = (tmp_path / "hierlin.c").read_text()
    assert "malloc" not in src and "#include <math.h>" in src


def test_compiled_closed_loop(model, pair, paper_run):
    c, _ = pair
    res = hl.simulate(model, c, hl.paper_initial_state(), t_end=21.0, integrator="compiled")
    assert res.status is hl.Status.COMPLETED and res.settings["integrator"] == "compiled"
    # |h - L| against the closed form: the run's own integration bound (456 steps of DOP853 at rtol 1e-10,
    # atol 1e-12, max|x| 4.4: 2e-7; measured 1.7e-10)
    assert np.all(res.max_deviation <= run_ode_bound(res))
    # the same DOP853 as SciPy's: the same number of accepted steps
    assert res.n_steps == paper_run.n_steps
    a = analytic_solution(c, hl.paper_initial_state(), res.t)
    # the integration's bound, and the flatness map's rounding of the closed form (the law's operations
    # on the jets, law_roundoff of the states; measured: 2.8e-10)
    assert np.abs(a.x - res.x).max() <= run_ode_bound(res) + law_roundoff(res.x)


def test_compiled_closed_loop_names_R33(model):
    c = hl.HierarchicalController(model, hl.Saddle(6.0), backend="compiled")
    res = hl.simulate(model, c, hl.paper_initial_state(), t_end=18.0, integrator="compiled")
    assert res.status is hl.Status.SINGULAR_DECOUPLING and "R(3,3)" in res.message
    with pytest.raises(hl.InvalidInputError, match="model mismatch"):
        hl.simulate(hl.QuadLoad(hl.QuadLoadParams(m_L=0.12)), c, hl.paper_initial_state(),
                    t_end=1.0, integrator="compiled")


def test_taylor_kernel_equals_symbolic_kernel(pair, monkeypatch):
    """The compiled kernel's Taylor-mode chains (the default) against the engine's symbolic
    chains, which the generated Python evaluates (``pair[1]``; HIERLIN_TAYLOR=0 compiles the same
    expressions, its C generated as for the layers Taylor mode does not take,
    tests/test_taylor.py): the law two ways to LAW_ROUNDOFF relative to max(1, ‖u‖), and the
    Taylor kernel has a fraction of the symbolic kernel's operations (counted on its spec;
    building it costs ~20 s of the compiler and checks nothing more)."""
    c, p = pair
    monkeypatch.setenv("HIERLIN_TAYLOR", "0")
    symbolic = c.kernel_spec().n_operations
    monkeypatch.delenv("HIERLIN_TAYLOR")
    assert c.kernel_spec().n_operations == c.kernel_operations
    assert c.kernel_operations < 0.25 * symbolic
    t, X = states_near_trajectory(c, 300, 77)
    Uc, Us = c(t, X), p(t, X)
    assert np.max(np.linalg.norm(Uc - Us, axis=1) / np.maximum(1.0, np.linalg.norm(Us, axis=1))) <= LAW_ROUNDOFF


def test_trajectory_values_from_the_batch_kernel(pair):
    """u, xi and the determinants along a trajectory (what simulate() stores) from the compiled
    batch kernel equal the generated Python's: the law's outputs two ways, law_roundoff (LAW_ROUNDOFF
    of max(1, max|value|), each quantity to its own scale)."""
    c, p = pair
    t, X = states_near_trajectory(c, 200, 9)
    uc, xic, dc = c.trajectory_values(t, X)
    up, xip, dp = p.trajectory_values(t, X)
    assert [a.shape for a in xic] == [(200, 2), (200, 6), (200, 6), (200, 2)]
    for a, b in zip((uc, *xic, *dc), (up, *xip, *dp)):
        assert np.max(np.abs(a - b)) <= law_roundoff(b)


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
    layer has a single input: a one-layer, one-input system x'' = exp(-x') u. At x' = 710 every
    output of the layer is finite (beta = exp(-710) = 4.5e-309, a subnormal, not zero) but
    u = (v - b) / beta overflows: both kernels must return NONFINITE_LAYER for u (101) for that
    row only (the other lanes of its block unchanged), and the controller must refuse it. Its state is called x, a name the generated C
    uses itself: user symbols are prefixed there."""
    import symengine as se
    from hierlin.codegen.abi import KernelStatus
    from hierlin.engine.symbolic import ControlAffineSystem, signal

    system = ControlAffineSystem.from_fields("dbl", ["x", "xd"], ["u"],
                                             lambda xs: ([xs[1], 0], [[0, se.exp(-xs[1])]]))
    lin = hl.linearize(system, [hl.Layer((system.states[0] - signal("x_d"),), ("u",))])
    c = hl.LinearizingController(lin, hl.Saddle(7.0), backend="python")
    cc = hl.LinearizingController(lin, hl.Saddle(7.0), backend="compiled")
    assert cc.backend == "compiled"
    X = np.array([[0.3, -0.2], [1.0, 2.0], [-1.0, 0.5]])
    # the law two ways (C, generated Python): LAW_ROUNDOFF of max(1, |u|)
    np.testing.assert_allclose(cc(np.zeros(3), X), np.array([c(0.0, x) for x in X]), rtol=LAW_ROUNDOFF,
                               atol=LAW_ROUNDOFF)
    np.testing.assert_array_equal(cc(np.zeros(3), X), np.array([cc(0.0, x) for x in X]))
    # a row whose u is not finite while its layer outputs are: the u check is what refuses it
    bad = np.ascontiguousarray(np.repeat(X, 4, axis=0))  # 12 rows: two blocks of lanes
    bad[9] = [0.0, 710.0]
    u_code = KernelStatus.NONFINITE_LAYER.code(1)
    module, ctx = cc.kernel_handle()
    for check in (0, 1):
        U = np.full((12, 1), np.nan)
        D = np.full((12, 1), np.nan)
        rc, row = module.control_batch(np.zeros(12), bad, U, D, ctx, check, 1, None)
        assert (rc, row) == (u_code, 9)
        # tol: not a bound: beta = exp(-710) = 4.5e-309 is subnormal, finite and nonzero, below 1e-300
        assert 0.0 < D[9, 0] < 1e-300  # beta itself was finite and nonzero
        ok = [i for i in range(12) if i != 9]
        np.testing.assert_array_equal(U[ok], cc(np.zeros(11), bad[ok]))
        u1, d1 = np.full(1, np.nan), np.full(1, np.nan)
        assert module.control(0.0, bad[9], u1, d1, ctx, check, None) == u_code
    # the general path explains the refusal (beta1's row norm underflows: singular there)
    with pytest.raises(hl.SingularStateError, match=r"row 9\): beta1 = 4.4\d*e-309"):
        cc(np.zeros(12), bad)
    with pytest.raises(hl.SingularStateError):
        cc(0.0, bad[9])


# ---------------------------------------------------------------- empty batches
def test_empty_batch_gives_empty_results_on_both_backends(pair):
    """N = 0 states: (0, m) inputs and empty diagnostics, as from the Python backend (the
    compiled batch kernel raised TypeError: its buffers need at least one state)."""
    X = np.zeros((0, 19))
    for ctrl in pair:
        assert ctrl(0.0, X).shape == (0, 4)
        assert ctrl(np.zeros(0), X).shape == (0, 4)
        d = ctrl.diagnostics(0.0, X)
        assert d.u.shape == (0, 4) and [np.shape(v) for v in d.dets] == [(0,), (0,)]
        u, xi, dets = ctrl.trajectory_values(np.zeros(0), X)
        assert u.shape == (0, 4) and dets.shape == (0, 2)
        assert [a.shape for a in xi] == [(0, 2), (0, 6), (0, 6), (0, 2)]
        assert ctrl.monitor_values_batch(np.zeros(0), X).shape[0] == 0


# ---------------------------------------------------------------- the C99 export: codes, checks, files
_DP = ctypes.POINTER(ctypes.c_double)


def _c_compiler(name):
    """gcc, or clang: required where HIERLIN_REQUIRE_CLANG=1 (CI installs it), else skipped
    when missing."""
    path = shutil.which(name)
    if path is None:
        if name == "clang" and os.environ.get("HIERLIN_REQUIRE_CLANG") != "1":
            pytest.skip("clang is not installed (set HIERLIN_REQUIRE_CLANG=1 to make this a failure)")
        pytest.fail(f"{name} is not installed")
    return path


STRICT = ["-std=c99", "-pedantic", "-Wall", "-Wextra", "-Werror", "-O2", "-fPIC", "-shared"]


def _load_export(folder, name="hierlin", cc=None):
    """Compile {name}.c strictly (warnings are errors) and return (control, control_checked)."""
    cc = cc or compiler()
    so = folder / f"lib{name}_{os.path.basename(cc)}.so"
    out = subprocess.run([cc, *STRICT, str(folder / f"{name}.c"), "-o", str(so), "-lm"],
                         capture_output=True, text=True)
    assert out.returncode == 0 and out.stderr == "", out.stderr
    lib = ctypes.CDLL(str(so))
    fns = []
    for fn_name in (f"{name}_control", f"{name}_control_checked"):
        f = getattr(lib, fn_name)
        f.restype = ctypes.c_int
        f.argtypes = [ctypes.c_double, _DP, _DP, _DP]
        fns.append(f)
    return fns


def _call(f, t, x, m=4, L=2):
    """(rc, u, diag) with u and diag filled with a sentinel before the call."""
    x = np.ascontiguousarray(x, dtype=float)
    u, diag = np.full(m, 7.25), np.full(L, 7.25)
    rc = f(float(t), x.ctypes.data_as(_DP), u.ctypes.data_as(_DP), diag.ctypes.data_as(_DP))
    return rc, u, diag


@pytest.mark.parametrize("cc_name", ["gcc", "clang"])
def test_c99_export_compiles_warning_free_with_gcc_and_clang(pair, tmp_path, cc_name):
    """Strict C99 (-pedantic -Wall -Wextra -Werror, no output on stderr) with both compilers,
    and the same u as the Python backend (the law two ways: LAW_ROUNDOFF relative to max(1, ‖u‖))
    from both entry points."""
    cc = _c_compiler(cc_name)
    _, p = pair
    export_c99(p, tmp_path)
    control, checked = _load_export(tmp_path, cc=cc)
    t, X = states_near_trajectory(p, 100, 17)
    for ti, xi in zip(t, X):
        u = p(ti, xi)
        for f in (control, checked):
            rc, uc, _ = _call(f, ti, xi)
            assert rc == 0
            assert np.linalg.norm(uc - u) <= LAW_ROUNDOFF * max(1.0, np.linalg.norm(u))


def test_c99_export_return_codes_leave_u_untouched(pair, tmp_path):
    """Every nonzero return leaves u as it was (u[0] was written before a layer-2 failure);
    NaN/Inf in t or x is -1, not the code of a layer; the documented codes are in the header."""
    _, p = pair
    export_c99(p, tmp_path)
    control, checked = _load_export(tmp_path)
    x0 = hl.paper_initial_state()
    cases = {}
    for i, bad in ((8, np.nan), (0, np.inf), (18, -np.inf)):
        x = x0.copy()
        x[i] = bad
        cases[f"x[{i}] = {bad}"] = (0.0, x, -1, -1)
    cases["t = nan"] = (np.nan, x0, -1, -1)
    cases["t = inf"] = (np.inf, x0, -1, -1)
    # R(3,3) = 0 exactly, layer 1 regular (p not in the rotor plane): layer 2 fails (101)
    cases["R33 = 0"] = (0.0, tilted([0.5, 0.5, 0.5, 0.5], [0.3, 0.0, -1.0]), 101, 101)
    cases["beta1 = 0"] = (0.0, tilted([1.0, 0, 0, 0], [1.0, 0, 0]), 1, 1)
    q2 = x0.copy()
    q2[0:4] *= 2.0
    cases["|q| = 2"] = (0.0, q2, 0, -10)
    pn = x0.copy()
    pn[13:16] *= 1.01
    cases["|p| = 1.01"] = (0.0, pn, 0, -11)
    wp = x0.copy()
    wp[16:19] = 0.5 * wp[13:16]
    cases["omega || p"] = (0.0, wp, 0, -20)
    huge = x0.copy()
    huge[16:19] = [0.0, 0.0, 1e200]
    cases["omega = 1e200"] = (0.0, huge, None, -1)
    for what, (t, x, rc_plain, rc_checked) in cases.items():
        for f, want in ((control, rc_plain), (checked, rc_checked)):
            rc, u, _ = _call(f, t, x)
            if want is not None:
                assert rc == want, (what, f.__name__, rc)
            if rc != 0:
                assert np.all(u == 7.25), (what, f.__name__, u)
    # the R33 = 0 state: the Python backend refuses it too
    with pytest.raises(hl.SingularStateError):
        p(0.0, cases["R33 = 0"][1])
    header = (tmp_path / "hierlin.h").read_text()
    for text in ("HIERLIN_BAD_INPUT (-1)", "HIERLIN_UNIT_NORM(k) (-10 - (k))", "HIERLIN_ORTHOGONALITY(k) (-20 - (k))",
                 "HIERLIN_SINGULAR_LAYER(l) (1 + (l))", "HIERLIN_NONFINITE_LAYER(l) (100 + (l))",
                 "HIERLIN_NONFINITE_U 102", "HIERLIN_MANIFOLD_TOL 1e-09", "u is written only when 0 is",
                 "-10  | |x[0..3] (q0, q1, q2, q3)| - 1 |", "-11  | |x[13..15] (p1, p2, p3)| - 1 |",
                 "-20  |(x[13..15] (p1, p2, p3), x[16..18] (omega1, omega2, omega3))|",
                 "int hierlin_control_checked(double t, const double x[19], double u[4], double diag[2]);"):
        assert text in header, text


def test_c99_export_checks_the_systems_own_constraints(tmp_path):
    """A system of one's own gets its own checks: a heading as the unit vector (c, s),
    c' = -w s, s' = w c, w' = u, output s - y_d; the checked entry point refuses (c, s) off
    the unit circle with -10 and accepts it on it (the same u as the Python backend)."""
    from hierlin.constraints import UnitNorm
    from hierlin.engine.symbolic import ControlAffineSystem, signal

    system = ControlAffineSystem.from_fields(
        "heading", ["c", "s", "w"], ["u"], lambda st: ([-st[2] * st[1], st[2] * st[0], 0], [[0, 0, 1]]),
        constraints=[UnitNorm(0, 2, "heading")])
    lin = hl.linearize(system, [hl.Layer((system.states[1] - signal("y_d"),), ("u",))])
    ctrl = hl.LinearizingController(lin, hl.Saddle(7.0), backend="python")
    export_c99(ctrl, tmp_path, name="heading")
    header = (tmp_path / "heading.h").read_text()
    assert "-10  | |x[0..1] (c, s)| - 1 | > 1e-09" in header and "-20  |(" not in header
    control, checked = _load_export(tmp_path, "heading")
    x = np.array([np.cos(0.3), np.sin(0.3), 0.2])
    rc, u, _ = _call(checked, 1.0, x, m=1, L=1)
    assert rc == 0 and u[0] == pytest.approx(ctrl(1.0, x)[0], rel=LAW_ROUNDOFF, abs=LAW_ROUNDOFF)  # the law two ways
    off = x * [1.001, 1.001, 1.0]
    assert _call(checked, 1.0, off, m=1, L=1)[:2][0] == -10
    assert _call(control, 1.0, off, m=1, L=1)[0] == 0  # unchecked: documented, no manifold test
    with pytest.raises(hl.InvalidInputError):
        ctrl(1.0, off)


def test_c99_export_never_writes_through_links(pair, tmp_path):
    """A symbolic link planted at hierlin.c (to a file outside) and a dangling one at hierlin.h:
    the export replaces both links by regular files; the outside file is unchanged and the
    dangling link's target is not created. The CLI refuses either link without --force."""
    from hierlin.cli import main

    out = tmp_path / "out"
    out.mkdir()
    victim = tmp_path / "victim.txt"
    victim.write_text("precious")
    (out / "hierlin.c").symlink_to(victim)
    (out / "hierlin.h").symlink_to(tmp_path / "nowhere.h")
    assert main(["codegen", "--out", str(out)]) == 2  # "exists; pass --force"
    assert main(["codegen", "--out", str(out), "--force"]) == 0
    assert victim.read_text() == "precious" and not (tmp_path / "nowhere.h").exists()
    for name in ("hierlin.c", "hierlin.h"):
        assert not (out / name).is_symlink() and (out / name).is_file()
    assert sorted(p.name for p in out.iterdir()) == ["hierlin.c", "hierlin.h"]  # no temporaries
    (tmp_path / "afile").write_text("")
    assert main(["codegen", "--out", str(tmp_path / "afile")]) == 2
    with pytest.raises(hl.InvalidInputError, match="C identifier"):
        export_c99(pair[1], tmp_path, name="../evil")
