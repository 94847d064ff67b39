"""References and waypoint files: what they refuse, what they warn about, and the banded
spline solve (issue 13). Each case failed (a traceback, a silently wrong number, a crash) before
the change it tests; docs/bad-inputs.md ("References and waypoint files") lists them."""
import math
import time

import mpmath
import numpy as np
import pytest

import hierlin as hl
import hierlin.references.trajectories as traj
from hierlin.references.trajectories import (Circle, FigureEight, Step, Waypoints, _eval_pieces,
                                             load_waypoints, min_derivative_spline)
from tolerances import EPS, roundoff


# --------------------------------------------------------------------------------------------
# Waypoint files
# --------------------------------------------------------------------------------------------

# (file name, content, message must contain); each was mis-read or raised a raw error before
BAD_FILES = [
    # headerless 5 columns: the time column was dropped silently
    ("five.csv", "0,0,0,0,0\n1,0,0,0,2\n2,1,0,0,5\n", r"without a header must have exactly 3 columns.*line 1 has 5.*'x,y,z,psi,t'"),
    # headerless 4 columns meant as x, y, z, t: the 4th was read as yaw
    ("four.csv", "0,0,0,0\n1,0,0,2\n", r"without a header must have exactly 3 columns.*line 1 has 4.*ambiguous"),
    ("empty.csv", "", r"holds no waypoints"),                                   # IndexError
    ("comments.csv", "# only a comment\n\n", r"holds no waypoints"),           # IndexError
    ("header-only.csv", "x,y,z\n", r"at least 2 waypoints are needed; the file has 0"),
    ("one.csv", "0,0,0\n", r"at least 2 waypoints are needed; the file has 1"),
    ("ragged.csv", "x,y,z\n0,0\n1,0,0\n", r"line 2 has 2 values, but there are 3 columns"),
    ("text.csv", "x,y,z\n0,0,0\n1,a,0\n", r"line 3, column 2 \(y\): 'a' is not a number"),
    ("mixed.csv", "x,0,0\n1,0,0\n", r"line 1 mixes numbers and names"),
    ("yaw-name.csv", "x,y,z,yaw\n0,0,0,0\n1,0,0,0\n", r"unknown column name\(s\) \['yaw'\].*yaw is called psi"),  # ignored before
    ("dup.csv", "x,y,z,z\n0,0,0,0\n1,0,0,0\n", r"\['z'\] named twice"),
    ("bad.toml", "points = [[0, 0, 0], [1, 0, 0]\n", r"not valid TOML"),     # TOMLDecodeError
    ("r-str.toml", 'points = [[0, 0, 0], [1, 0, 0]]\nr = "abc"\n', r"r must be a whole number between 1 and 10.*got r = 'abc'"),  # ValueError
    ("r-float.toml", "points = [[0, 0, 0], [1, 0, 0]]\nr = 2.7\n", r"r must be a whole number.*got r = 2.7"),  # silently r = 2
    ("r-big.toml", "points = [[0, 0, 0], [1, 0, 0]]\nr = 40\n", r"r must be a whole number between 1 and 10"),
    ("typo.toml", "points = [[0, 0, 0], [1, 0, 0]]\ntime = [0, 1]\n", r"unknown key\(s\) \['time'\]"),  # ignored before
    ("no-points.toml", "times = [0, 1]\n", r"needs 'points = \[\[x, y, z\], \.\.\.\]'"),
    ("str-points.toml", 'points = [["a", 0, 0], [1, 0, 0]]\n', r"points must be a list of waypoints, each a list of 3 or 4 numbers"),
    ("flat-points.toml", "points = [1, 2, 3]\n", r"points must be a list of waypoints"),
    ("str-times.toml", 'points = [[0, 0, 0], [1, 0, 0]]\ntimes = ["0", 1]\n', r"times must be a list of numbers"),
    ("deg.csv", "x,y,z,psi\n0,0,0,0\n1,0,0,90\n2,0,0,180\n", r"line 3, column 4 \(psi\): 90 is more than a full turn.*looks like degrees"),
    # a small yaw in degrees passes the first check: the jump is refused
    ("deg-small.csv", "x,y,z,psi\n0,0,0,0\n1,0,0,5\n2,0,0,6\n", r"yaw \(rad\) jumps from points\[0\]\[3\] = 0.0 to points\[1\]\[3\] = 5.0.*numpy.radians"),
    ("nan.csv", "0,0,0\n1,nan,0\n2,1,0\n", r"line 2, column 2 \(y\): 'nan' is not finite"),  # "points must be finite" before
    ("inf.csv", "x,y,z,t\n0,0,0,0\n1,0,-inf,1\n2,1,0,2\n", r"line 3, column 3 \(z\): '-inf' is not finite"),
    ("nan-time.csv", "x,t,y,z\n0,0,0,0\n1,NaN,0,0\n", r"line 3, column 2 \(t\): 'NaN' is not finite.*\(s\)"),
    ("short-row.csv", "0,0,0\n1,0\n", r"line 2 has 2 values.*column 3 \(z\) is missing"),
    ("long-row.csv", "x,y,z\n0,0,0\n1,0,0,7\n", r"line 3 has 4 values.*column 4 \('7'\) is one too many"),
    ("times-total.toml", "points = [[0, 0, 0], [1, 0, 0]]\ntimes = [0, 2]\ntotal_time = 5.0\n", r"total_time = 5.0 contradicts times\[-1\] = 2.0"),
]


