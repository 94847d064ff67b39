"""Singularity analysis (paper §3.3, §4): the monitors beta1 and det(beta2), and the four
physical conditions behind them, along an analytic closed-loop solution or along a reference.

The conditions, each nonzero at regular states (signs at hover in brackets):

* ``N1`` = x_Lz'' + g [> 0]: zero in free fall (the cable goes slack); det beta2 has N1^2.
* ``p3`` [< 0]: zero when the load is level with the drone; beta1 has p3.
* ``R33`` = R(3,3) [> 0]: zero when the thrust lies in the horizontal plane; det beta2 has
  R(3,3) in its numerator and, through the Z-Y-X yaw, powers of R11^2 + R21^2 in its
  denominator, so at pitch +-90 deg it blows up rather than vanishing.
* ``pRe3`` = (p, R e3) [< 0]: zero when the load is in the rotor plane; beta1 has it, and
  N2 = (m_B + m_L) N1 + l m_B (omega, omega) p3 = f p3 (p, R e3) (the appendix identity).

A trajectory is *regular* when every condition keeps its hover sign at every sample.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from hierlin._util import progress_bar
from hierlin.errors import InvalidInputError
from hierlin.quadload.analytic import analytic_solution
from hierlin.quadload.flatness import flat_to_state
from hierlin.quadload.params import QuadLoadParams
from hierlin.references.base import Saddle
from hierlin.quadload.state import quat_to_rot

__all__ = ["CONDITIONS", "CONDITION_TEXT", "SingularityReport", "physical_conditions", "first_failure",
           "check_trajectory", "check_reference", "check_transient", "free_fall_period",
           "period_sweep", "critical_period"]

#: The paper's four conditions (§3.3) and the two it misses: zero thrust (N2 = f p3 (p, R e3)
#: vanishes with f wherever layer 1 is regular: the appendix's "N2 = 0 => (p, R e3) = 0" holds
#: only for f != 0) and the yaw coordinate's own singularity R11^2 + R21^2 = 0 (pitch +-90 deg:
#: the Z-Y-X yaw angle is undefined, and det beta2 has R11^2 + R21^2 in its denominator).
CONDITIONS = ("N1", "p3", "R33", "pRe3", "thrust", "yaw")
#: The sign each condition has at hover.
HOVER_SIGN = {"N1": 1.0, "p3": -1.0, "R33": 1.0, "pRe3": -1.0, "thrust": 1.0, "yaw": 1.0}
CONDITION_TEXT = {
    "N1": "N1 = x_Lz'' + g = 0: the load falls freely (slack cable)",
    "p3": "p3 = 0: the load is level with the drone",
    "R33": "R(3,3) = 0: the thrust lies in the horizontal plane",
    "pRe3": "(p, R e3) = 0: the load is in the rotor plane",
    "thrust": "f = 0: zero thrust (N2 = f p3 (p, R e3) = 0; the moments are undetermined)",
    "yaw": "R(1,1)^2 + R(2,1)^2 = 0: pitch at +-90 deg, where the yaw angle is undefined",
}


def physical_conditions(x, N1, params: QuadLoadParams | None = None) -> dict:
    """The six conditions (:data:`CONDITIONS`) at states x (..., 19) given N1 = x_Lz'' + g (...).

    "thrust" is f / (m g), the thrust the closed loop needs there, from the load's vertical
    balance on the taut cable: (p, f R e3) = m N1 / p3 + m_B l |p'|^2 (eq. 2); "yaw" is
    sqrt(R11^2 + R21^2) = |cos(pitch)| (1 at hover; R(3,3) = cos(pitch) cos(roll) <= it).
    """
    P = params or QuadLoadParams()
    x = np.asarray(x, dtype=float)
    if x.ndim == 1 and np.ndim(N1) == 0:
        return _physical_conditions_one(x, N1, P)
    R = quat_to_rot(*np.moveaxis(x[..., 0:4], -1, 0))
    Re3 = np.stack([np.asarray(R[i][2], dtype=float) for i in range(3)], axis=-1)
    p = x[..., 13:16]
    N1 = np.asarray(N1, dtype=float)
    pRe3 = np.sum(p * Re3, axis=-1)
    pdot = np.cross(x[..., 16:19], p)
    with np.errstate(divide="ignore", invalid="ignore"):
        f = (P.m_total * N1 / p[..., 2] + P.m_B * P.l * np.sum(pdot * pdot, axis=-1)) / pRe3
    yaw = np.sqrt(np.asarray(R[0][0], dtype=float) ** 2 + np.asarray(R[1][0], dtype=float) ** 2)
    return {"N1": N1, "p3": p[..., 2].copy(), "R33": Re3[..., 2].copy(), "pRe3": pRe3,
            "thrust": f / (P.m_total * P.g), "yaw": yaw}


def _physical_conditions_one(x, N1, P) -> dict:
    """:func:`physical_conditions` at one state (a loop's monitors, at every control instant):
    the same operations in the same order on the state's floats, so the same floats (NumPy sums
    three entries left to right, squares by a product, and divides in IEEE arithmetic, as the
    np.float64 divisions here do), without the arrays' overhead."""
    q0, q1, q2, q3 = x[0:4].tolist()
    p0, p1, p2, w0, w1, w2 = x[13:19].tolist()
    R00, R10 = 1 - 2 * (q2 * q2 + q3 * q3), 2 * (q1 * q2 + q0 * q3)
    R02, R12, R22 = 2 * (q1 * q3 + q0 * q2), 2 * (q2 * q3 - q0 * q1), 1 - 2 * (q1 * q1 + q2 * q2)
    pRe3 = np.float64(p0 * R02 + p1 * R12 + p2 * R22)
    d0, d1, d2 = w1 * p2 - w2 * p1, w2 * p0 - w0 * p2, w0 * p1 - w1 * p0   # omega x p
    N1 = np.asarray(N1, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        f = (P.m_total * N1 / np.float64(p2) + P.m_B * P.l * (d0 * d0 + d1 * d1 + d2 * d2)) / pRe3
    return {"N1": N1, "p3": np.array(p2), "R33": np.array(R22), "pRe3": pRe3,
            "thrust": f / (P.m_total * P.g), "yaw": np.sqrt(np.float64(R00 * R00 + R10 * R10))}


@dataclass(frozen=True)
class SingularityReport:
    """Monitors and conditions along a trajectory.

    Attributes
    ----------
    t : numpy.ndarray, (K,)
    beta1, det_beta2 : numpy.ndarray, (K,)
        From the controller at the trajectory's states (NaN where a state is exactly singular).
    conditions : dict of numpy.ndarray
        N1, p3, R33, pRe3, thrust, yaw (see :data:`CONDITIONS`).
    tension : numpy.ndarray, (K,)
    regular : bool
    first_failure : tuple or None
        (time, condition name) of the first sample where a condition has left its hover sign.
    margins : dict
        min N1, max p3, min R33, max pRe3, min thrust (f / m g), min yaw (R11^2 + R21^2)
        over the trajectory.
    """

    t: np.ndarray
    beta1: np.ndarray
    det_beta2: np.ndarray
    conditions: dict
    tension: np.ndarray
    regular: bool
    first_failure: tuple | None
    margins: dict

    @property
    def condition(self) -> str | None:
        """Name of the condition met first, or None when regular."""
        return None if self.first_failure is None else self.first_failure[1]

    def describe(self) -> str:
        if self.regular:
            return "regular: every condition keeps its hover sign"
        t, c = self.first_failure
        return f"singular at t = {t:.4f} s: {CONDITION_TEXT[c]}"


def first_failure(t, conds) -> tuple | None:
    """(time, name) of the first sample where a condition of :data:`CONDITIONS` has left its
    hover sign (zero included), or None."""
    first = None
    for name in CONDITIONS:
        bad = conds[name] * HOVER_SIGN[name] <= 0
        if np.any(bad):
            k = int(np.argmax(bad))
            if first is None or t[k] < first[0]:
                first = (float(t[k]), name)
    return first


def _report(t, x, N1, tension, controller, params=None) -> SingularityReport:
    if params is None and controller is not None:
        params = controller.model.params
    conds = physical_conditions(x, N1, params)
    first = first_failure(t, conds)
    beta1 = np.full(len(t), np.nan)
    det2 = np.full(len(t), np.nan)
    if controller is not None:
        d = controller.evaluate_unchecked(t, x)
        with np.errstate(invalid="ignore"):
            beta1 = np.asarray(d.dets[0], dtype=float)
            det2 = np.asarray(d.dets[1], dtype=float)
    margins = {"min_N1": float(conds["N1"].min()), "max_p3": float(conds["p3"].max()),
               "min_R33": float(conds["R33"].min()), "max_pRe3": float(conds["pRe3"].max()),
               "min_thrust": float(conds["thrust"].min()), "min_yaw": float(conds["yaw"].min())}
    return SingularityReport(t=t, beta1=beta1, det_beta2=det2, conditions=conds,
                             tension=np.asarray(tension), regular=first is None,
                             first_failure=first, margins=margins)


def check_trajectory(t, x_L_derivs, psi_derivs, params=None, controller=None) -> SingularityReport:
    """Conditions along a trajectory given by its flat outputs (see :func:`flat_to_state`)."""
    fs = flat_to_state(x_L_derivs, psi_derivs, params, t=t)
    return _report(np.asarray(t, dtype=float), fs.x, fs.N1, fs.tension, controller, params)


def check_reference(reference, params: QuadLoadParams | None = None, *, t=None,
                    n_samples: int = 2001, controller=None) -> SingularityReport:
    """Conditions along the reference itself (the closed loop started on it, xi = 0).

    Parameters
    ----------
    reference : Reference
    params : QuadLoadParams, optional
    t : array_like, optional
        Sample times; default one period of a periodic reference (``reference.period``),
        ``n_samples`` points.
    controller : HierarchicalController, optional
        When given, beta1 and det beta2 are evaluated too (the controller's reference should be
        ``reference``).
    """
    if t is None:
        period = getattr(reference, "period", None)
        if period is None:
            raise InvalidInputError("t is required for a reference without a period")
        t = np.linspace(0.0, period, n_samples)
    t = np.asarray(t, dtype=float)
    D = reference.derivatives(t, 6)
    return check_trajectory(t, D[:, :, 0:3], D[:, 0:3, 3], params, controller)


def check_transient(controller, x0, t) -> SingularityReport:
    """Conditions along the analytic closed-loop solution from x0 (no simulation)."""
    a = analytic_solution(controller, x0, np.asarray(t, dtype=float))
    return _report(a.t, a.x, a.flat.N1, a.flat.tension, controller)


def free_fall_period(amplitude: float = 2.0, g: float = 9.81) -> float:
    """T* = sqrt(8 pi^2 a / g) (= sqrt(32 pi^2 / g) for a = 2 m): the period at which the
    saddle's vertical acceleration -a (4 pi / T)^2 cos(4 pi t / T) reaches -g."""
    return float(np.sqrt(16 * np.pi**2 * amplitude / g))


def period_sweep(periods, params: QuadLoadParams | None = None, *, n_samples: int = 2001,
                 saddle_kwargs: dict | None = None, progress: bool = False) -> list:
    """Regularity along the saddle reference (the closed loop started on it) over one cycle for
    each period.

    Returns
    -------
    list of dict
        ``{"T", "regular", "condition", "t_first", "margins"}`` per period.
    """
    out = []
    periods = list(periods)
    bar = progress_bar(progress, len(periods), unit="period")
    for T in periods:
        rep = check_reference(Saddle(period=float(T), **(saddle_kwargs or {})), params, n_samples=n_samples)
        out.append({"T": float(T), "regular": rep.regular, "condition": rep.condition,
                    "t_first": None if rep.first_failure is None else rep.first_failure[0],
                    "margins": rep.margins})
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    return out


def critical_period(params: QuadLoadParams | None = None, *, lo: float = 4.0, hi: float = 8.0,
                    tol: float = 1e-3, n_samples: int = 2001, saddle_kwargs: dict | None = None):
    """The smallest period for which the saddle is regular along the reference (5.947 s for the
    default vehicle: R(3,3) = 0 below it), by bisection to ``tol`` s. From eq. (18) the run
    needs more (6.203 s): :func:`hierlin.studies.certify.certify` with ``x0`` reports both.

    Returns
    -------
    (T_c, condition) : (float, str)
        T_c: regular at T_c (within tol of the boundary); condition: the one met just below.
    """
    def regular(T):
        return check_reference(Saddle(period=T, **(saddle_kwargs or {})), params, n_samples=n_samples)

    r_lo, r_hi = regular(lo), regular(hi)
    if r_lo.regular or not r_hi.regular:
        raise InvalidInputError(f"bisection needs a singular period lo and a regular period hi; got "
                                f"lo = {lo} ({'regular' if r_lo.regular else 'singular'}), hi = {hi} "
                                f"({'regular' if r_hi.regular else 'singular'})")
    cond = r_lo.condition
    while hi - lo > tol:
        mid = 0.5 * (lo + hi)
        rep = regular(mid)
        if rep.regular:
            hi = mid
        else:
            lo, cond = mid, rep.condition
    return hi, cond
