"""The flight envelope of a trajectory: its metrics (the singular conditions' margins, tilt,
tension, thrust, moments, swing) and the violations of actuator, tilt, tension and rotor limits,
as plain functions of sampled arrays. :func:`hierlin.studies.certify.certify`,
:func:`hierlin.studies.tune.tune` and the supervised law's capture test
(:mod:`hierlin.control.supervised`) score a closed-form transient with them; it sits with the
model, below the laws and the studies that read it.

State x in R^19 = [q (4, scalar first), Omega_B (3, body), x_L (3), v_L (3), p (3, unit),
omega (3, (p, omega) = 0)]; input u = [f, M1, M2, M3] (N, N m).
"""

from __future__ import annotations

import numpy as np

from hierlin.quadload.params import QuadLoadParams
from hierlin.quadload.singularity import first_failure, physical_conditions

__all__ = ["limit_violations", "trajectory_metrics"]


def trajectory_metrics(t, x, u, tension, N1, params: QuadLoadParams | None = None, *, limits=None,
                       max_tilt: float | None = None, min_tension: float | None = None, rotors=None) -> dict:
    """Margins and peaks along a trajectory (arrays over samples), and where it leaves the
    vehicle's limits when any is given (:func:`limit_violations`).

    Returns
    -------
    dict
        min_N1 [m/s^2], max_p3, min_R33, max_pRe3, min_thrust (f / m g), min_yaw
        (sqrt(R11^2 + R21^2)), min_tension [N], max_thrust [N],
        max_abs_moment [N m] (3), max_tilt_deg, max_swing_deg, regular, first_failure
        ((t, condition) or None), violations (list of (t, quantity, value, limit)).
    """
    t = np.asarray(t, dtype=float)
    c = physical_conditions(x, N1, params)
    first = first_failure(t, c)
    tension = np.asarray(tension, dtype=float)
    if np.any(tension <= 0):
        k = int(np.argmax(tension <= 0))
        if first is None or t[k] < first[0]:
            first = (float(t[k]), "tension")
    tilt = np.degrees(np.arccos(np.clip(c["R33"], -1, 1)))
    violations = limit_violations(t, u, tilt, tension, limits=limits, max_tilt=max_tilt, min_tension=min_tension,
                                  rotors=rotors)
    return {
        "min_N1": float(c["N1"].min()), "max_p3": float(c["p3"].max()),
        "min_R33": float(c["R33"].min()), "max_pRe3": float(c["pRe3"].max()),
        "min_thrust": float(c["thrust"].min()), "min_yaw": float(c["yaw"].min()),
        "min_tension": float(tension.min()), "max_thrust": float(np.max(u[:, 0])),
        "max_abs_moment": np.max(np.abs(u[:, 1:4]), axis=0).tolist(),
        "max_tilt_deg": float(tilt.max()),
        "max_swing_deg": float(np.degrees(np.arccos(np.clip(-x[:, 15], -1, 1))).max()),
        "regular": first is None, "first_failure": first, "violations": violations,
    }


def limit_violations(t, u, tilt_deg, tension, *, limits=None, max_tilt=None, min_tension=None, rotors=None) -> list:
    """Where a trajectory leaves the vehicle's limits: for each quantity the first sample that
    does, as (t, quantity, value, limit), sorted by time (empty: flyable within them).

    Parameters
    ----------
    t : numpy.ndarray, shape (K,)
    u : numpy.ndarray, shape (K, 4)
        [f, M1, M2, M3] in N and N m.
    tilt_deg : numpy.ndarray, shape (K,)
        Angle of R e3 from vertical in degrees.
    tension : numpy.ndarray, shape (K,)
        Cable tension in N.
    limits : ActuatorLimits, optional
        f in [f_min, f_max], |M_i| <= M_max[i].
    max_tilt : float, optional
        Largest tilt in degrees.
    min_tension : float, optional
        Smallest cable tension in N.
    rotors : (RotorLayout, RotorLimits), optional
        The rotor thrusts A^-1 u (:meth:`hierlin.vehicles.rotors.RotorLayout.thrusts`) within
        [t_min, t_max], rotor by rotor.

    Returns
    -------
    list of tuple
    """
    t, u = np.asarray(t, dtype=float), np.asarray(u, dtype=float)
    checks = []  # (quantity, values, limit, exceeded mask)
    if limits is not None:
        checks.append(("thrust f [N] above f_max", u[:, 0], limits.f_max, u[:, 0] > limits.f_max))
        checks.append(("thrust f [N] below f_min", u[:, 0], limits.f_min, u[:, 0] < limits.f_min))
        for i, m in enumerate(limits.M_max):
            checks.append((f"|M{i + 1}| [N m] above M_max[{i}]", np.abs(u[:, 1 + i]), m, np.abs(u[:, 1 + i]) > m))
    if rotors is not None:
        layout, rl = rotors
        thrusts = layout.thrusts(u)
        for i in range(4):
            ti = thrusts[:, i]
            checks.append((f"rotor {i + 1} thrust [N] above t_max", ti, rl.t_max, ti > rl.t_max))
            checks.append((f"rotor {i + 1} thrust [N] below t_min", ti, rl.t_min, ti < rl.t_min))
    if max_tilt is not None:
        tilt = np.asarray(tilt_deg, dtype=float)
        checks.append(("tilt [deg] above max_tilt", tilt, max_tilt, tilt > max_tilt))
    if min_tension is not None:
        ten = np.asarray(tension, dtype=float)
        checks.append(("cable tension [N] below min_tension", ten, min_tension, ten < min_tension))
    out = []
    for quantity, values, limit, bad in checks:
        bad = bad | ~np.isfinite(values)
        if bad.any():
            k = int(np.argmax(bad))
            out.append((float(t[k]), quantity, float(values[k]), float(limit)))
    return sorted(out)
