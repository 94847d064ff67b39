"""The 19-dimensional state, its named views, rotations and validation.

State layout (paper Table 1, ``CONVENTIONS.md``), float64::

    x[0:4]   q = (q0, q1, q2, q3)  unit quaternion, scalar first; R(q) maps body to world
    x[4:7]   Omega_B               drone angular velocity, body frame        [rad/s]
    x[7:10]  x_L                   load position, world frame                [m]
    x[10:13] v_L                   load velocity, world frame                [m/s]
    x[13:16] p                     unit vector drone -> load, world frame (p = -e3 at rest)
    x[16:19] omega                 cable angular velocity, world frame, (p, omega) = 0 [rad/s]

Each part has a named slice, written once here (:data:`SLICES` maps the names to the same
objects): ``x[QUAT]``, ``x[OMEGA_B]``, ``x[X_L]``, ``x[V_L]``, ``x[CABLE]`` (p), ``x[OMEGA]``, and
the horizontal parts ``x[CABLE_XY]`` (p1, p2) and ``x[OMEGA_XY]`` (omega1, omega2). (q and p are ``QUAT`` and ``CABLE``, not ``Q`` and ``P``: those names are the
LQR weights and the vehicle's parameters in the laws and loops.) The input u = [f, M1, M2, M3]
has ``u[MOMENTS]`` (M1, M2, M3), and the external forces F = [F_L, F_B] (6,), N, world frame (the
compiled flight's force record, one row a sample) ``F[F_LOAD]`` and ``F[F_DRONE]``.

Batches put the sample axis first: ``(N, 19)``.  The drone position is ``x_B = x_L - l p``
(eq. 7).  Yaw is the Z angle of the Z-Y-X Euler sequence,
``psi = atan2(2 (q0 q3 + q1 q2), 1 - 2 (q2^2 + q3^2))``.

The functions here are written with plain arithmetic so that they serve numbers (floats or
NumPy arrays of any shape, component-wise) and symbols (SymEngine) alike.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hierlin.constraints import STATE_MAX
from hierlin.errors import InvalidInputError

__all__ = [
    "STATE_DIM",
    "INPUT_DIM",
    "SLICES",
    "QUAT",
    "OMEGA_B",
    "X_L",
    "V_L",
    "CABLE",
    "OMEGA",
    "CABLE_XY",
    "OMEGA_XY",
    "MOMENTS",
    "F_LOAD",
    "F_DRONE",
    "StateView",
    "paper_initial_state",
    "hover_state",
    "quat_to_rot",
    "rot_to_quat",
    "yaw_of_quat",
    "validate_state",
    "normalize_state",
    "validate_input",
    "as_float_array",
]

STATE_DIM = 19
INPUT_DIM = 4

#: Where each part of the state lives (the layout above); the only place the positions are written.
QUAT = slice(0, 4)
OMEGA_B = slice(4, 7)
X_L = slice(7, 10)
V_L = slice(10, 13)
CABLE = slice(13, 16)
OMEGA = slice(16, 19)
#: The horizontal (first two, world x and y) components of p and omega.
CABLE_XY = slice(CABLE.start, CABLE.start + 2)
OMEGA_XY = slice(OMEGA.start, OMEGA.start + 2)

#: The moments (M1, M2, M3) of an input u = [f, M1, M2, M3].
MOMENTS = slice(1, INPUT_DIM)

#: The load's and the drone's force in the external forces F = [F_L, F_B] (6,).
F_LOAD = slice(0, 3)
F_DRONE = slice(3, 6)

#: The parts of the state by name (:class:`StateView`'s attributes): the slices above.
SLICES = {"q": QUAT, "Omega_B": OMEGA_B, "x_L": X_L, "v_L": V_L, "p": CABLE, "omega": OMEGA}

#: Default tolerance of the manifold checks (|‖q‖ - 1|, |‖p‖ - 1|, |(p, omega)| / (1 + ‖omega‖)).
MANIFOLD_TOL = 1e-9


@dataclass(frozen=True)
class StateView:
    """Named, read-only views on a state array of shape ``(19,)`` or ``(N, 19)``.

    Parameters
    ----------
    x : array_like, (19,) or (N, 19)
        The state(s) in the layout [q, Omega_B, x_L, v_L, p, omega]; read, never modified
        (the views are read-only).

    Examples
    --------
    >>> s = StateView(paper_initial_state())
    >>> s.p
    array([ 0.,  0., -1.])
    """

    x: np.ndarray

    def __getattr__(self, name):
        try:
            sl = SLICES[name]
        except KeyError:
            raise AttributeError(name) from None
        view = np.asarray(self.x)[..., sl]
        view = view.view()
        view.flags.writeable = False
        return view

    def drone_position(self, l: float) -> np.ndarray:
        """x_B = x_L - l p (eq. 7), in m."""
        return self.x_L - l * self.p


def paper_initial_state() -> np.ndarray:
    """The paper's initial state, eq. (18): drone level at rest, load hanging at the origin.

    Returns
    -------
    numpy.ndarray, shape (19,)
        q = (1, 0, 0, 0), Omega_B = 0, x_L = 0, v_L = 0, p = (0, 0, -1), omega = 0.
    """
    return hover_state(np.zeros(3))


def hover_state(x_L, yaw: float = 0.0) -> np.ndarray:
    """A state at rest with the load hanging straight below the drone.

    Parameters
    ----------
    x_L : array_like, shape (3,)
        Load position in m (world frame).
    yaw : float
        Yaw angle psi of the drone in rad.

    Returns
    -------
    numpy.ndarray, shape (19,)
    """
    x_L = np.asarray(x_L, dtype=float)
    if x_L.shape != (3,) or not np.all(np.isfinite(x_L)):
        raise InvalidInputError(f"x_L must be a finite array of shape (3,); got {x_L!r}")
    x = np.zeros(STATE_DIM)
    x[0] = np.cos(yaw / 2)
    x[3] = np.sin(yaw / 2)
    x[X_L] = x_L
    x[CABLE] = (0.0, 0.0, -1.0)
    return x


def quat_to_rot(q0, q1, q2, q3):
    """Rotation matrix R(q) (body to world) of a unit quaternion, scalar first.

    Works component-wise on floats, arrays or symbols and returns a 3x3 nested list, so the
    same formula serves the numeric dynamics and the symbolic engine.

    Parameters
    ----------
    q0, q1, q2, q3 : float, array or symbol
        The quaternion components, scalar first.
    """
    return [
        [1 - 2 * (q2 * q2 + q3 * q3), 2 * (q1 * q2 - q0 * q3), 2 * (q1 * q3 + q0 * q2)],
        [2 * (q1 * q2 + q0 * q3), 1 - 2 * (q1 * q1 + q3 * q3), 2 * (q2 * q3 - q0 * q1)],
        [2 * (q1 * q3 - q0 * q2), 2 * (q2 * q3 + q0 * q1), 1 - 2 * (q1 * q1 + q2 * q2)],
    ]


def yaw_of_quat(q, atan2=np.arctan2):
    """Yaw psi = atan2(2 (q0 q3 + q1 q2), 1 - 2 (q2^2 + q3^2)) in rad (Z of Z-Y-X Euler).

    Parameters
    ----------
    q : array_like, shape (..., 4) or a sequence of four components
    atan2 : callable
        The two-argument arctangent to use (``symengine.atan2`` for symbols).
    """
    q0, q1, q2, q3 = (q[..., i] for i in range(4)) if isinstance(q, np.ndarray) else q
    return atan2(2 * (q0 * q3 + q1 * q2), 1 - 2 * (q2 * q2 + q3 * q3))


def rot_to_quat(R) -> np.ndarray:
    """Unit quaternion (scalar first, q0 >= 0) of rotation matrices.

    Uses the numerically stable branch choice of Shepperd's method.

    Parameters
    ----------
    R : array_like, shape (..., 3, 3)
        Rotation matrices (body to world).

    Returns
    -------
    numpy.ndarray, shape (..., 4)
    """
    R = np.asarray(R, dtype=float)
    if R.shape[-2:] != (3, 3):
        raise InvalidInputError(f"R must have shape (..., 3, 3); got shape {R.shape}")
    flat = R.reshape(-1, 3, 3)
    # all matrices at once (the same operations, element by element, as one matrix at a time:
    # the same bits): each row takes the branch of its largest of (trace, R11, R22, R33)
    M = {(i, j): flat[:, i, j] for i in range(3) for j in range(3)}
    tr = M[0, 0] + M[1, 1] + M[2, 2]
    branch = np.argmax(np.stack([tr, M[0, 0], M[1, 1], M[2, 2]], axis=-1), axis=-1)
    out = np.empty((flat.shape[0], 4))
    for i in range(4):
        rows = np.nonzero(branch == i)[0]
        if rows.size == 0:
            continue
        m = {ij: v[rows] for ij, v in M.items()}
        if i == 0:
            s = 2.0 * np.sqrt(1.0 + tr[rows])
            q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
        elif i == 1:
            s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
            q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
        elif i == 2:
            s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
            q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
        else:
            s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
            q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
        q = np.stack(q, axis=-1)
        out[rows] = np.where((q[:, 0] >= 0)[:, None], q, -q)
    return out.reshape(R.shape[:-2] + (4,))


def as_float_array(value, name: str) -> np.ndarray:
    """``value`` as a float64 array, or an :class:`~hierlin.errors.InvalidInputError` naming it.

    Parameters
    ----------
    value : array_like
        Real numbers (floats or integers, any shape); booleans, objects and strings are refused.
    name : str
        The argument's name, for the message.

    Returns
    -------
    numpy.ndarray
        float64 (the input itself when it is already a float64 array).
    """
    try:
        arr = np.asarray(value)
    except Exception as exc:  # pragma: no cover - numpy raises many types here
        raise InvalidInputError(f"{name} must be an array of floats; got {value!r}") from exc
    if arr.dtype == object or not (
        np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)
    ):
        raise InvalidInputError(
            f"{name} must hold real numbers (float64); got dtype {arr.dtype}. "
            "Pass a numeric array, e.g. np.asarray(x, dtype=float)."
        )
    return arr.astype(float, copy=False)


#: With ``normalize=True``, how far from the manifold a state may be and still be projected
#: onto it (|‖q‖ - 1|, |‖p‖ - 1| and |(p, omega)| / (1 + ‖omega‖)); beyond it is an error.
NORMALIZE_TOL = 0.1


def normalize_state(x) -> np.ndarray:
    """A new state with q and p scaled to unit norm and omega's component along p removed."""
    x = np.array(x, dtype=float)
    x[..., QUAT] /= np.linalg.norm(x[..., QUAT], axis=-1, keepdims=True)
    x[..., CABLE] /= np.linalg.norm(x[..., CABLE], axis=-1, keepdims=True)
    p, w = x[..., CABLE], x[..., OMEGA]
    x[..., OMEGA] = w - np.sum(p * w, axis=-1, keepdims=True) * p
    return x


