import io
from pathlib import Path

import numpy as np
import pytest

import hierlin as hl
from tolerances import LAW_CONDITION, LAW_ROUNDOFF, loop_roundoff

#: One of every shipped reference kind (each C form), for the tests that fly them all.
SHIPPED_REFERENCES = {
    "saddle": hl.Saddle(7.0),
    "hover": hl.Hover(position=(0.5, -0.3, 1.0), yaw=0.2),
    "circle": hl.Circle(period=8.0, radius=2.0, center=(0.3, -0.2), height=0.5, yaw=0.1),
    "figure8": hl.FigureEight(period=10.0, size=2.0, height=0.5, climb=0.3),
    "step": hl.Step(start=(0.0, 0.0, 0.0), end=(3.0, 0.0, 1.0), t0=1.0, duration=3.0),
    "waypoints": hl.Waypoints([[0, 0, 0], [1, 0.5, 0.5], [2, 0, 1], [3, -0.5, 0.5]], times=[0, 2, 4, 6]),
}


@pytest.fixture(scope="module", params=sorted(SHIPPED_REFERENCES))
def flight(request):
    """(name, reference, compiled controller, a start offset from the reference state) for each
    shipped reference kind."""
    from hierlin.quadload.flatness import reference_state

    ref = SHIPPED_REFERENCES[request.param]
    model = hl.QuadLoad()
    ctrl = hl.HierarchicalController(model, ref, backend="compiled")
    x0 = reference_state(ref, 0.0, model.params, offset=(0.2, -0.1, 0.1))
    return request.param, ref, ctrl, x0


@pytest.fixture(scope="session")
def model():
    return hl.QuadLoad()


@pytest.fixture(scope="session")
def ctrl7(model):
    return hl.HierarchicalController(model, hl.Saddle(period=7.0))


@pytest.fixture(scope="session")
def paper_run(model, ctrl7):
    """The paper's run: T = 7, three periods, from eq. (18)."""
    return hl.simulate(model, ctrl7, hl.paper_initial_state(), t_end=21.0, integrator="python")


def random_states(rng, n, spread=0.3):
    """Valid states near hover: unit q and p, omega orthogonal to p."""
    q = np.tile([1.0, 0, 0, 0], (n, 1)) + spread * rng.normal(size=(n, 4)) * [0.3, 1, 1, 1]
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    p = np.tile([0, 0, -1.0], (n, 1)) + spread * rng.normal(size=(n, 3))
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    w = spread * rng.normal(size=(n, 3))
    w -= np.sum(w * p, axis=1, keepdims=True) * p
    x = np.concatenate([q, spread * rng.normal(size=(n, 3)), rng.normal(size=(n, 3)),
                        rng.normal(size=(n, 3)), p, w], axis=1)
    return x


def tilted(q, p):
    """Eq. (18)'s state with the attitude q and the cable direction p (normalized), omega = 0:
    the singular starts of the C exports' and the compiled law's tests."""
    x = hl.paper_initial_state()
    x[0:4] = q
    x[13:16] = np.asarray(p, dtype=float) / np.linalg.norm(p)
    x[16:19] = 0.0
    return x


def assert_same_run(a, b, tol=None):
    """Two held runs' tuples (T, X, U, status, message, t_stop, n_steps, n_rhs, substep) agree:
    the same status, message, stop, counts and instants, states to ``tol`` relative to
    max(1, max|X|) and inputs to it relative to max(1, max|U|). Without ``tol``, the bound of
    two runs that perform the same operations (tolerances.loop_roundoff, from the run's own
    periods and right-hand sides) on the states, and on the inputs the law's sensitivity to the
    state (LAW_CONDITION) times it plus the law's own rounding (LAW_ROUNDOFF)."""
    Ta, Xa, Ua, *rest_a = a
    Tb, Xb, Ub, *rest_b = b
    assert rest_a[0] is rest_b[0], (rest_a[1], rest_b[1])
    assert rest_a == rest_b  # status, message, t_stop, n_steps, n_rhs, substep
    np.testing.assert_array_equal(Ta, Tb)
    assert Xa.shape == Xb.shape and Ua.shape == Ub.shape
    x_scale, u_scale = max(1.0, float(np.abs(Xa).max())), max(1.0, float(np.abs(Ua).max()))
    if tol is None:
        bound_x = loop_roundoff(max(int(rest_a[3]), 1), max(int(rest_a[4]), 1), scale=x_scale)
        bound_u = LAW_CONDITION * bound_x + LAW_ROUNDOFF * u_scale
    else:
        bound_x, bound_u = tol * x_scale, tol * u_scale
    assert np.abs(Xa - Xb).max() <= bound_x
    assert np.abs(Ua - Ub).max() <= bound_u


