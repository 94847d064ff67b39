"""C forms of references: a kind and a parameter vector that the compiled kernels evaluate in
C, so that no reference needs a call back into Python (the compiled closed loop cannot make one).

A reference's :meth:`~hierlin.references.base.Reference.c_form` returns ``(kind, rp)``, or None
when it has no C form (a user's reference: its jet is then computed in Python and passed to the
kernel, and the compiled closed loop refuses it). The C function
``hl_reference(kind, rp, t, K, ref)`` (``hierlin/codegen/reference.c``) writes
``ref[4 * k + c]`` = k-th time derivative of column c of (x_d, y_d, z_d, psi_d), k = 0..K, in
m and rad (per s^k). The layouts of ``rp`` (float64), kind by kind:

``SADDLE`` (1)
    ``[period, radius, amplitude, offset]`` (:class:`~hierlin.references.base.Saddle`).
``HOVER`` (2)
    ``[x, y, z, yaw]`` (:class:`~hierlin.references.base.Hover`).
``SINUSOIDS`` (3)
    per column c = 0..3: ``[offset_c, n_c, (amplitude, rate, phase) * n_c]``; column c is
    offset_c + sum of amplitude cos(rate t + phase) (rate in rad/s, phase in rad). Built by
    :func:`sinusoids_c_form`.
``PIECEWISE_POLYNOMIAL`` (4)
    ``[shift, n, nc, t_0..t_n, coefficients of column 0, ..., of column 3]``, each column's
    coefficients an (n, nc) array row by row: segment i is sum_j c[i, j] tau^j with
    tau = (t - shift - t_i) / (t_{i+1} - t_i), held constant (derivatives >= 1 zero) outside
    [t_0, t_n]. Built by :func:`piecewise_polynomial_c_form`.

Kind 0 (``JET_FROM_PYTHON``) is reserved: no C form, the jet comes from Python.
"""

from __future__ import annotations

import enum

import numpy as np

from hierlin.errors import InvalidInputError

__all__ = ["ReferenceKind", "sinusoids_c_form", "piecewise_polynomial_c_form", "missing_c_form"]


class ReferenceKind(enum.IntEnum):
    """The reference kinds ``hl_reference`` evaluates (the module docstring gives each
    parameter layout)."""

    JET_FROM_PYTHON = 0
    SADDLE = 1
    HOVER = 2
    SINUSOIDS = 3
    PIECEWISE_POLYNOMIAL = 4


def missing_c_form(reference, who: str) -> str | None:
    """Why ``who`` (a compiled loop) cannot evaluate ``reference`` in C, or None when it has a
    C form: the one message the compiled loops give.

    Parameters
    ----------
    reference : Reference
    who : str
        The loop, as the message names it (e.g. "integrator='compiled'").

    Returns
    -------
    str or None
    """
    c_form = getattr(reference, "c_form", None)
    if c_form is not None and c_form() is not None:
        return None
    return (f"{who} evaluates the reference in C; {type(reference).__name__} has no C form "
            "(implement c_form(), see docs/contracts.md)")


def _finite_array(name, values, ndim) -> np.ndarray:
    arr = np.asarray(values, dtype=float)
    if arr.ndim != ndim or not np.all(np.isfinite(arr)):
        raise InvalidInputError(f"{name} must be a finite {ndim}-dimensional array; got shape {arr.shape}")
    return arr


def sinusoids_c_form(columns) -> tuple[int, np.ndarray]:
    """The C form of a sum of sinusoids per column.

    Parameters
    ----------
    columns : sequence of 4 pairs ``(offset, terms)``
        One pair per column (x_d, y_d, z_d, psi_d): the constant ``offset`` (m or rad) and
        ``terms``, a sequence of ``(amplitude, rate, phase)``, each adding
        amplitude cos(rate t + phase).

    Returns
    -------
    (int, numpy.ndarray)
        ``(ReferenceKind.SINUSOIDS, rp)``.
    """
    columns = list(columns)
    if len(columns) != 4:
        raise InvalidInputError(f"columns must hold 4 (offset, terms) pairs; got {len(columns)}")
    rp = []
    for c, (offset, terms) in enumerate(columns):
        terms = _finite_array(f"columns[{c}] terms", terms, 2) if len(terms) else np.zeros((0, 3))
        if terms.shape[1] != 3:
            raise InvalidInputError(f"columns[{c}] terms must be (amplitude, rate, phase) triples")
        rp += [float(offset), float(len(terms)), *terms.ravel().tolist()]
    rp = np.array(rp)
    if not np.all(np.isfinite(rp)):
        raise InvalidInputError("the offsets of a sinusoid C form must be finite")
    return int(ReferenceKind.SINUSOIDS), rp


def piecewise_polynomial_c_form(times, coeffs, shift: float = 0.0) -> tuple[int, np.ndarray]:
    """The C form of a piecewise polynomial per column (the representation of
    :class:`~hierlin.references.trajectories.Waypoints`).

    Parameters
    ----------
    times : array_like, (n + 1,)
        Strictly increasing knot times in s.
    coeffs : sequence of 4 arrays, each (n, nc)
        Per column, segment i is sum_j coeffs[c][i, j] tau^j with
        tau = (t - shift - times[i]) / (times[i+1] - times[i]).
    shift : float
        Time shift in s: the polynomial is evaluated at t - shift (default 0).

    Returns
    -------
    (int, numpy.ndarray)
        ``(ReferenceKind.PIECEWISE_POLYNOMIAL, rp)``.
    """
    times = _finite_array("times", times, 1)
    if times.size < 2 or np.any(np.diff(times) <= 0):
        raise InvalidInputError("times must increase strictly (at least 2 knots)")
    coeffs = [_finite_array(f"coeffs[{c}]", a, 2) for c, a in enumerate(coeffs)]
    n = times.size - 1
    if len(coeffs) != 4 or any(a.shape != coeffs[0].shape or a.shape[0] != n for a in coeffs) \
            or coeffs[0].shape[1] < 1:
        raise InvalidInputError(f"coeffs must be 4 arrays of one shape ({n}, nc)")
    if isinstance(shift, bool) or not isinstance(shift, (int, float, np.floating, np.integer)) \
            or not np.isfinite(shift):
        raise InvalidInputError(f"shift must be a finite number (s); got {shift!r}")
    head = np.array([float(shift), float(n), float(coeffs[0].shape[1])])
    return int(ReferenceKind.PIECEWISE_POLYNOMIAL), np.concatenate([head, times, *(a.ravel() for a in coeffs)])