@pytest.mark.parametrize("name, content, match", BAD_FILES, ids=[c[0] for c in BAD_FILES])
def test_bad_waypoint_file_is_refused(tmp_path, name, content, match):
    f = tmp_path / name
    f.write_text(content)
    with pytest.raises(hl.InvalidInputError, match=match) as info:
        load_waypoints(f)
    assert str(f.name) in str(info.value)          # the message names the file


def test_unreadable_waypoint_files(tmp_path):
    with pytest.raises(hl.InvalidInputError, match="does not exist"):
        load_waypoints(tmp_path / "missing.csv")
    (tmp_path / "dir.csv").mkdir()
    with pytest.raises(hl.InvalidInputError, match="is a directory"):           # IsADirectoryError
        load_waypoints(tmp_path / "dir.csv")
    (tmp_path / "latin1.csv").write_bytes("x,y,z\n0,0,0\n1,0,0 # caf\xe9\n".encode("latin-1"))
    with pytest.raises(hl.InvalidInputError, match="is not UTF-8 text"):        # UnicodeDecodeError
        load_waypoints(tmp_path / "latin1.csv")


def test_total_time_and_r_options_do_not_contradict_the_file(tmp_path):
    (tmp_path / "t.csv").write_text("x,y,z,t\n0,0,0,0\n1,0,0,2\n")
    with pytest.raises(hl.InvalidInputError, match=r"total_time = 9.0 contradicts times\[-1\] = 2.0"):
        load_waypoints(tmp_path / "t.csv", total_time=9.0)      # was ignored silently
    (tmp_path / "r.toml").write_text("points = [[0, 0, 0], [1, 0, 0]]\nr = 5\n")
    with pytest.raises(hl.InvalidInputError, match=r"r = 7 contradicts the file's r = 5"):
        load_waypoints(tmp_path / "r.toml", r=7)
    assert load_waypoints(tmp_path / "r.toml").r == 5
    assert load_waypoints(tmp_path / "r.toml", r=5).r == 5


def test_named_columns_in_any_order(tmp_path):
    """With a header, yaw and times are read by name, in any column order."""
    (tmp_path / "w.csv").write_text("# a comment\nt,psi,z,y,x\n0,0,0,0,0\n\n2,0.5,1,0,1\n5,1.0,1,2,1\n")
    w = load_waypoints(tmp_path / "w.csv")
    assert w.times == (0.0, 2.0, 5.0)
    np.testing.assert_array_equal(np.array(w.points), [[0, 0, 0, 0], [1, 0, 1, 0.5], [1, 2, 1, 1.0]])
    (tmp_path / "h.csv").write_text("0,0,0\n1,0,0\n1,1,0.5\n")          # headerless: x, y, z only
    h = load_waypoints(tmp_path / "h.csv", total_time=4.0)
    assert h.total_time == 4.0 and np.array(h.points)[:, 3].tolist() == [0, 0, 0]
    (tmp_path / "w.toml").write_text("points = [[0, 0, 0, 0.1], [1, 0, 0, 0.2]]\ntimes = [0, 3]\nr = 6\n")
    t = load_waypoints(tmp_path / "w.toml")
    assert (t.times, t.r, t.points[1][3]) == ((0.0, 3.0), 6, 0.2)