def pytest_configure(config):
    """Compiled kernels of the test session go to a fresh cache (never the user's)."""
    import os
    import tempfile

    if "HIERLIN_CACHE_DIR" not in os.environ:
        os.environ["HIERLIN_CACHE_DIR"] = tempfile.mkdtemp(prefix="hierlin-test-cache-")


class FakeTerminal(io.StringIO):
    """A captured stream that says it is a terminal (progress bars draw on it)."""

    def isatty(self):
        return True


def run_cli(*argv, env=None, cwd=None, columns=None, tty=False):
    """``hierlin ARGV`` in this process, as the program runs it: ``cli.main(argv, command_line=True)``
    with stdout and stderr captured (not a terminal, as a pipe), the interpreter's default
    warning filters (our own warnings become ``hierlin: warning:`` lines), argparse's exits
    turned into their status, ``env`` added to the environment and ``cwd`` the working folder
    for the call only; ``tty``: stderr says it is a terminal (:class:`FakeTerminal`), so
    progress is drawn as on one. Returns a ``subprocess.CompletedProcess`` (returncode, stdout, stderr),
    the shape the subprocess calls it replaces returned; an exception that would be a raw
    traceback of the program propagates, and fails the test. Starting the interpreter and
    importing hierlin costs ~2 s a call; the few end-to-end tests of ``python -m hierlin`` keep
    subprocess."""
    import contextlib
    import os
    import subprocess
    import warnings

    from hierlin import cli

    out, err = io.StringIO(), (FakeTerminal() if tty else io.StringIO())
    saved_env, saved_cwd = dict(os.environ), os.getcwd()
    try:
        os.environ.update({k: str(v) for k, v in (env or {}).items()})
        if columns is not None:
            os.environ["COLUMNS"] = str(columns)
        if cwd is not None:
            os.chdir(cwd)
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err), warnings.catch_warnings():
            warnings.resetwarnings()
            warnings.simplefilter("default")
            # as pyproject's filterwarnings: a kernel that fails to compile is a bug in the tests
            warnings.filterwarnings("error", "hierlin. using the Python backend", RuntimeWarning)
            try:
                code = cli.main([str(a) for a in argv], command_line=True)
            except SystemExit as exc:  # argparse: --help, --version, a usage error
                code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    finally:
        os.environ.clear()
        os.environ.update(saved_env)
        os.chdir(saved_cwd)
    return subprocess.CompletedProcess(["hierlin", *map(str, argv)], code, out.getvalue(), err.getvalue())


@pytest.fixture(scope="session")
def reproduced(tmp_path_factory):
    """The suite's one piped ``hierlin reproduce`` (in process, stdout and stderr captured, not
    a terminal). Returns (folder, the CompletedProcess)."""
    out = tmp_path_factory.mktemp("reproduce") / "rep"
    proc = run_cli("reproduce", "--out", out, tty=False)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return out, proc


@pytest.fixture(scope="session")
def compare_quick(tmp_path_factory):
    """The suite's one ``hierlin compare --quick`` (the longest command the tests fly): in process,
    stderr on a (fake) terminal, each figure kept as it is saved. Returns (folder, the
    CompletedProcess, {file name: figure})."""
    from hierlin.studies import compare as cmp

    out = tmp_path_factory.mktemp("compare") / "cmp"
    figures = {}
    real_save = cmp.save_figure_atomic

    def spy(path, fig, **kw):
        figures[Path(path).name] = fig
        return real_save(path, fig, **kw)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(cmp, "save_figure_atomic", spy)
        proc = run_cli("compare", "--quick", "--out", out, tty=True)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return out, proc, figures
