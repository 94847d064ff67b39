"""Where the tests' small bounds come from.

Every bound below 1e-6 in tests/ is one of the names below (or says its derivation in a comment
on its line, starting ``# tol:``); ``tests/test_tolerances.py`` fails on a bare one. A bound is
derived from the method that produced the numbers — the float type, the operation count, the
integrator's rtol/atol, its number of steps and the horizon — never from what one machine's
rounding happened to give: NumPy picks SIMD paths at run time (AVX-512 SVML sin/cos/exp differ
from the scalar libm by a few ulp) and the kernels are built for the building CPU
(``HIERLIN_MARCH``), so two machines round differently, and a bound must cover any of them.

Rounding model. Two evaluations of the same real expressions in IEEE double (C and NumPy,
batched and scalar, SIMD and scalar, FMA or not) differ by rounding only. For n operations the
worst case is n·eps·κ (κ the condition number of the computation); the error of n independent
roundings grows like sqrt(n)·eps·κ (Higham & Mary, "A new approach to probabilistic rounding
error analysis", SIAM J. Sci. Comput. 41, 2019), which is the model used here, with a factor
10 for the constant of the probabilistic bound.

Integration model. An error-controlled integrator accepts a step only when its local error
estimate is below atol + rtol·|y|; in a contractive closed loop the global error is at most the
sum of the accepted local errors: n_steps·(atol + rtol·max|y|) (:func:`ode_bound`). A fixed-step
RK4 over a horizon T with step h has global error C·T·h⁴ (:func:`rk4_bound`).
"""
from __future__ import annotations

import math

import numpy as np

#: The unit roundoff of double: 2.22e-16.
EPS = float(np.finfo(np.float64).eps)

#: Operations of one evaluation of the paper's compiled law (the Saddle kernel's count,
#: ``HierarchicalController.kernel_operations``: 1,905; the bound rounds it up to 4,000 for the
#: other references' longer jets and the baselines).
LAW_OPERATIONS = 4000

#: Condition of the law's evaluation: v = F·(xi − xi_ref) sums six terms with LQR gains up to
#: 11.4 (``lqr_gain(6)``, Q = I, R = 1: 1, 4.4, 9.1, 11.4, 9.1, 4.4), so a relative rounding of
#: the jet is amplified by up to sum|F| ≈ 40 before the beta solve; 1e2 with the solve.
LAW_CONDITION = 100.0


def roundoff(n_ops: float, *, condition: float = 1.0, scale: float = 1.0) -> float:
    """The bound on the difference of two evaluations in double of the same ``n_ops``
    operations with condition ``condition``, for values of size ``scale``:
    10·sqrt(n_ops)·eps·condition·scale (the probabilistic model of the module docstring)."""
    return 10.0 * math.sqrt(n_ops) * EPS * condition * scale


#: Identities of a few operations (a norm, a projection, a product of unit quaternions,
#: one formula two ways): 10 operations, condition 10, values of order 1 -> 7e-14; rounded up.
FEW_OPS = 1e-13

#: The law evaluated two ways (C kernel and generated Python, batched and scalar, SIMD lanes
#: and scalar, compiled for another CPU), relative to max(1, |u|):
#: roundoff(LAW_OPERATIONS, condition=LAW_CONDITION) = 1.4e-11; rounded up.
LAW_ROUNDOFF = 1e-10


def ode_bound(rtol: float, atol: float, n_steps: int, scale: float) -> float:
    """The global error of an error-controlled integrator run: the sum of the local errors it
    accepted, n_steps·(atol + rtol·scale), ``scale`` the largest |y| of the run (a contractive
    closed loop does not amplify an earlier step's error; the exact closed loop here is linear
    and exponentially stable in the flat coordinates)."""
    return n_steps * (atol + rtol * scale)


def run_ode_bound(res, *, factor: float = 1.0) -> float:
    """:func:`ode_bound` of a :class:`hierlin.SimulationResult` of an ODE loop, from its own
    settings (rtol, atol), its step count and its largest state entry; ``factor`` for a
    difference of two such runs (2) or a quantity that is a fixed multiple of the state."""
    s = res.settings
    return factor * ode_bound(s["rtol"], s["atol"], max(int(res.n_steps), 1), float(np.abs(res.x).max()))


def rk4_bound(h: float, horizon: float, constant: float) -> float:
    """The global error of fixed-step RK4 with step ``h`` over ``horizon``: constant·horizon·h⁴,
    ``constant`` a bound on the fifth derivative's scale of the flown solution."""
    return constant * horizon * h**4