# --------------------------------------------------------------------------------------------
# Plausibility: yaw is in rad
# --------------------------------------------------------------------------------------------

@pytest.mark.parametrize("make", [
    lambda: Circle(yaw=90.0), lambda: FigureEight(yaw=-180.0), lambda: Step(yaw=90.0),
    lambda: hl.Hover(yaw=180.0), lambda: Circle(yaw=7.0),
], ids=["circle", "figure8", "step", "hover", "just-past-a-turn"])
def test_yaw_beyond_a_turn_is_refused_as_degrees(make):
    with pytest.raises(hl.InvalidInputError, match=r"more than a full turn .*looks like degrees: pass .* rad \(math.radians"):
        make()


def test_yaw_within_a_turn_and_unwrapped_turns_are_accepted():
    assert Circle(yaw=2 * np.pi).yaw == 2 * np.pi and hl.Hover(yaw=-3.0).yaw == -3.0
    with pytest.raises(hl.InvalidInputError, match="yaw must be a finite number in rad"):
        hl.Hover(yaw="0.5")                                     # was a raw TypeError
    # a spin of 2.2 turns in steps below pi: the yaw column may leave [-2 pi, 2 pi] gradually
    psi = np.arange(8) * 2.0
    w = Waypoints(np.column_stack([np.arange(8.0), np.zeros(8), np.zeros(8), psi]))
    assert w.points[-1][3] == 14.0


@pytest.mark.parametrize("psi, match", [
    ([0.0, 90.0, 180.0], r"jumps from points\[0\]\[3\] = 0.0 to points\[1\]\[3\] = 90.0"),
    ([90.0, 90.0], r"points\[0\]\[3\] \(yaw\) = 90.0 is more than a full turn"),   # constant, in degrees
    ([3.0, -3.0], r"jumps .* by more than half a turn .*numpy.unwrap"),               # wrapped at +-pi
])
def test_waypoint_yaw_in_degrees_or_wrapped_is_refused(psi, match):
    n = len(psi)
    with pytest.raises(hl.InvalidInputError, match=match):
        Waypoints(np.column_stack([np.arange(float(n)), np.zeros(n), np.zeros(n), psi]))


# --------------------------------------------------------------------------------------------
# Waypoint numerics
# --------------------------------------------------------------------------------------------

@pytest.mark.parametrize("make, match", [
    # NaN derivatives before: h^k underflows in the evaluation
    (lambda: Waypoints([[0, 0, 0], [1, 0, 0]], times=[0, 1e-300]), r"segment 0 .* lasts 1e-300 s; every segment must last at least 1e-09 of the total time .* and at least 1e-06 s"),
    (lambda: Waypoints([[0, 0, 0], [1, 0, 0], [2, 0, 0]], times=[0, 1, 1 + 1e-12]), r"segment 1 .* lasts 1e-12 s"),
    (lambda: Step(duration=1e-300), r"duration must be at least 1e-06 s"),
    # NaN coefficients before: the solve overflows
    (lambda: Waypoints([[0, 0, 0], [1e300, 0, 0]]), r"points: \|1e\+300\| exceeds 1e\+06 \(m or rad\)"),
    (lambda: Step(end=(0, 0, 2e6)), r"end: \|2e\+06\| exceeds 1e\+06"),
    (lambda: min_derivative_spline([0, 1], [0, np.inf]), r"values must be finite"),
    (lambda: Waypoints([[0, 0, 0], [1, 0, 0]], times=[0, 1, 2]), r"one time per waypoint \(2\)"),
    (lambda: Waypoints([[0, 0, 0], [1, 0, 0]], times=[1, 2]), r"times must start at 0"),
    (lambda: Waypoints([[0, 0, 0], [1, 0, 0], [2, 0, 0]], times=[0, 2, 1]), r"increase strictly; times\[1\] = 2.0 and times\[2\] = 1.0"),
    (lambda: Waypoints([[0, 0, 0], [1, 0, 0]], times=["a", 1]), r"times must be an array of real numbers"),
    (lambda: Waypoints([[0, 0, 0], [1, 0]]), r"points must be an array of real numbers"),       # ragged: raw ValueError before
    (lambda: Waypoints([[0, 0, 0], [1, 0, 0]], r=True), r"r must be a whole number"),
    (lambda: Waypoints([[0, 0, 0], [1, 0, 0]], r=0), r"r must be a whole number between 1 and 10.*got r = 0"),
])
def test_waypoint_numerics_are_refused(make, match):
    with pytest.raises(hl.InvalidInputError, match=match):
        make()


