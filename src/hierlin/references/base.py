"""References: the flat outputs (x_d, y_d, z_d, psi_d) as functions of time, with analytic
derivatives to any order the engine asks for.

The protocol is small (see :class:`Reference`): a subclass implements
``derivatives(t, order)`` returning an array of shape ``t.shape + (order + 1, 4)`` whose
``[..., k, :]`` is the k-th time derivative of ``(x_d, y_d, z_d, psi_d)`` in m and rad. It may
set ``max_order`` to the highest order it can supply; the controller checks that before it is
used, since the x, y chains need order 6 and z's enters through eq. (9) up to order 6 too.

A reference may also have a C form (:meth:`Reference.c_form`, :mod:`hierlin.references.c_form`):
a kind and a parameter vector from which the compiled kernels evaluate the same jet in C. One
without (the default for a user's subclass) still works with the compiled controller, its jet
passed in from Python, but not in the compiled closed loop.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

from hierlin.errors import InvalidInputError
from hierlin.references.c_form import ReferenceKind

__all__ = ["Reference", "Saddle", "Hover", "FLAT_OUTPUT_NAMES", "FLAT_POSITION", "validate_time", "validate_order",
           "validate_yaw", "cos_derivatives", "MAX_ABS_YAW"]

#: The shortest period of a periodic reference, in s: below it (w = 2 pi / T beyond 6e3 rad/s)
#: no vehicle follows it, and the sixth derivatives the law needs overflow for T ~ 1e-50 s.
MIN_PERIOD = 1e-3


def check_period(period) -> float:
    """The period as a float, refused below :data:`MIN_PERIOD` (and when not finite)."""
    if isinstance(period, bool) or not isinstance(period, (int, float, np.floating, np.integer)) \
            or not np.isfinite(period) or period < MIN_PERIOD:
        raise InvalidInputError(f"period must be positive, finite and at least {MIN_PERIOD:g} s; got period = "
                                f"{period!r}")
    return float(period)


#: Column order of a reference's flat outputs.
FLAT_OUTPUT_NAMES = ("x_d", "y_d", "z_d", "psi_d")
#: The position (x_d, y_d, z_d) in a row of flat outputs (a jet's ``[..., k, FLAT_POSITION]``).
FLAT_POSITION = slice(0, 3)

#: The largest |yaw| a reference accepts as a constant, in rad: one full turn. Yaw is in rad;
#: a value like 90 or 180 is almost certainly in degrees.
MAX_ABS_YAW = 2 * np.pi


def validate_yaw(value, name: str = "yaw") -> float:
    """A constant yaw angle psi_d in rad as a float, refused (InvalidInputError) unless a finite
    real number with |psi_d| <= 2 pi (:data:`MAX_ABS_YAW`): yaw is in rad, and a larger value,
    such as 90 or 180, is almost certainly given in degrees."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)) \
            or not np.isfinite(value):
        raise InvalidInputError(f"{name} must be a finite number in rad; got {name} = {value!r}")
    if abs(value) > MAX_ABS_YAW:
        raise InvalidInputError(
            f"{name} = {value!r} is more than a full turn (|{name}| <= 2 pi = 6.2832 rad); {name} "
            f"is in rad, so this looks like degrees: pass {np.radians(float(value)):.6g} rad "
            f"(math.radians({value!r}) in Python; write {name} = {np.radians(float(value)):.6g} in a file) (an angle beyond a turn means the same as its "
            f"remainder modulo 2 pi)")
    return float(value)


def validate_time(t) -> np.ndarray:
    """``t`` as a float array, refused (InvalidInputError) unless finite."""
    arr = np.asarray(t, dtype=float)
    if not np.all(np.isfinite(arr)):
        raise InvalidInputError(f"t must be finite; got {t!r}")
    return arr


def validate_order(order) -> int:
    """``order`` as an int, refused (InvalidInputError) unless a nonnegative integer."""
    if isinstance(order, bool) or not isinstance(order, (int, np.integer)) or order < 0:
        raise InvalidInputError(f"order must be a nonnegative integer; got {order!r}")
    return int(order)