def validate_state(x, name: str = "x", *, tol: float = MANIFOLD_TOL,
                   normalize: bool = False) -> np.ndarray:
    """Check a state (19,) or batch (N, 19) and return it as a float64 array (never a view
    that the caller could see changed; the input is not modified).

    Checks: shape, finite entries of magnitude at most :data:`STATE_MAX` (1e12, SI units),
    | ‖q‖ - 1 | <= tol, | ‖p‖ - 1 | <= tol and |(p, omega)| <= tol (1 + ‖omega‖), tol = 1e-9
    by default.

    Parameters
    ----------
    x : array_like, (19,) or (N, 19)
    name : str
        The argument's name, used in error messages.
    tol : float
        Manifold tolerance (default 1e-9).
    normalize : bool
        True (for states from an estimator: slightly non-unit quaternions): a state within
        :data:`NORMALIZE_TOL` (0.1) of the manifold is projected onto it (a new array, see
        :func:`normalize_state`) instead of refused; nothing is ever renormalized silently.

    Raises
    ------
    InvalidInputError
        Naming the argument, the offending value (and row for a batch) and the fix.
    """
    arr = as_float_array(x, name)
    if arr.ndim not in (1, 2) or arr.shape[-1] != STATE_DIM:
        raise InvalidInputError(
            f"{name} must have shape (19,) or (N, 19) with the layout [q, Omega_B, x_L, v_L, p, "
            f"omega]; got shape {arr.shape}"
        )
    batch = np.atleast_2d(arr)
    bad = ~np.all(np.isfinite(batch), axis=1)
    if normalize and not bad.any():
        checked = validate_state(arr, name, tol=NORMALIZE_TOL) if tol < NORMALIZE_TOL else arr
        return normalize_state(checked)
    if bad.any():
        k = int(np.argmax(bad))
        raise InvalidInputError(
            f"{name} contains NaN or Inf (row {k}: {batch[k].tolist()}); pass finite values"
        )
    huge = np.any(np.abs(batch) > STATE_MAX, axis=1)
    if huge.any():
        k = int(np.argmax(huge))
        j = int(np.argmax(np.abs(batch[k])))
        raise InvalidInputError(
            f"{name}{'' if arr.ndim == 1 else f'[{k}]'}[{j}] = {batch[k, j]:.3e} is beyond {STATE_MAX:.0e} "
            "(SI units): not a state of this vehicle; pass physical values")
    with np.errstate(over="ignore", invalid="ignore"):  # huge entries give inf: refused below
        return _check_manifold(arr, batch, name, tol)