def test_extreme_accepted_waypoints_have_finite_derivatives():
    """At the documented limits the jet stays finite (it held NaN beyond them before)."""
    for w in (Waypoints([[0, 0, 0], [1, 0, 0]], times=[0, 1e-6]),
              Waypoints([[-1e6, 0, 0], [1e6, 1e6, -1e6]], times=[0, 1.0]),
              Waypoints([[0, 0, 0], [1, 0, 0], [2, 0, 0]], times=[0, 1, 1 + 2e-6])):
        t = np.linspace(-0.1, w.total_time * 1.1, 301)
        assert np.all(np.isfinite(w.derivatives(t, 13)))


def _dense_min_derivative_spline(times, values, r, *, condition=False):
    """The dense collocation solve that min_derivative_spline used before (numpy.linalg.solve on
    the full (n 2r)^2 matrix, rows D[k] / h^k), kept here as a reference; with ``condition``,
    also the matrix's 2-norm condition number."""
    times, values = np.asarray(times, float), np.asarray(values, float)
    n, nc = times.size - 1, 2 * r
    D = np.array([[math.perm(j, k) for j in range(nc)] for k in range(nc)], dtype=float)
    h = np.diff(times)
    A = np.zeros((n * nc, n * nc))
    b = np.zeros(n * nc)
    row = 0
    for i in range(n):
        A[row, i * nc], b[row] = 1.0, values[i]
        A[row + 1, i * nc:(i + 1) * nc], b[row + 1] = 1.0, values[i + 1]
        row += 2
    for i in range(n - 1):
        for k in range(1, nc - 1):
            A[row, i * nc:(i + 1) * nc] = D[k] / h[i] ** k
            A[row, (i + 1) * nc + k] = -math.factorial(k) / h[i + 1] ** k
            row += 1
    for k in range(1, r):
        A[row, k] = 1.0
        A[row + 1, (n - 1) * nc:n * nc] = D[k]
        row += 2
    coeffs = np.linalg.solve(A, b).reshape(n, nc)
    return (coeffs, float(np.linalg.cond(A))) if condition else coeffs


def _exact_jets(times, values, r, t_eval, order=6, dps=50):
    """Derivatives 0..order of the minimum-r-th-derivative spline at t_eval, solved and
    evaluated in mpmath with ``dps`` digits (the same collocation equations, exactly)."""
    mpmath.mp.dps = dps
    n, nc = len(times) - 1, 2 * r
    h = [mpmath.mpf(times[i + 1]) - mpmath.mpf(times[i]) for i in range(n)]
    A, b = mpmath.zeros(n * nc, n * nc), mpmath.zeros(n * nc, 1)
    row = 0
    for i in range(n):
        A[row, i * nc], b[row] = 1, values[i]
        for j in range(nc):
            A[row + 1, i * nc + j] = 1
        b[row + 1] = values[i + 1]
        row += 2
    for i in range(n - 1):
        q = mpmath.sqrt(h[i + 1] / h[i])
        for k in range(1, nc - 1):
            for j in range(k, nc):
                A[row, i * nc + j] = math.comb(j, k) * q ** k
            A[row, (i + 1) * nc + k] = -q ** (-k)
            row += 1
    for k in range(1, r):
        A[row, k] = 1
        for j in range(k, nc):
            A[row + 1, (n - 1) * nc + j] = math.comb(j, k)
        row += 2
    x = mpmath.lu_solve(A, b)
    out = np.zeros((len(t_eval), order + 1))
    for a, t in enumerate(t_eval):
        i = min(int(np.searchsorted(times, t, side="right")) - 1, n - 1)
        tau = (mpmath.mpf(float(t)) - times[i]) / h[i]
        for k in range(order + 1):
            s = sum(x[i * nc + j] * math.perm(j, k) * tau ** (j - k) for j in range(k, nc))
            out[a, k] = float(s / h[i] ** k)
    return out