# --- closed loops: two runs that differ by rounding only ---

#: Operations of one right-hand side of the quad-load plant with its forces: the generated
#: ``hl_quadload_forced`` has 248 by count, the drag and wind of ``codegen/plant.c`` some 60,
#: an RK4 stage's combination 2 per state entry; rounded up.
PLANT_OPERATIONS = 500


def law_roundoff(u) -> float:
    """:data:`LAW_ROUNDOFF` as an absolute bound on the entries of ``u`` (a law's inputs, or
    any output of the law's evaluation): LAW_ROUNDOFF·max(1, max|u|)."""
    return LAW_ROUNDOFF * max(1.0, float(np.max(np.abs(u))))


def loop_roundoff(n_law: int, n_rhs: int, *, scale: float = 1.0) -> float:
    """The bound on the difference of two closed-loop runs that perform the same operations and
    differ by rounding only and take the same steps (the C flight and the Python RK4 loop of a
    sample-and-hold run; a batch's flight and the single one; not two error-controlled runs,
    whose steps move with the rounding: :func:`two_runs_ode_bound`): ``n_law`` evaluations of the law (:data:`LAW_OPERATIONS` each) and ``n_rhs`` of the
    plant (:data:`PLANT_OPERATIONS`), at :data:`LAW_CONDITION` (the law amplifies a state's
    rounding into the input that the plant carries into the state), for states of size
    ``scale``. The roundings of the steps add like independent ones: a contractive closed loop
    does not amplify an earlier step's (module docstring). The ODE loop evaluates the law in
    every right-hand side (n_law = n_rhs), the held loop once a period (n_law = n_steps)."""
    return roundoff(n_law * LAW_OPERATIONS + n_rhs * PLANT_OPERATIONS, condition=LAW_CONDITION, scale=scale)


def run_roundoff(res) -> float:
    """:func:`loop_roundoff` of a :class:`hierlin.SimulationResult`, from its own counts (a
    held loop's law once per period, the ODE loop's in every right-hand side) and
    max(1, max|x|)."""
    held = "sample-and-hold" in str(res.settings.get("integrator", ""))
    n_rhs = max(int(res.n_rhs), 1)
    return loop_roundoff(max(int(res.n_steps), 1) if held else n_rhs, n_rhs,
                         scale=max(1.0, float(np.abs(res.x).max())))


# --- two error-controlled runs ---

def two_runs_ode_bound(a, b) -> float:
    """The bound on the difference of two error-controlled ODE runs of the same closed loop that
    differ by rounding only (the law in C and in Python; the compiled DOP853 loop and SciPy's):
    each is within its :func:`run_ode_bound` of the exact solution, so their sum. Not
    :func:`run_roundoff`: a rounding-level change moves the error-controlled steps, and with them
    the local errors, by far more than the rounding (the planar system of
    tests/test_own_system.py: x0 moved by one ulp moves its SciPy run by 2.8e-10, 7 % of its
    run_roundoff; the Step flight of tests/test_sim_core.py: the compiled loop takes 133 steps
    where SciPy's takes 135, 4.5e-10 apart, 19 % of its run_roundoff)."""
    return run_ode_bound(a) + run_ode_bound(b)


# --- the stateful laws: their C step and their Python step ---

#: Operations of the robust law's own step beyond the compiled kernel its C and its Python share
#: (the measurement filter, the estimate's differences over the window and its 4 x 16 products,
#: the prediction's bookkeeping and Simpson average, the integrals, the limits), rounded up.
ROBUST_STEP_OPERATIONS = 2000


def robust_step_roundoff(n_steps: int, *, scale: float = 1.0) -> float:
    """The robust law stepped by its exported C and by its Python over ``n_steps`` instants (a
    relative bound on its inputs, or on what the inputs move, at ``scale``): both evaluate the
    same compiled kernel and the same C hold, so they differ in the step's own arithmetic only,
    roundoff(ROBUST_STEP_OPERATIONS, condition=LAW_CONDITION) a step; the law's state (integrals,
    estimates) carries each step's rounding on, and a stable filter adds them like independent
    roundings: sqrt(n_steps) of them. 3,000 steps (15 s at 200 Hz): 5.4e-10."""
    return math.sqrt(max(int(n_steps), 1)) * roundoff(ROBUST_STEP_OPERATIONS, condition=LAW_CONDITION, scale=scale)
