"""References: the flat outputs (x_d, y_d, z_d, psi_d) as functions of time, with analytic
derivatives to any order the engine asks for.

The protocol is small (see :class:`Reference`): a subclass implements
``derivatives(t, order)`` returning an array of shape ``t.shape + (order + 1, 4)`` whose
``[..., k, :]`` is the k-th time derivative of ``(x_d, y_d, z_d, psi_d)`` in m and rad. It may
set ``max_order`` to the highest order it can supply; the controller checks that before it is
used, since the x, y chains need order 6 and z's enters through eq. (9) up to order 6 too.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

from hierlin.errors import InvalidInputError

__all__ = ["Reference", "Saddle", "Hover", "FLAT_OUTPUT_NAMES"]

#: Column order of a reference's flat outputs.
FLAT_OUTPUT_NAMES = ("x_d", "y_d", "z_d", "psi_d")


def _check_time(t) -> np.ndarray:
    arr = np.asarray(t, dtype=float)
    if not np.all(np.isfinite(arr)):
        raise InvalidInputError(f"t must be finite; got {t!r}")
    return arr


def _check_order(order) -> int:
    if isinstance(order, bool) or not isinstance(order, (int, np.integer)) or order < 0:
        raise InvalidInputError(f"order must be a nonnegative integer; got {order!r}")
    return int(order)


class Reference(ABC):
    """Base class of references (flat outputs x_d, y_d, z_d in m and psi_d in rad).

    Subclasses implement :meth:`derivatives`; ``max_order`` (None: unlimited) states the highest
    derivative they supply.
    """

    max_order: int | None = None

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


def _cos_derivatives(t: np.ndarray, amplitude: float, rate: float, phase: float,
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
        T in s (the paper: 7; singular below about 5.67).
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
        if self.period <= 0:
            raise InvalidInputError(f"period must be positive (in s); got period = {self.period!r}")

    def with_period(self, period: float) -> "Saddle":
        """The same saddle with another period."""
        return Saddle(period, self.radius, self.amplitude, self.offset)

    def derivatives(self, t, order: int) -> np.ndarray:
        t = _check_time(t)
        order = _check_order(order)
        w = 2 * np.pi / self.period
        out = np.zeros(t.shape + (order + 1, 4))
        out[..., 0] = _cos_derivatives(t, self.radius, w, 0.0, order)
        out[..., 1] = _cos_derivatives(t, self.radius, w, -np.pi / 2, order)
        out[..., 2] = _cos_derivatives(t, self.amplitude, 2 * w, 0.0, order)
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
        psi_d in rad.
    """

    position: tuple = (0.0, 0.0, 0.0)
    yaw: float = 0.0

    def __post_init__(self):
        pos = np.asarray(self.position, dtype=float)
        if pos.shape != (3,) or not np.all(np.isfinite(pos)):
            raise InvalidInputError(f"position must be 3 finite numbers in m; got {self.position!r}")
        if not np.isfinite(self.yaw):
            raise InvalidInputError(f"yaw must be finite (rad); got {self.yaw!r}")
        object.__setattr__(self, "position", tuple(float(v) for v in pos))
        object.__setattr__(self, "yaw", float(self.yaw))

    def derivatives(self, t, order: int) -> np.ndarray:
        t = _check_time(t)
        order = _check_order(order)
        out = np.zeros(t.shape + (order + 1, 4))
        out[..., 0, :3] = self.position
        out[..., 0, 3] = self.yaw
        return out