def _jet_error(coeffs, times, exact, t_eval):
    """Largest error of derivatives 0..6, each relative to that derivative's largest value."""
    J = _eval_pieces(np.asarray(coeffs)[None], np.asarray(times, float), t_eval, 6)[..., 0]
    return max(np.abs(J[:, k] - exact[:, k]).max() / np.abs(exact[:, k]).max() for k in range(7))


def _jet_rounding(coeffs, times, exact):
    """The bound on :func:`_jet_error` of a spline whose coefficients are at their own rounding
    (each within a few eps of the exact one's): the k-th derivative of a piece sums the terms
    j!/(j-k)! c_j tau^(j-k) / h^k by Horner (2 operations per coefficient, a third for the
    coefficient's own rounding), so roundoff(3 nc) of the sum of their sizes, relative to that
    derivative's largest value; the worst derivative."""
    c = np.asarray(coeffs, dtype=float)
    nc, h = c.shape[1], np.diff(np.asarray(times, dtype=float))
    worst = 0.0
    for k in range(7):
        perm = np.array([math.perm(j, k) if j >= k else 0 for j in range(nc)], dtype=float)
        worst = max(worst, float(((np.abs(c) * perm).sum(axis=1) / h ** k).max() / np.abs(exact[:, k]).max()))
    return roundoff(3 * nc) * worst


@pytest.mark.parametrize("r, h, dps", [
    (4, [1.0, 1.3, 0.7, 1.1], 50),
    (7, [1.0, 1.3, 0.7, 1.1], 50),
    (7, [1.0, 1e-2, 1.0, 1e-2, 1.0, 1e-2], 50),     # uneven: the dense solve was 34 % off here
    (7, [1.0, 1.3, 1e-6, 0.8], 120),                # one short segment
    (7, [1.0, 1.0, 1e-3], 100),                     # a short last segment: the dense solve was 100 % off
], ids=["r4-even", "r7-even", "r7-alternating-1e-2", "r7-short-1e-6", "r7-short-end"])
def test_banded_solve_matches_the_exact_spline(r, h, dps):
    """Against an mpmath solve of the same equations (50 digits): the banded solve with
    extended-precision refinement is at the rounding of the coefficients themselves (measured
    7.6e-13 at worst; the float coefficients of the exact spline err by about as much): the
    bound of that rounding, :func:`_jet_rounding` (1e-12 to 2e-10 on these cases)."""
    times = np.concatenate([[0.0], np.cumsum(h)])
    values = np.sin(np.arange(times.size) * 1.0)
    t_eval = np.sort(np.concatenate([np.linspace(0, times[-1], 80),
                                     np.linspace(times[2], times[3], 20)]))   # the short one, too
    exact = _exact_jets(times, values, r, t_eval, dps=dps)
    coeffs = min_derivative_spline(times, values, r)
    assert _jet_error(coeffs, times, exact, t_eval) < _jet_rounding(coeffs, times, exact)