def _check_manifold(arr, batch, name, tol):
    checks = (
        ("q", np.abs(np.linalg.norm(batch[:, QUAT], axis=1) - 1.0),
         "the quaternion q = x[0:4] must have unit norm; normalize it (or pass normalize=True)"),
        ("p", np.abs(np.linalg.norm(batch[:, CABLE], axis=1) - 1.0),
         "the cable direction p = x[13:16] must have unit norm; normalize it (or pass normalize=True)"),
        ("(p, omega)", np.abs(np.einsum("ij,ij->i", batch[:, CABLE], batch[:, OMEGA]))
         / (1.0 + np.linalg.norm(batch[:, OMEGA], axis=1)),
         "the cable angular velocity omega = x[16:19] must be orthogonal to p; "
         "remove its component along p"),
    )
    for label, err, fix in checks:
        err = np.where(np.isfinite(err), err, np.inf)
        if np.any(err > tol):
            k = int(np.argmax(err))
            what = f"|‖{label}‖ - 1|" if label in ("q", "p") else f"|{label}|"
            raise InvalidInputError(
                f"{name}{'' if arr.ndim == 1 else f'[{k}]'}: {what} = {err[k]:.3e} exceeds "
                f"tol = {tol:.1e}; {fix}"
            )
    return arr