class Reference(ABC):
    """Base class of references (flat outputs x_d, y_d, z_d in m and psi_d in rad).

    Subclasses implement :meth:`derivatives`; ``max_order`` (None: unlimited) states the highest
    derivative they supply; :meth:`c_form` (optional) lets the compiled kernels evaluate them
    in C.
    """

    max_order: int | None = None
    #: The signal columns of :meth:`derivatives`, in order (the controller's signals x_d, ...).
    output_names: tuple = FLAT_OUTPUT_NAMES

    def smoothness(self) -> int | None:
        """The highest derivative that is continuous everywhere (None: C-infinity, as for the
        sinusoids and constants); a controller whose law needs order r tracks exactly only
        where r <= smoothness."""
        return self.max_order

    def __init_subclass__(cls, **kwargs):
        # A C form belongs to the derivatives it was written for: a subclass that brings its own
        # derivatives (a Saddle with a twist, say) and no C form of its own gets none, instead
        # of silently inheriting its parent's.
        super().__init_subclass__(**kwargs)
        if "derivatives" in cls.__dict__ and "c_form" not in cls.__dict__:
            cls.c_form = Reference.c_form

    def c_form(self) -> tuple[int, np.ndarray] | None:
        """The reference as the compiled kernels evaluate it in C, or None (the default) when
        it has none.

        Returns
        -------
        (int, numpy.ndarray) or None
            ``(kind, rp)``: a :class:`~hierlin.references.c_form.ReferenceKind` and its
            parameter vector (layouts in :mod:`hierlin.references.c_form`), from which C
            computes the same jet as :meth:`derivatives`. None: the jet is computed in Python
            and passed to the kernel, and ``simulate(..., integrator="compiled")`` refuses the
            reference.
        """
        return None

    @abstractmethod
    def derivatives(self, t, order: int) -> np.ndarray:
        """Derivatives 0..order of (x_d, y_d, z_d, psi_d) at times t.

        Parameters
        ----------
        t : float or array_like
            Time(s) in s.
        order : int
            Highest derivative requested.

        Returns
        -------
        numpy.ndarray, shape ``np.shape(t) + (order + 1, 4)``
        """

    def __call__(self, t) -> np.ndarray:
        """(x_d, y_d, z_d, psi_d) at t, shape ``np.shape(t) + (4,)``."""
        return self.derivatives(t, 0)[..., 0, :]

    def check_order(self, order: int) -> None:
        """Raise InvalidInputError when the reference cannot supply ``order`` derivatives."""
        if self.max_order is not None and order > self.max_order:
            raise InvalidInputError(
                f"reference {self!r} supplies derivatives up to order {self.max_order}, but "
                f"order {order} is needed; use a reference that is smooth to order {order}"
            )


def cos_derivatives(t: np.ndarray, amplitude: float, rate: float, phase: float,
                     order: int) -> np.ndarray:
    """d^k/dt^k A cos(rate t + phase) = A rate^k cos(rate t + phase + k pi/2), k = 0..order."""
    k = np.arange(order + 1)
    return amplitude * rate ** k * np.cos(rate * t[..., None] + phase + k * np.pi / 2)