@pytest.mark.parametrize("r", [1, 2, 3, 4, 7])
def test_banded_solve_equals_the_dense_solve_on_small_even_cases(r):
    """Where the dense solve is accurate itself (a few even knots), the two give the same
    spline: derivatives 0..6 on a grid, each relative to its largest value, agree within the
    dense solve's own error. LU with partial pivoting is backward stable, so its solution's
    relative error is at most about kappa(A)·eps (kappa the collocation matrix's condition,
    computed per case); the banded solve is accurate to its jets' rounding (the test above
    against mpmath), far below. Measured: 0, 1e-15, 5e-15, 1.2e-12 for r = 1..4 and 1.9e-9 for
    r = 7 (the dense solve errs by up to 5e-9 against mpmath there, the banded by 1e-13)."""
    rng = np.random.default_rng(r)
    for n in (1, 2, 3, 5, 10):
        times = np.concatenate([[0.0], np.cumsum(rng.uniform(0.3, 2.0, n))])
        values = rng.normal(size=n + 1)
        t_eval = np.linspace(0, times[-1], 400)
        dense, kappa = _dense_min_derivative_spline(times, values, r, condition=True)
        J = [_eval_pieces(c[None], times, t_eval, 6)[..., 0] for c in (dense, min_derivative_spline(times, values, r))]
        bound = 10.0 * kappa * EPS  # the backward-stable solve's forward error, with the probabilistic model's 10
        for k in range(min(7, 2 * r)):                # derivatives beyond 2r - 1 vanish in both
            assert np.abs(J[1][:, k] - J[0][:, k]).max() <= bound * np.abs(J[0][:, k]).max(), (r, n, k, kappa)


def test_too_uneven_times_are_refused_not_solved_wrong():
    """1 ms, 1 s, 1 ms with r = 7: neither the banded solve nor its time reversal converges
    (the dense solve returned derivatives 37 % off, silently); it is refused, naming the fix."""
    times = np.array([0.0, 1e-3, 1.001, 1.002])
    values = np.array([0.0, 1.0, -1.0, 0.5])
    with pytest.raises(hl.InvalidInputError, match=r"cannot be computed accurately .* too uneven .*neighbours differ by up to 1e\+03x.*space them more evenly"):
        min_derivative_spline(times, values, 7)


def test_two_thousand_waypoints_no_longer_crash():
    """2,000 waypoints killed the process (segmentation fault in the dense solve, 6 GB); the
    banded solve takes about 0.1 s and passes through every point with C^6 joins."""
    rng = np.random.default_rng(5)
    P = np.cumsum(rng.uniform(0.5, 1.5, size=(2000, 3)), axis=0)
    t0 = time.perf_counter()
    w = Waypoints(P)
    assert time.perf_counter() - t0 < 20.0          # generous: 2 shared cores; measured 0.05-0.2 s
    D = w.derivatives(np.array(w.times), 6)
    # at a knot the piece's first coefficient (the last knot: the last piece's sum at tau = 1), at the
    # coefficients' rounding: roundoff(3 nc) of the largest sum of a piece's coefficients (measured: equal)
    c = np.asarray(w._stack)[:3]
    np.testing.assert_allclose(D[:, 0, :3], P, rtol=0, atol=roundoff(3 * c.shape[-1], scale=float(np.abs(c).sum(axis=-1).max())))
    knots = np.array(w.times)[1:-1]
    a, b = w.derivatives(knots - 1e-9, 6), w.derivatives(knots + 1e-9, 6)
    assert np.abs(a - b).max() < 1e-5 * (1 + np.abs(a).max())
    assert np.all(np.isfinite(w.c_form()[1]))


def test_sizes_that_do_not_fit_in_memory_are_refused_before_allocating(monkeypatch):
    # the estimate is linear in n: 5.4 kB per waypoint for r = 7 (measured with tracemalloc)
    est = traj.spline_memory_estimate
    assert est(10**5) < 2**30 and abs(est(2 * 10**5) - 2 * est(10**5)) < 2**21
    monkeypatch.setattr(traj, "_available_memory", lambda: 100 * 2**20)
    n = 50_000                                       # about 0.3 GiB > 100 MiB
    with pytest.raises(hl.InvalidInputError, match=r"50000 waypoints need about 0\.\d GiB .* only 0\.1 GiB .*available; thin the waypoints or split"):
        Waypoints(np.column_stack([np.arange(n, dtype=float), np.zeros(n), np.zeros(n)]))
    Waypoints(np.column_stack([np.arange(500.0), np.zeros(500), np.zeros(500)]))   # small: fine