def validate_input(u, name: str = "u") -> np.ndarray:
    """Check an input u = [f, M1, M2, M3] of shape (4,) or (N, 4); finite float64."""
    arr = as_float_array(u, name)
    if arr.ndim not in (1, 2) or arr.shape[-1] != INPUT_DIM:
        raise InvalidInputError(
            f"{name} must have shape (4,) or (N, 4) with the layout [f, M1, M2, M3]; "
            f"got shape {arr.shape}"
        )
    if not np.all(np.isfinite(arr)):
        raise InvalidInputError(f"{name} contains NaN or Inf ({arr.tolist()}); pass finite values")
    return arr


def position_yaw_outputs(t, x, reference, position: int) -> np.ndarray:
    """h = (z - z_d, x - x_d, y - y_d, psi - psi_d) (psi wrapped into (-pi, pi]), shape (K, 4),
    for states (K, n) whose quaternion is x[:, 0:4] and whose tracked position is
    x[:, position:position + 3] (the load for the quad-load, the body for the bare quadrotor)."""
    r = reference.derivatives(np.asarray(t, dtype=float), 0)[:, 0, :]
    p = x[:, position:position + 3]
    h = np.stack([p[:, 2] - r[:, 2], p[:, 0] - r[:, 0], p[:, 1] - r[:, 1],
                  yaw_of_quat(x[:, QUAT]) - r[:, 3]], axis=-1)
    h[:, 3] -= 2 * np.pi * np.floor(h[:, 3] / (2 * np.pi) + 0.5)
    return h