@dataclass(frozen=True)
class Saddle(Reference):
    """The paper's saddle (§4): x_d = r cos(2 pi t/T), y_d = r sin(2 pi t/T),
    z_d = a cos(4 pi t/T) + c, psi_d = 0.

    Parameters
    ----------
    period : float
        T in s (the paper: 7). Regular along the reference for T >= 5.947 s (R(3,3) = 0
        below it) and regular from eq. (18), every command's default start, for
        T >= 6.203 s (R(3,3) = 0 on the transient below it); measured by
        ``hierlin certify saddle --period 7`` (its "fastest regular period" lines), see
        :mod:`hierlin.studies.certify`. The free-fall bound T* = 5.674 s is not the limit.
    radius : float
        r in m (default 3).
    amplitude : float
        a in m (default 2).
    offset : float
        c in m (default 2).
    """

    period: float = 7.0
    radius: float = 3.0
    amplitude: float = 2.0
    offset: float = 2.0

    def __post_init__(self):
        for name in ("period", "radius", "amplitude", "offset"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer)) or not np.isfinite(v):
                raise InvalidInputError(f"{name} must be a finite real number; got {v!r}")
            object.__setattr__(self, name, float(v))
        check_period(self.period)

    def with_period(self, period: float) -> "Saddle":
        """The same saddle with another period."""
        return Saddle(period, self.radius, self.amplitude, self.offset)

    def c_form(self) -> tuple[int, np.ndarray]:
        """``(ReferenceKind.SADDLE, [period, radius, amplitude, offset])``."""
        return int(ReferenceKind.SADDLE), np.array([self.period, self.radius, self.amplitude, self.offset])

    def derivatives(self, t, order: int) -> np.ndarray:
        t = validate_time(t)
        order = validate_order(order)
        w = 2 * np.pi / self.period
        out = np.zeros(t.shape + (order + 1, 4))
        out[..., 0] = cos_derivatives(t, self.radius, w, 0.0, order)
        out[..., 1] = cos_derivatives(t, self.radius, w, -np.pi / 2, order)
        out[..., 2] = cos_derivatives(t, self.amplitude, 2 * w, 0.0, order)
        out[..., 0, 2] += self.offset
        return out


@dataclass(frozen=True)
class Hover(Reference):
    """A constant reference: the load held at ``position`` with the drone at yaw ``yaw``.

    Parameters
    ----------
    position : tuple of 3 floats
        (x_d, y_d, z_d) in m.
    yaw : float
        psi_d in rad, |yaw| <= 2 pi (a larger value is refused as probably in degrees).
    """

    position: tuple = (0.0, 0.0, 0.0)
    yaw: float = 0.0

    def __post_init__(self):
        pos = np.asarray(self.position, dtype=float)
        if pos.shape != (3,) or not np.all(np.isfinite(pos)):
            raise InvalidInputError(f"position must be 3 finite numbers in m; got {self.position!r}")
        object.__setattr__(self, "position", tuple(float(v) for v in pos))
        object.__setattr__(self, "yaw", validate_yaw(self.yaw))

    def c_form(self) -> tuple[int, np.ndarray]:
        """``(ReferenceKind.HOVER, [x, y, z, yaw])``."""
        return int(ReferenceKind.HOVER), np.array([*self.position, self.yaw])

    def derivatives(self, t, order: int) -> np.ndarray:
        t = validate_time(t)
        order = validate_order(order)
        out = np.zeros(t.shape + (order + 1, 4))
        out[..., 0, :3] = self.position
        out[..., 0, 3] = self.yaw
        return out


def reference_jet(reference, t, order: int) -> np.ndarray:
    """``reference.derivatives(t, order)`` checked: the shape the Reference contract promises,
    ``np.shape(t) + (order + 1, len(output_names))``, and finite values — a user's reference
    that returns another shape or NaN is refused here, naming it, instead of failing deep in a
    law (an IndexError, or NaN read as a singular state)."""
    out = reference.derivatives(t, order)
    names = getattr(reference, "output_names", FLAT_OUTPUT_NAMES)
    want = np.shape(t) + (order + 1, len(names))
    arr = np.asarray(out, dtype=float) if isinstance(out, np.ndarray) or out is not None else None
    if arr is None or arr.shape != want:
        raise InvalidInputError(
            f"{type(reference).__name__}.derivatives(t, {order}) must return an array of shape {want} "
            f"(derivatives 0..{order} of {tuple(names)}); got {np.shape(out) if out is not None else None}")
    if not np.all(np.isfinite(arr)):
        bad = np.argwhere(~np.isfinite(arr))[0]
        tb = float(np.ravel(np.asarray(t, dtype=float))[bad[0]]) if np.ndim(t) else float(t)
        raise InvalidInputError(
            f"{type(reference).__name__}.derivatives returned a non-finite value at t = {tb:.6g} s "
            f"(derivative {bad[-2]} of {names[bad[-1]]}); a reference must be finite where it is used")
    return arr
